"""A certified local rule on the warehouse floor: collisions and throughput, shielded or not.

K = 100 and 1,000 robots on ``warehouse-10-20-10-2-1`` (B = 1, goals freeze, colliding moves
blocked, the square-window observation computed every step) take uniformly random actions:
unshielded, or of their allowed sets under ``examples/local_rules/yield_contested_cells.json``
(``fleet_allowed``: one view pass and one rule evaluation per step for all K). Reported per
case: agent-steps/s (env steps/s x K, the median of ``--repeats`` runs), the colliding pairs
and unsafe steps over the run (counted before blocking). With ``--compositional`` it also
times the compositional check of the rule on the map (it certifies it for every K).

Run: ``.venv/bin/python benchmarks/bench_fleet_shield.py [--steps 3000] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
from pathlib import Path

import numpy as np

from shieldkit.envs import make
from shieldkit.envs.fleet import DEFAULT_MAP, FleetVecEnv
from shieldkit.local_shield import LocalShield, fleet_allowed, load_local_table

RULE = Path(__file__).parents[1] / "examples" / "local_rules" / "yield_contested_cells.json"


def run(agents: int, shield: LocalShield | None, steps: int, seed: int) -> tuple[float, int, int]:
    """(seconds, colliding pairs, unsafe steps) of ``steps`` random steps."""
    env = make("fleet", DEFAULT_MAP, agents=agents, num_envs=1, seed=seed)
    assert isinstance(env, FleetVecEnv)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    pairs = unsafe = 0
    start = time.perf_counter()
    for _ in range(steps):
        if shield is None:
            actions = rng.integers(0, 5, (1, agents))
        else:
            allowed = fleet_allowed(env, shield)
            actions = np.argmax(rng.random(allowed.shape) * allowed, axis=-1)
        _, _, _, _, info = env.step(actions)
        pairs += int(info["collisions"].sum())
        unsafe += int(info["unsafe"].sum())
    return time.perf_counter() - start, pairs, unsafe


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--compositional", action="store_true")
    args = parser.parse_args()
    rule = load_local_table(RULE)
    print(f"load average {os.getloadavg()[0]:.1f}; {args.steps} steps per run")
    for agents in (100, 1000):
        for name, shield in (("unshielded", None), ("shielded", rule)):
            runs = [run(agents, shield, args.steps, seed) for seed in range(args.repeats)]
            sec = statistics.median(r[0] for r in runs)
            print(
                f"K={agents:5d} {name:10s} {agents * args.steps / sec:12,.0f} agent-steps/s  "
                f"colliding pairs {sum(r[1] for r in runs):9,d}  unsafe steps "
                f"{sum(r[2] for r in runs):6,d} (over {args.repeats} runs)"
            )
    if args.compositional:
        from shieldkit.verify.compositional import layout_for, verify_compositional

        cpu = time.process_time()
        start = time.perf_counter()
        result = verify_compositional(rule, layout_for(rule, DEFAULT_MAP), max_listed=10)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(
            f"compositional check on {DEFAULT_MAP}: certified={result.certified}, "
            f"{time.perf_counter() - start:.1f} s wall, {time.process_time() - cpu:.1f} s CPU, "
            f"{result.views_evaluated:,} views, {result.triples} triples, peak RSS {rss:.2f} GiB"
        )


if __name__ == "__main__":
    main()
