"""Train shielded MAPPO on a lifelong warehouse fleet and certify its shield for every K.

One policy network and one local shield network, both shared by all agents
(``shieldkit.fleet_train``): the policy reads its POGEMA window, the shield its 12-cell
safety view; after training, cegis on the compositional check and, if needed, an exception
table make the shield certified for every number of agents on the map. Writes a run
directory (config.json, metrics.csv, shield.safetensors, policy.safetensors, summary.json);
``shieldkit verify OUT/shield.safetensors`` re-checks the shield.

    python examples/train_fleet.py --out runs/fleet-s0 --steps 200000 --seed 0
    python examples/train_fleet.py --out runs/fleet-u0 --unshielded
    python examples/train_fleet.py --out runs/fleet-f0 --init-policy runs/fleet-s0/policy.safetensors \
        --fixed-shield runs/fleet-s0/shield.safetensors --steps 20000    # fine-tune inside it

Exit status: 0 when the shield is certified (or the run is unshielded), 1 when it is not,
2 on bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import sys
from pathlib import Path
from typing import Any

import torch

from shieldkit.errors import ShieldkitError
from shieldkit.fleet_mappo import FleetMappoConfig
from shieldkit.fleet_train import load_policy, matmul_peak, train_fleet, write_run
from shieldkit.local_shield import LocalShield
from shieldkit.shield_io import load_shield


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line."""
    d = FleetMappoConfig()
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument("--map", default=d.map_name, help="training map (name or .map file)")
    p.add_argument("--agents", type=int, default=d.agents, help="K per env")
    p.add_argument("--envs", type=int, default=d.num_envs, help="B envs stepped together")
    p.add_argument("--steps", type=int, default=d.total_steps, help="joint env steps (all envs)")
    p.add_argument("--rollout-steps", type=int, default=d.rollout_steps, help="T per round")
    p.add_argument("--lr", type=float, default=d.lr, help="policy Adam learning rate")
    p.add_argument("--shield-lr", type=float, default=d.shield_lr, help="shield learning rate")
    p.add_argument("--entropy", type=float, default=d.entropy_coef, help="entropy coefficient")
    p.add_argument("--updates", type=int, default=d.updates, help="MAPPO Adam steps per round")
    p.add_argument(
        "--batch-sequences", type=int, default=d.batch_sequences, help="sequences per minibatch"
    )
    p.add_argument(
        "--progress-reward",
        type=float,
        default=d.progress_reward,
        help="shaping per move gained toward the goal (0: goal reward only)",
    )
    p.add_argument(
        "--free-moves",
        action="store_true",
        help="add every free move of a view to the shield's sets (safe whatever others do)",
    )
    p.add_argument(
        "--init-policy", help="start from this fleet policy file (fine-tuning) instead of a new one"
    )
    p.add_argument(
        "--fixed-shield",
        help="a certified local shield file to act inside, neither trained nor repaired",
    )
    p.add_argument("--cegis-rounds", type=int, default=d.cegis_rounds, help="cegis rounds")
    p.add_argument("--unshielded", action="store_true", help="unshielded MAPPO (no shield)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--profile", help="write cProfile statistics of the run to this file")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: see below)")
    p.add_argument("--quiet", action="store_true", help="print only the final lines")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Train, write the run directory, print the verdict; the exit status (module docstring)."""
    args = parse(argv)
    try:
        cfg = FleetMappoConfig(
            map_name=args.map,
            agents=args.agents,
            num_envs=args.envs,
            total_steps=args.steps,
            rollout_steps=args.rollout_steps,
            lr=args.lr,
            shield_lr=args.shield_lr,
            entropy_coef=args.entropy,
            updates=args.updates,
            batch_sequences=args.batch_sequences,
            cegis_rounds=args.cegis_rounds,
            progress_reward=args.progress_reward,
            free_moves=args.free_moves,
            shielded=not args.unshielded,
            seed=args.seed,
        )
    except ShieldkitError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def show(row: dict[str, float]) -> None:
        if not args.quiet:
            print(
                f"round {int(row['round']):4d}  {int(row['agent_steps']):>11,} agent-steps  "
                f"{row['seconds']:7.1f} s  goals/agent/1000 {row['goals_per_agent_1000']:6.2f}  "
                f"collisions/agent/1000 {row['collisions_per_agent_1000']:6.2f}  "
                f"stay-only {row['stay_only_share']:.3f}",
                flush=True,
            )

    # On a shared machine torch's second thread was measured making a 128-128 MLP step 14x
    # slower (0.65 s against 0.046 s at load 15); one thread per run scales with processes.
    torch.set_num_threads(args.threads)
    profiler = cProfile.Profile() if args.profile else None
    try:
        peak = matmul_peak()
        if profiler is not None:
            profiler.enable()
        init = load_policy(args.init_policy)[0] if args.init_policy else None
        fixed: Any = load_shield(args.fixed_shield) if args.fixed_shield else None
        if fixed is not None and not isinstance(fixed, LocalShield):
            raise ShieldkitError(f"{args.fixed_shield}: not a local-view shield")
        run = train_fleet(cfg, progress=show, policy=init, fixed_shield=fixed)
        if profiler is not None:
            profiler.disable()
        out = write_run(run, args.out, peak)
    except (ShieldkitError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if profiler is not None:
        Path(args.profile).parent.mkdir(parents=True, exist_ok=True)
        pstats.Stats(profiler).dump_stats(args.profile)
    t = run.times
    total = t.rollout + t.shield_update + t.mappo_update
    print(
        f"trained     {int(run.metrics[-1]['agent_steps']):,} agent-steps in {total:.1f} s: "
        f"rollout {t.rollout:.1f} s, shield {t.shield_update:.1f} s, MAPPO {t.mappo_update:.1f} s"
    )
    print(f"wrote       {out} ({dataclasses.asdict(cfg)['map_name']}, K = {cfg.agents})")
    if run.shield is None:
        print("shield      none (unshielded MAPPO)")
        return 0
    c = run.certification
    print(
        f"certified   {c['certified']} for every K on {cfg.map_name} "
        f"(networks alone: {c['network_certified']}, exceptions: {c['exceptions']:,})"
    )
    return 0 if run.certified else 1


if __name__ == "__main__":
    sys.exit(main())
