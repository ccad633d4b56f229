"""Cost of evaluating the whole learned shield against plain MLP forwards of the same size.

Issue 3's speed target: at the paper size (hidden 1024-1024-256) and B = 4096 states,
evaluating every agent's F_i (the grouped F_i* networks plus the normalisation) costs at most
1.5 x K forwards of one plain MLP (``nets.mlp``) of the same size, measured in the same run.

Run: ``.venv/bin/python benchmarks/bench_shield.py [--batch 4096] [--agents 2 4] [--repeats 15]``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from shieldkit.nets import mlp
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_meta import PAPER_HIDDEN, ShieldMeta

OBS_DIM = 38  # ISR with K = 2: K * (H + W) = 2 * 19
NUM_ACTIONS = 5


def interleaved_medians(
    fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 3
) -> dict[str, float]:
    """Median wall time of each function; one call of each per round, so load drifts hit all."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def bench(agents: int, batch: int, repeats: int, hidden: tuple[int, ...]) -> dict[str, float]:
    """Median seconds of the plain MLP, the shield's tensor path and its numpy Shield path."""
    torch.manual_seed(0)
    obs_dim = OBS_DIM * agents // 2
    config = ShieldConfig(network=ShieldNetConfig(hidden=hidden))
    meta = ShieldMeta(
        env_id="gridworld", layout="bench", layout_text=None, agents=agents,
        num_actions=NUM_ACTIONS, obs_dim=obs_dim, state_dim=obs_dim,
        architecture=shield_architecture(config),
    )  # fmt: skip
    shield = LearnedShield(meta, config).eval()
    plain = mlp(obs_dim, NUM_ACTIONS, hidden).eval()
    rng = np.random.default_rng(0)
    obs_np = rng.integers(0, 2, (batch, agents, obs_dim)).astype(np.uint8)
    obs = torch.from_numpy(obs_np.astype(np.float32))
    flat = obs[:, 0].contiguous()

    def plain_forward() -> object:
        with torch.inference_mode():
            return plain(flat)

    def shield_forward() -> object:
        with torch.inference_mode():
            return shield.individual_safety(obs)

    return interleaved_medians(
        {"plain": plain_forward, "shield": shield_forward, "numpy": lambda: shield.allowed(obs_np)},
        repeats,
    )


def main() -> None:
    """Print a table of medians and ratios to K plain forwards."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--hidden", type=int, nargs="+", default=list(PAPER_HIDDEN))
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    hidden = tuple(args.hidden)
    print(
        f"hidden {'-'.join(map(str, hidden))}, B = {args.batch}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, median of {args.repeats}"
    )
    header = (
        f"{'K':>2} | {'plain MLP (ms)':>14} | {'K x plain (ms)':>14} | {'shield F_i (ms)':>15} | "
        f"{'ratio':>5} | {'allowed() numpy (ms)':>20} | {'ratio':>5} | target"
    )
    print(header)
    print("-" * len(header))
    for k in args.agents:
        r = bench(k, args.batch, args.repeats, hidden)
        budget = k * r["plain"]
        print(
            f"{k:>2} | {1e3 * r['plain']:>14.2f} | {1e3 * budget:>14.2f} | "
            f"{1e3 * r['shield']:>15.2f} | {r['shield'] / budget:>5.2f} | "
            f"{1e3 * r['numpy']:>20.2f} | {r['numpy'] / budget:>5.2f} | <= 1.50"
        )


if __name__ == "__main__":
    main()
