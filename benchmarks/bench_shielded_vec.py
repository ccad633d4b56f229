"""Shielded throughput: ``ShieldedVecEnv`` (one shield call per step for all B environments)
against the same env unshielded, and the one-env ``ShieldedParallelEnv`` of issue 35.

Issue 35's target: shielded throughput at least half the unshielded env's at B = 64. One run
measures, on ISR with K = 2 and random agents that pick uniformly among their allowed actions
(the same sampling code in every arm), environment steps per second (B per vector step):

- ``ShieldedVecEnv(shield=None)``: the unshielded baseline with the same interface;
- ``ShieldedVecEnv(shield)`` with a learned shield of the ``quick`` preset's size (128-128),
  evaluated by torch (``LearnedShield``) and by the numpy runtime of its export;
- ``ShieldedParallelEnv`` over ``parallel_env`` (one env, one shield call per step), shielded
  and with an allow-everything table, for the per-env comparison the issue measured.

Every number is the median over ``--repeats`` timed blocks, with torch on one thread. Run:
``.venv/bin/python benchmarks/bench_shielded_vec.py [--repeats 7] [--envs 64]``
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
from shieldkit.shield import LearnedShield, ShieldConfig, shield_architecture
from shieldkit.shield_io import ShieldMeta, save_shield
from shieldkit.table import TableShield
from shieldkit.vector import ShieldedVecEnv


def quick_shield(agents: int = 2) -> LearnedShield:
    """A learned ISR shield of the quick preset's size (random weights: the cost is the same)."""
    layout = load_layout("isr")
    config = ShieldConfig(hidden=(128, 128))
    d = obs_dim(layout, agents)
    meta = ShieldMeta(
        env_id="gridworld", layout="isr", layout_text=layout.text, agents=agents,
        num_actions=5, obs_dim=d, state_dim=d, architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(0)
    return LearnedShield(meta, config)


def median_rate(run: Callable[[], int], repeats: int) -> dict[str, float]:
    """Steps per second of ``run`` (which returns its steps): median, min, max over repeats."""
    run()
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        steps = run()
        rates.append(steps / (time.perf_counter() - start))
    return {"median": statistics.median(rates), "low": min(rates), "high": max(rates)}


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
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=300, help="vector steps per timed block")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    shield = quick_shield()
    with tempfile.TemporaryDirectory() as tmp:
        source = save_shield(shield, Path(tmp) / "shield.safetensors")
        export_shield(source, Path(tmp) / "numpy", "numpy")
        deployed = ArtifactShield(Path(tmp) / "numpy")
        b, steps = args.envs, args.steps
        results = {
            "vec_unshielded": median_rate(
                vec_block(ShieldedVecEnv("gridworld", None, b, seed=0), steps), args.repeats
            ),
            "vec_shielded_torch": median_rate(
                vec_block(ShieldedVecEnv("gridworld", shield, b, seed=0), steps), args.repeats
            ),
            "vec_shielded_numpy_runtime": median_rate(
                vec_block(ShieldedVecEnv("gridworld", deployed, b, seed=0), steps), args.repeats
            ),
        }
        everything = TableShield(
            load_layout("isr"), 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool)
        )
        one = steps * 4
        results["parallel_unshielded"] = median_rate(
            parallel_block(ShieldedParallelEnv(parallel_env("gridworld"), everything), one),
            args.repeats,
        )
        results["parallel_shielded_torch"] = median_rate(
            parallel_block(ShieldedParallelEnv(parallel_env("gridworld"), shield), one),
            args.repeats,
        )
    base = results["vec_unshielded"]["median"]
    report = {
        "envs": b,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "steps_per_second": results,
        "ratio_shielded_over_unshielded": {
            "torch": results["vec_shielded_torch"]["median"] / base,
            "numpy_runtime": results["vec_shielded_numpy_runtime"]["median"] / base,
        },
    }
    for name, rate in results.items():
        print(
            f"{name:28s} {rate['median']:>12,.0f} env steps/s  ({rate['low']:,.0f}-{rate['high']:,.0f})"
        )
    for name, ratio in report["ratio_shielded_over_unshielded"].items():
        print(f"shielded / unshielded at B={b} ({name}): {ratio:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
