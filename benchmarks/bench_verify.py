"""Verification speed (issue 5's targets, 2 CPU cores).

- ISR K = 2, a paper-size learned shield (1024-1024-256), exhaustive, loading included: < 1 s.
- ISR K = 3 (74,046 states), paper-size learned shield, exhaustive, loading included: < 30 s.
- z3 whole-space check, ISR K = 2: < 60 s.
- Liveness, property (3), adds < 1 s to ISR K = 2 and < 10 s to K = 3; the most permissive
  bound adds < 2 s to K = 2 and K = 3 (the rows time those parts alone, on the shield
  evaluation the exhaustive check already made, median of 5 for K = 2).

The learned shields have random weights (saved to and loaded from a temporary file, as
``shieldkit verify`` does); the z3 rows also use the table shield that allows every action
(217 violating states, so the whole-space query enumerates many models). Prints a table.

Run: ``.venv/bin/python benchmarks/bench_verify.py [--skip-k3] [--z3-k3]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from shieldkit.envs.gridworld import load_layout, obs_dim
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_io import load_shield, save_shield
from shieldkit.shield_meta import PAPER_HIDDEN, ShieldMeta
from shieldkit.table import TableShield
from shieldkit.verify.evaluation import evaluate_shield
from shieldkit.verify.exhaustive import verify_exhaustive
from shieldkit.verify.liveness import check_liveness
from shieldkit.verify.permissive import most_permissive_blocked
from shieldkit.verify.smt import verify_z3

TARGETS = {
    "exhaustive K=2": 1.0,
    "exhaustive K=3": 30.0,
    "z3 whole K=2": 60.0,
    "liveness K=2": 1.0,
    "liveness K=3": 10.0,
    "bound K=2": 2.0,
}

PAPER_SIZES = "-".join(map(str, PAPER_HIDDEN))
"""The paper's hidden sizes as the tables print them."""


def timed(fn: Callable[[], object], repeats: int = 1) -> float:
    """Median seconds of ``repeats`` calls of ``fn``."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def paper_shield_file(agents: int, folder: Path) -> Path:
    """A paper-size random LearnedShield for ISR with ``agents`` agents, saved to ``folder``."""
    layout = load_layout("isr")
    config = ShieldConfig(network=ShieldNetConfig(hidden=PAPER_HIDDEN))
    dim = obs_dim(layout, agents)
    meta = ShieldMeta(
        env_id="gridworld", layout="isr", layout_text=layout.text, agents=agents, num_actions=5,
        obs_dim=dim, state_dim=dim, env_config={"freeze_on_goal": True},
        architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(agents)
    return save_shield(LearnedShield(meta, config), folder / f"isr-k{agents}.safetensors")


def timed_exhaustive(path: Path) -> tuple[float, int, int]:
    """Seconds to load and verify exhaustively; states and violating states."""
    start = time.perf_counter()
    result = verify_exhaustive(load_shield(path))
    return time.perf_counter() - start, result.states_checked, result.violating_states


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-k3", action="store_true", help="skip the K = 3 row")
    parser.add_argument(
        "--z3-k3",
        action="store_true",
        help="also z3 per-state on all 74,046 K = 3 states (minutes)",
    )
    args = parser.parse_args()
    rows: list[tuple[str, str, float, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        k2 = paper_shield_file(2, folder)
        timed_exhaustive(k2)  # warm-up: torch's first call pays for thread pools
        sec, n, v = timed_exhaustive(k2)
        rows.append(
            ("exhaustive K=2", f"learned {PAPER_SIZES}, {n:,} states, {v} viol. states", sec, "")
        )
        ev2 = evaluate_shield(load_shield(k2))
        sec = timed(lambda: check_liveness(ev2), 5)
        rows.append(("liveness K=2", "learned, backward search of both graphs", sec, ""))
        sec = timed(lambda: most_permissive_blocked(ev2.layout, ev2.states), 5)
        rows.append(("bound K=2", "largest safe box per state, 31 cover boxes", sec, ""))
        if not args.skip_k3:
            k3_file = paper_shield_file(3, folder)
            sec, n, v = timed_exhaustive(k3_file)
            rows.append(
                (
                    "exhaustive K=3",
                    f"learned {PAPER_SIZES}, {n:,} states, {v} viol. states",
                    sec,
                    "",
                )
            )
            ev3 = evaluate_shield(load_shield(k3_file))
            sec = timed(lambda: check_liveness(ev3))
            rows.append(("liveness K=3", "learned, backward search of both graphs", sec, ""))
            sec = timed(lambda: most_permissive_blocked(ev3.layout, ev3.states))
            rows.append(("bound K=3", "components, smallest vertex covers' boxes", sec, ""))
        learned = load_shield(k2)
        start = time.perf_counter()
        result = verify_z3(learned, query="whole")
        rows.append(
            (
                "z3 whole K=2",
                f"learned, {len(result.violations)} viol.",
                time.perf_counter() - start,
                "",
            )
        )
        layout = load_layout("isr")
        everything = TableShield(
            layout, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool)
        )
        ev = evaluate_shield(everything)
        for query in ("whole", "per_state"):
            start = time.perf_counter()
            result = verify_z3(everything, evaluation=ev, query=query)
            name = "z3 whole K=2" if query == "whole" else "z3 per-state K=2"
            rows.append(
                (
                    name,
                    f"table 'all', {len(result.violations)} viol.",
                    time.perf_counter() - start,
                    "",
                )
            )
        if args.z3_k3:
            k3 = load_shield(paper_shield_file(3, folder))
            start = time.perf_counter()
            result = verify_z3(k3, query="per_state")
            rows.append(
                (
                    "z3 per-state K=3",
                    f"learned, {len(result.violations)} viol.",
                    time.perf_counter() - start,
                    "",
                )
            )
    width = max(len(r[1]) for r in rows)
    print(f"{'check':<18} {'shield':<{width}} {'seconds':>8}  target")
    failed = 0
    for name, what, sec, _ in rows:
        target = TARGETS.get(name)
        verdict = (
            "" if target is None else ("ok" if sec < target else "MISSED") + f" (< {target:g} s)"
        )
        failed += verdict.startswith("MISSED")
        print(f"{name:<18} {what:<{width}} {sec:8.2f}  {verdict}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
