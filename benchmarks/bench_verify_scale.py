"""Verification at scale (issue 17's targets; 2 CPU cores): streaming exhaustive checks of K = 4.

Rows (each case runs in its own process, so its peak resident memory is its own):

- ``isr-k4``: ISR, K = 4 (2,961,840 states), a 128-128 learned shield (the ``ci`` preset's
  size), streamed locally: < 30 s and < 2 GB (issue 17 measured 114 s / 6.6 GB before).
- ``isr-k4-paper``: the same with a paper-size 1024-1024-256 shield: the time, and the share of
  the matmul peak (measured in the same process) that the evaluation reaches.
- ``suny-k4``: a 74-floor-cell map (``benchmarks/layouts/suny74.txt``, the size of the public
  benchmark's SUNY map), K = 4, 27,615,024 states, 128-128 shield: < 10 min and < 4 GB.
- ``isr-k4-ray2``: ``isr-k4`` on a local Ray cluster of 2 workers (1 torch thread each), against
  the local run with 1 torch thread: identical results, the speed-up.
- ``cramped-position``: the position-complete Overcooked audit of cramped_room (every
  reachable pose pair x 64 object configurations from 20 rollout episodes) with bound
  propagation, paper-size shield: < 2 min.

The shields have random weights (their verdicts do not matter, the work is the same). Prints
a table with targets and ratios; the throughput row projects a 27.6M-state check on N CPUs.

``--threads T`` sets torch's threads for the evaluation (default: torch's own, one per core).
On cores that other jobs share, 1 thread can be several times faster than 2: each batched
matmul waits for its slowest thread.

Run: ``.venv/bin/python benchmarks/bench_verify_scale.py [--cases isr-k4,suny-k4,...]
[--threads T]``
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from shieldkit.shield_meta import PAPER_HIDDEN

HERE = Path(__file__).resolve().parent
SUNY = HERE / "layouts" / "suny74.txt"

TARGETS: dict[str, tuple[float | None, float | None]] = {
    "isr-k4": (30.0, 2.0),
    "isr-k4-paper": (None, None),
    "suny-k4": (600.0, 4.0),
    "isr-k4-ray2": (None, None),
    "cramped-position": (120.0, None),
}
"""Per case: (seconds, GB of peak resident memory) targets."""


def gridworld_shield(layout_path: str, agents: int, hidden: tuple[int, ...], folder: Path) -> Path:
    """A random LearnedShield for a gridworld layout, saved to ``folder``."""
    from shieldkit.envs.gridworld import load_layout, obs_dim
    from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
    from shieldkit.shield_io import save_shield
    from shieldkit.shield_meta import ShieldMeta

    layout = load_layout(layout_path)
    config = ShieldConfig(network=ShieldNetConfig(hidden=hidden))
    dim = obs_dim(layout, agents)
    meta = ShieldMeta(
        env_id="gridworld", layout=layout.name, layout_text=layout.text, agents=agents,
        num_actions=5, obs_dim=dim, state_dim=dim, env_config={"freeze_on_goal": True},
        architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(agents)
    return save_shield(LearnedShield(meta, config), folder / "shield.safetensors")


def matmul_peak(threads: int, seconds: float = 2.0) -> float:
    """GFLOP/s of float32 [8192, 1024] @ [1024, 1024] matmuls (the shield's inner layer)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(8192, 1024), torch.randn(1024, 1024)
    a @ b
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        n += 1
    return 2 * 8192 * 1024 * 1024 * n / (time.perf_counter() - start) / 1e9


def eval_flops(states: int, agents: int, in_dim: int, hidden: tuple[int, ...]) -> float:
    """FLOPs of the F_i networks on ``states`` states (2 per multiply-add)."""
    sizes = [in_dim, *hidden, 5]
    return 2.0 * states * agents * sum(a * b for a, b in itertools.pairwise(sizes))


def run_case(name: str, threads: int = 0) -> dict[str, Any]:
    """Run one case in this process (``threads`` > 0: torch's threads); its measurements."""
    from shieldkit.envs.gridworld import load_layout, obs_dim
    from shieldkit.shield_io import load_shield
    from shieldkit.verify.streaming import StreamOptions, verify_streaming

    if threads > 0:
        torch.set_num_threads(threads)
    out: dict[str, Any] = {"case": name, "load": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if name in ("isr-k4", "isr-k4-paper", "suny-k4"):
            hidden = PAPER_HIDDEN if name == "isr-k4-paper" else (128, 128)
            layout = str(SUNY) if name == "suny-k4" else "isr"
            path = gridworld_shield(layout, 4, hidden, folder)
            threads = torch.get_num_threads()
            peak = matmul_peak(threads) if name == "isr-k4-paper" else None
            start = time.perf_counter()
            result = verify_streaming(load_shield(path), StreamOptions(max_listed=1000))
            sec = time.perf_counter() - start
            lay = load_layout(layout)
            out.update(
                seconds=sec,
                states=result.states_checked,
                evaluation_s=result.extra["evaluation_seconds"],
                classify_s=result.extra["classify_seconds"],
                liveness_s=result.liveness.seconds if result.liveness else None,
                liveness_mb=(result.liveness.memory_bytes or 0) / 2**20
                if result.liveness
                else None,
                violations=result.violations_total,
                violating_states=result.violating_states,
                deadlocked=result.liveness.deadlocked_total if result.liveness else None,
                threads=threads,
            )
            if peak is not None:
                flops = eval_flops(result.states_checked, 4, obs_dim(lay, 4), hidden)
                out.update(
                    peak_gflops=peak, eval_gflops=flops / result.extra["evaluation_seconds"] / 1e9
                )
        elif name == "isr-k4-ray2":
            from shieldkit.verify.distributed import ray_runner

            path = gridworld_shield("isr", 4, (128, 128), folder)
            shield = load_shield(path)
            torch.set_num_threads(1)
            opts = StreamOptions(max_listed=1000, liveness=False)
            start = time.perf_counter()
            local = verify_streaming(shield, opts)
            t_local = time.perf_counter() - start
            start = time.perf_counter()
            ray = verify_streaming(shield, opts, runner=ray_runner(None, num_cpus=2))
            t_ray = time.perf_counter() - start
            a, b = local.to_json(), ray.to_json()
            a["seconds"] = b["seconds"] = 0
            out.update(seconds=t_ray, local_1thread_s=t_local, identical=a == b,
                       states=local.states_checked)  # fmt: skip
        elif name == "cramped-position":
            from shieldkit.envs import make
            from shieldkit.shield import LearnedShield, ShieldConfig, shield_architecture
            from shieldkit.shield_meta import ShieldMeta
            from shieldkit.verify.positions import verify_positions

            env = make("overcooked", layout="cramped_room", agents=2, num_envs=1)
            import dataclasses

            config = ShieldConfig()
            meta = ShieldMeta(
                env_id="overcooked", layout="cramped_room", layout_text=None, agents=2,
                num_actions=6, obs_dim=env.obs_dim, state_dim=env.state_dim,
                env_config=json.loads(json.dumps(dataclasses.asdict(env.config))),
                architecture=shield_architecture(config),
            )  # fmt: skip
            torch.manual_seed(0)
            shield = LearnedShield(meta, config)
            start = time.perf_counter()
            result = verify_positions(shield, episodes=20, configurations=64)
            audit = result.position_audit or {}
            out.update(
                seconds=time.perf_counter() - start,
                states=result.states_checked,
                pose_pairs=audit["audit"]["pose_pairs"],
                unvisited=audit["audit"]["unvisited_pose_pairs"],
                certified=audit["ibp"]["certified"],
                total=audit["ibp"]["total"],
            )
        else:
            raise SystemExit(f"unknown case {name}")
    out["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    out["load_after"] = os.getloadavg()[0]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(TARGETS), help="comma-separated cases")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's own)")
    parser.add_argument("--case", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        print(json.dumps(run_case(args.case, args.threads)))
        return 0
    rows = []
    for name in args.cases.split(","):
        proc = subprocess.run(
            [sys.executable, __file__, "--case", name, "--threads", str(args.threads)],
            capture_output=True,
            text=True,
        )
        if proc.returncode:
            print(f"{name}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
            return 1
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    print()
    print("| case | states | seconds | target | ratio | peak RSS GB | target | notes |")
    print("|---|---|---|---|---|---|---|---|")
    missed = 0
    for r in rows:
        t_sec, t_mem = TARGETS[r["case"]]
        ratio = "" if t_sec is None else f"{r['seconds'] / t_sec:.2f}"
        mem_ok = "" if t_mem is None else f"< {t_mem:g}"
        missed += (t_sec is not None and r["seconds"] > t_sec) or (
            t_mem is not None and r["peak_rss_gb"] > t_mem
        )
        notes = []
        if "evaluation_s" in r:
            notes.append(
                f"evaluate {r['evaluation_s']:.1f} s, classify {r['classify_s']:.1f} s, "
                f"liveness {r['liveness_s']:.1f} s ({r['liveness_mb']:.0f} MiB), "
                f"{r['states'] / r['seconds']:,.0f} states/s on {r['threads']} threads, "
                f"load {r['load']:.1f}-{r['load_after']:.1f}"
            )
        if "peak_gflops" in r:
            notes.append(
                f"evaluation {r['eval_gflops']:.0f} GFLOP/s = {r['eval_gflops'] / r['peak_gflops']:.0%} "
                f"of the {r['peak_gflops']:.0f} GFLOP/s matmul peak"
            )
        if "local_1thread_s" in r:
            notes.append(
                f"local 1 thread {r['local_1thread_s']:.1f} s; speed-up "
                f"{r['local_1thread_s'] / r['seconds']:.2f}x; identical: {r['identical']}"
            )
        if "pose_pairs" in r:
            notes.append(
                f"{r['pose_pairs']} pose pairs ({r['unvisited']} never visited), bounds certify "
                f"{r['certified']} of {r['total']}"
            )
        print(
            f"| {r['case']} | {r['states']:,} | {r['seconds']:.1f} | "
            f"{'' if t_sec is None else f'< {t_sec:g}'} | {ratio} | {r['peak_rss_gb']:.2f} | "
            f"{mem_ok} | {'; '.join(notes)} |"
        )
    return 1 if missed else 0


if __name__ == "__main__":
    raise SystemExit(main())
