"""Shielded throughput: ``ShieldedVecEnv`` (one shield call per step for all B environments)
against the same env unshielded, and the one-env ``ShieldedParallelEnv`` of issue 35.

Issue 35's target: shielded throughput at least half the unshielded env's at B = 64. One run
measures, on ISR with K = 2 and random agents that pick uniformly among their allowed actions
(the same sampling code in every arm), environment steps per second (B per vector step):

- ``ShieldedVecEnv(shield=None)``: the unshielded baseline with the same interface;
- ``ShieldedVecEnv(shield, memo=False)`` with a learned shield of the ``quick`` preset's size
  (128-128), evaluated by torch (``LearnedShield``) and by the numpy runtime of its export,
  every step;
- the same two with the per-state memo (``memo=True``, the default on ISR): the shield runs
  only on states not seen before (the untimed warm-up block fills most of ISR's 1,806);
- ``ShieldedParallelEnv`` over ``parallel_env`` (one env, one shield call per step), shielded
  and with an allow-everything table, for the per-env comparison the issue measured.

Every number is the median over ``--repeats`` rounds that time one block of each arm in turn
(interleaved, so that a change of load reaches every arm alike), torch and BLAS on one
thread. Run:
``.venv/bin/python benchmarks/bench_shielded_vec.py [--repeats 11] [--envs 64]``
"""

from __future__ import annotations

import os

# One BLAS thread, set before numpy loads: OpenBLAS's threads cost 50x on small matmuls on a
# busy 2-core machine (39 ms against 0.8 ms per shield call at B = 64, measured).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shieldkit.envs import parallel_env
from shieldkit.envs.gridworld import load_layout, obs_dim
from shieldkit.export import ArtifactShield, export_shield
from shieldkit.masking import ShieldedParallelEnv
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_io import save_shield
from shieldkit.shield_meta import ShieldMeta
from shieldkit.table import TableShield
from shieldkit.vector import ShieldedVecEnv


def quick_shield(agents: int = 2) -> LearnedShield:
    """A learned ISR shield of the quick preset's size (random weights: the cost is the same)."""
    layout = load_layout("isr")
    config = ShieldConfig(network=ShieldNetConfig(hidden=(128, 128)))
    d = obs_dim(layout, agents)
    meta = ShieldMeta(
        env_id="gridworld", layout="isr", layout_text=layout.text, agents=agents,
        num_actions=5, obs_dim=d, state_dim=d, architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(0)
    return LearnedShield(meta, config)


def interleaved_rates(
    runs: dict[str, Callable[[], int]], repeats: int
) -> tuple[dict[str, dict[str, float]], list[dict[str, float]]]:
    """Steps per second of each of ``runs`` (each returns its steps), timed in ``repeats``
    rounds of one block per arm, the arms' order rotated each round, so that a change of the
    machine's load reaches every arm alike. Returns each arm's median, min and max over the
    rounds, and every round's rates (for per-round ratios)."""
    names = list(runs)
    for run in runs.values():
        run()
    rounds: list[dict[str, float]] = []
    for r in range(repeats):
        rates: dict[str, float] = {}
        for name in names[r % len(names) :] + names[: r % len(names)]:
            start = time.perf_counter()
            steps = runs[name]()
            rates[name] = steps / (time.perf_counter() - start)
        rounds.append(rates)
    summary = {
        name: {
            "median": statistics.median(x[name] for x in rounds),
            "low": min(x[name] for x in rounds),
            "high": max(x[name] for x in rounds),
        }
        for name in names
    }
    return summary, rounds


def vec_block(env: ShieldedVecEnv, steps: int, seed: int = 0) -> Callable[[], int]:
    """``steps`` vector steps of random allowed actions; returns environment steps."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)

    def run() -> int:
        for _ in range(steps):
            masks = env.action_masks()
            actions = np.where(masks, rng.random(masks.shape), -1.0).argmax(axis=1)
            env.step(actions)
        return steps * env.envs

    return run


def parallel_block(env: ShieldedParallelEnv, steps: int, seed: int = 0) -> Callable[[], int]:
    """``steps`` PettingZoo steps of random allowed actions (resetting at episode ends)."""
    rng = np.random.default_rng(seed)
    state: dict[str, Any] = {"obs": env.reset(seed=seed)[0]}

    def run() -> int:
        for _ in range(steps):
            if not env.agents:
                state["obs"] = env.reset()[0]
            obs = state["obs"]
            actions = {
                a: int(np.argmax(np.where(obs[a]["action_mask"], rng.random(5), -1.0)))
                for a in env.agents
            }
            state["obs"] = env.step(actions)[0]
        return steps

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=11)
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=1000, help="vector steps per timed block")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    shield = quick_shield()
    with tempfile.TemporaryDirectory() as tmp:
        source = save_shield(shield, Path(tmp) / "shield.safetensors")
        export_shield(source, Path(tmp) / "numpy", "numpy")
        deployed = ArtifactShield(Path(tmp) / "numpy")
        b, steps = args.envs, args.steps
        everything = TableShield(
            load_layout("isr"), 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool)
        )
        one = steps  # PettingZoo steps per block (one env each)
        runs = {
            "vec_unshielded": vec_block(ShieldedVecEnv("gridworld", None, b, seed=0), steps),
            "vec_shielded_torch": vec_block(
                ShieldedVecEnv("gridworld", shield, b, seed=0, memo=False), steps
            ),
            "vec_shielded_numpy_runtime": vec_block(
                ShieldedVecEnv("gridworld", deployed, b, seed=0, memo=False), steps
            ),
            "vec_shielded_torch_memo": vec_block(
                ShieldedVecEnv("gridworld", shield, b, seed=0, memo=True), steps
            ),
            "vec_shielded_numpy_runtime_memo": vec_block(
                ShieldedVecEnv("gridworld", deployed, b, seed=0, memo=True), steps
            ),
            "parallel_unshielded": parallel_block(
                ShieldedParallelEnv(parallel_env("gridworld"), everything), one
            ),
            "parallel_shielded_torch": parallel_block(
                ShieldedParallelEnv(parallel_env("gridworld"), shield), one
            ),
        }
        results, rounds = interleaved_rates(runs, args.repeats)
    base = results["vec_unshielded"]["median"]
    arms = {
        "torch": "vec_shielded_torch",
        "numpy_runtime": "vec_shielded_numpy_runtime",
        "torch_memo": "vec_shielded_torch_memo",
        "numpy_runtime_memo": "vec_shielded_numpy_runtime_memo",
    }
    report = {
        "envs": b,
        "repeats": args.repeats,
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_average": os.getloadavg(),
        },
        "steps_per_second": results,
        "ratio_shielded_over_unshielded": {
            name: results[arm]["median"] / base for name, arm in arms.items()
        },
        "ratio_per_round_median": {
            name: statistics.median(x[arm] / x["vec_unshielded"] for x in rounds)
            for name, arm in arms.items()
        },
    }
    for name, rate in results.items():
        print(
            f"{name:32s} {rate['median']:>12,.0f} env steps/s  ({rate['low']:,.0f}-{rate['high']:,.0f})"
        )
    for name, ratio in report["ratio_shielded_over_unshielded"].items():
        per_round = report["ratio_per_round_median"][name]
        print(
            f"shielded / unshielded at B={b} ({name}): {ratio:.2f} of the medians, "
            f"{per_round:.2f} median of the rounds' ratios"
        )
    print(f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
