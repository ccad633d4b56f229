"""Training throughput at the ``paper`` preset, against the machine's matmul peak.

Issue 4's speed benchmark. In one run it measures:

- the float32 matmul peak of torch on this machine (square 1024 x 1024 products, and the
  320 x 1024 x 1024 shape of a MAPPO minibatch layer), with the same thread count;
- for each environment (ISR K = 2, cramped_room K = 2): ``--steps`` environment steps of a
  shielded ``paper``-preset run from scratch, with every shield and MAPPO update included:
  environment steps/s, the time share of rollout / shield updates / MAPPO updates, and the
  projected time of one 2e6-step trial at this rate;
- the FLOPs the loop performed, counted analytically from the layer sizes and the rows each
  phase processed (forward 2 * in * out per layer and row; a training row costs forward +
  backward = 3 x forward), and the achieved fraction of the matmul peak.

The mix of work changes over a trial: a MAPPO round comes every 16 finished episodes, so
once the agents reach their goals quickly MAPPO rounds come far more often per environment
step (ISR: 36 episodes in the first 8,000 steps, 363 in 8,000 steps from step 2e5), and the
buffer the shield samples from grows. From scratch the projection assumes the early mix. ``--from-run DIR``
measures the later mix instead: it continues a copy of a paper-preset run's checkpoint for
``--steps`` steps (the run directory itself is not touched).

Run: ``.venv/bin/python benchmarks/bench_train.py [--steps 6000] [--threads 2] [--num-envs 16]
[--from-run runs/paper_preset/isr/shielded-seed0]``
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from shieldkit.config import PAPER, TrainConfig
from shieldkit.train import Trainer
from shieldkit.train_command import make_trainer


def mlp_flops(sizes: Sequence[int]) -> int:
    """Forward FLOPs of one row through an MLP with layer widths ``sizes`` (2 * in * out)."""
    return sum(2 * a * b for a, b in itertools.pairwise(sizes))


def matmul_peak(threads: int, seconds: float = 3.0) -> dict[str, float]:
    """Best-of-repeats float32 GEMM FLOP/s for a square and a minibatch-shaped product."""
    torch.set_num_threads(threads)
    out: dict[str, float] = {}
    for name, (m, k, n) in {
        "1024^3": (1024, 1024, 1024),
        "320x1024x1024": (320, 1024, 1024),
    }.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        for _ in range(3):
            torch.mm(a, b)
        best = 0.0
        stop = time.perf_counter() + seconds / 2
        while time.perf_counter() < stop:
            start = time.perf_counter()
            for _ in range(10):
                torch.mm(a, b)
            best = max(best, 10 * 2 * m * k * n / (time.perf_counter() - start))
        out[name] = best
    return out


def loop_flops(trainer: Trainer) -> dict[str, float]:
    """FLOPs of each phase from the trainer's row counters and the network sizes."""
    env, cfg = trainer.env, trainer.config
    k, a = env.num_agents, env.num_actions
    actor = mlp_flops([env.obs_dim, *cfg.mappo.hidden, a]) * k
    critic = mlp_flops([env.state_dim, *cfg.mappo.hidden, 1])
    f_i = mlp_flops([env.obs_dim, *cfg.shield.network.hidden, a]) * k
    d = mlp_flops([env.state_dim + k * a, *cfg.shield.network.hidden, 1])
    c = trainer.counts
    rollout = c["rollout_rows"] * (actor + (f_i if trainer.shielded else 0))
    # shield_loss trains F_i and D (its allowed-fraction statistic reuses the F_i forward).
    shield = c["shield_rows"] * 3 * (f_i + d)
    mappo = c["mappo_rows"] * 3 * (actor + critic) + c["value_rows"] * critic
    return {"rollout": rollout, "shield": shield, "mappo": mappo}


def bench_env(
    env: str, layout: str, steps: int, threads: int, num_envs: int, from_run: Path | None = None
) -> dict[str, float]:
    """Run ``steps`` shielded paper-preset steps (from scratch, or continuing a copy of
    ``from_run``'s checkpoint); returns rates, shares and FLOPs."""
    config: TrainConfig = dataclasses.replace(
        PAPER,
        env=env,
        layout=layout,
        total_steps=steps,
        num_envs=num_envs,
        checkpoint_every=10 * steps,
        torch_threads=threads,
        progress=False,
    )
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        if from_run is not None:
            shutil.copytree(from_run, run_dir)
            saved = json.loads((run_dir / "config.json").read_text())
            # Resuming needs the saved config (thread count included); the threads of this
            # benchmark are set after construction, they do not change what is computed.
            config = dataclasses.replace(
                config,
                seed=saved["seed"],
                num_envs=saved["num_envs"],
                torch_threads=saved["torch_threads"],
                checkpoint_every=saved["checkpoint_every"],
                total_steps=saved["total_steps"],
            )
        trainer = make_trainer(config, run_dir)
        torch.set_num_threads(threads)
        first, first_episodes = trainer.env_steps, trainer.episodes
        # stop_at_steps stops as if killed: no final checkpoint enters the timing.
        trainer.config = dataclasses.replace(trainer.config, stop_at_steps=first + steps)
        start = time.perf_counter()
        trainer.run()
        wall = time.perf_counter() - start
    t = trainer.timings
    # The final checkpoint is not part of the steady loop.
    loop = wall - t["checkpoint"]
    rollout = t["rollout"]
    flops = loop_flops(trainer)
    return {
        "first": first,
        "steps": trainer.env_steps - first,
        "episodes": trainer.episodes - first_episodes,
        "wall": loop,
        "steps_per_s": (trainer.env_steps - first) / loop,
        "share_rollout": rollout / loop,
        "share_shield": t["shield"] / loop,
        "share_mappo": t["mappo"] / loop,
        "flops": sum(flops.values()),
        "flops_mappo": flops["mappo"],
        "flops_shield": flops["shield"],
        "flops_rollout": flops["rollout"],
        "mappo_rate": flops["mappo"] / t["mappo"] if t["mappo"] else 0.0,
        "rollout_rate": flops["rollout"] / rollout if rollout else 0.0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--steps",
        type=int,
        default=6000,
        help="environment steps to measure, summed over the B environments",
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--num-envs", type=int, default=16, help="parallel environments B")
    parser.add_argument("--envs", default="gridworld/isr,overcooked/cramped_room")
    parser.add_argument(
        "--from-run",
        type=Path,
        default=None,
        metavar="DIR",
        help="continue a copy of this paper-preset run's checkpoint (one env: the run's)",
    )
    args = parser.parse_args()
    if args.from_run is not None:
        saved = json.loads((args.from_run / "config.json").read_text())
        args.envs = f"{saved['env']}/{saved['layout']}"
    peak = matmul_peak(args.threads)
    print(
        f"torch {torch.__version__}, {args.threads} threads, paper preset ({'-'.join(map(str, PAPER.mappo.hidden))}), "
        f"B={args.num_envs}, {args.steps} steps per environment"
        + (f", continuing {args.from_run}" if args.from_run is not None else ", from scratch")
    )
    for name, value in peak.items():
        print(f"matmul peak {name:>14}: {value / 1e9:8.1f} GFLOP/s")
    ref = max(peak.values())
    header = (
        f"{'env':<22} {'steps/s':>8} {'rollout':>8} {'shield':>7} {'mappo':>7} "
        f"{'2e6 steps':>10} {'GFLOP':>8} {'GFLOP/s':>8} {'of peak':>8} {'mappo of peak':>13}"
    )
    print(header)
    for item in args.envs.split(","):
        env, layout = item.split("/")
        r = bench_env(env, layout, args.steps, args.threads, args.num_envs, args.from_run)
        rate = r["flops"] / r["wall"]
        hours = 2e6 / r["steps_per_s"] / 3600
        print(
            f"{env + '/' + layout:<22} {r['steps_per_s']:8.0f} {r['share_rollout']:8.0%} "
            f"{r['share_shield']:7.0%} {r['share_mappo']:7.0%} {hours:8.1f} h "
            f"{r['flops'] / 1e9:8.0f} {rate / 1e9:8.1f} {rate / ref:8.0%} "
            f"{r['mappo_rate'] / ref:13.0%}"
        )
        print(
            f"{'':<22} from step {r['first']:.0f}, episodes {r['episodes']:.0f}, FLOPs rollout/shield/mappo = "
            f"{r['flops_rollout'] / 1e9:.0f}/{r['flops_shield'] / 1e9:.0f}/"
            f"{r['flops_mappo'] / 1e9:.0f} G, rollout at {r['rollout_rate'] / ref:.0%} of peak"
        )


if __name__ == "__main__":
    main()
