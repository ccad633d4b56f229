"""Storm (``--method storm``, ``verify.storm``) against the built-in engine: time and agreement.

For each shield: one evaluation on every state, then, interleaved over ``--repeats`` rounds,
the built-in engine's check of (1), (2) and (3) on it (``check_evaluation``: the streaming
classifier, the implicit liveness searches and the bound) and Storm's (``check_with_storm``:
building both explicit MDPs, then the queries), with their per-state agreement
(``compare_storm``) and both engines' counts. The shields: the files given (the demo's learned
and repaired shields: ``runs/demo/run`` and ``runs/demo/repaired.safetensors``), and, unless
``--skip-k3``, two ISR K = 3 shields: a random learned 32-32 one (``tests/helpers.py``'s
construction) and the most permissive table. Skips (exit 0) where stormpy is not installed.

Run: ``.venv/bin/python benchmarks/bench_storm.py [SHIELD ...] [--repeats 3] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

import torch

from shieldkit.envs.gridworld import load_layout, obs_dim
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_meta import Shield, ShieldMeta
from shieldkit.verify.command import load_for_verify
from shieldkit.verify.evaluation import evaluate_shield
from shieldkit.verify.exhaustive import check_evaluation
from shieldkit.verify.permissive import most_permissive_table


def random_k3_shield() -> LearnedShield:
    """A learned ISR K = 3 shield with random 32-32 networks (seed 0)."""
    isr = load_layout("isr")
    config = ShieldConfig(network=ShieldNetConfig(hidden=(32, 32)))
    d = obs_dim(isr, 3)
    meta = ShieldMeta(
        env_id="gridworld", layout="isr", layout_text=isr.text, agents=3, num_actions=5,
        obs_dim=d, state_dim=d, env_config={"freeze_on_goal": True},
        architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(0)
    return LearnedShield(meta, config)


def compare(name: str, shield: Shield, repeats: int) -> dict[str, Any]:
    """Both engines on one evaluation of ``shield``: median seconds, counts, agreement."""
    from shieldkit.verify.storm import check_with_storm, compare_storm

    ev = evaluate_shield(shield)
    builtin_times, storm_times = [], []
    findings = storm = None
    for r in range(repeats):
        for engine in ("builtin", "storm") if r % 2 == 0 else ("storm", "builtin"):
            start = time.perf_counter()
            if engine == "builtin":
                findings = check_evaluation(ev)
                builtin_times.append(time.perf_counter() - start)
            else:
                storm = check_with_storm(ev)
                storm_times.append(time.perf_counter() - start)
    assert findings is not None and storm is not None and findings.liveness is not None
    live = findings.liveness
    agreement = compare_storm(ev.states, findings, storm)
    return {
        "shield": name,
        "agents": ev.agents,
        "states": len(ev.states),
        "evaluation_seconds": ev.seconds,
        "builtin_seconds": statistics.median(builtin_times),
        "storm_seconds": statistics.median(storm_times),
        "storm_build_seconds": storm.build_seconds,
        "storm_check_seconds": storm.check_seconds,
        "storm_choices": storm.model_choices,
        "agree": agreement.agree,
        "disagreements": len(agreement.disagreements),
        "builtin": {
            "violating_states": int(findings.violating.sum()),
            "empty_sets": int(findings.empty.sum()),
            "deadlocked": int(live.deadlocked.sum()),
            "map_deadlocked": int((~live.map_live).sum()),
            "live": int(live.live.sum()),
        },
        "storm": {
            "violating_states": int(storm.violating.sum()),
            "empty_sets": int(storm.empty.sum()),
            "deadlocked": int(storm.deadlocked.sum()),
            "map_deadlocked": int((~storm.map_live).sum()),
            "live": int(storm.live.sum()),
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("shields", nargs="*", help="shield files or run directories")
    parser.add_argument("--repeats", type=int, default=3, help="rounds per K = 2 shield")
    parser.add_argument("--skip-k3", action="store_true")
    parser.add_argument("--json", default=None, help="also write the rows here")
    args = parser.parse_args()
    try:
        import stormpy  # noqa: F401
    except ImportError:
        print("stormpy is not installed (pip install 'shieldkit[storm]'): skipped")
        return
    torch.set_num_threads(1)
    shields: list[tuple[str, Shield, int]] = [
        (path, load_for_verify(path), args.repeats) for path in args.shields
    ]
    shields.append(("most permissive table, K=2", most_permissive_table(load_layout("isr"), 2), 3))
    if not args.skip_k3:
        shields.append(("random learned 32-32, K=3", random_k3_shield(), 1))
        shields.append(
            ("most permissive table, K=3", most_permissive_table(load_layout("isr"), 3), 1)
        )
    rows = [compare(name, shield, repeats) for name, shield, repeats in shields]
    print(f"{'shield':44s} {'K':>2s} {'built-in s':>10s} {'storm s':>8s} {'agree':>6s}  counts")
    for row in rows:
        b = row["builtin"]
        print(
            f"{row['shield'][:44]:44s} {row['agents']:>2d} {row['builtin_seconds']:>10.2f} "
            f"{row['storm_seconds']:>8.2f} {row['agree']!s:>6s}  "
            f"(1) {b['violating_states']:,} states, (2) {b['empty_sets']:,}, "
            f"(3) {b['deadlocked']:,} deadlocked, {b['map_deadlocked']:,} by the map"
        )
    load = os.getloadavg()
    print(f"load average at the end: {', '.join(f'{x:.1f}' for x in load)}")
    if args.json:
        with open(args.json, "w") as out:
            json.dump({"rows": rows, "load_average": load}, out, indent=2)
            out.write("\n")


if __name__ == "__main__":
    main()
