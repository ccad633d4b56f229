"""Learn a local-view shield on the warehouse fleet map and certify it for every K.

Collects random-play transitions on ISR (K = 2..4) and on the fleet env (K agents on the
warehouse map, freeze on goal), trains one shared network (``shieldkit.local_learning``), runs
cegis on the compositional check of the warehouse map, repairs with an exception table if
needed, saves the shield, and then drives ``--robots`` random robots under it for ``--steps``
steps, counting collisions and how often a moving robot's set is {stay} alone.

    python examples/learn_local_shield.py --out /tmp/local.safetensors
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from shieldkit.envs.gridworld import Layout, load_layout
from shieldkit.envs.local_view import views
from shieldkit.envs.maps import load_map
from shieldkit.envs.registry import make
from shieldkit.local_learning import (
    LocalData,
    LocalLearnConfig,
    collect_fleet,
    collect_gridworld,
    learn_local_shield,
    stay_only_share,
)


def drive(shield, map_name: str, robots: int, steps: int, seed: int) -> dict[str, float]:
    """Random robots that pick uniformly among their allowed actions."""
    env = make("fleet", layout=map_name, agents=robots, num_envs=1, seed=seed)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    collisions = 0
    shares = []
    for _ in range(steps):
        codes = views(env.grid.walls, env.positions, env.frozen, None, shield.spec)
        allowed = shield.allowed_for_views(codes.ravel()).reshape(*codes.shape, -1)
        shares.append(stay_only_share(shield, codes, env.frozen))
        score = rng.random(allowed.shape) * allowed
        _, _, _, _, info = env.step(score.argmax(axis=-1))
        collisions += int(info["collisions"].sum())
    return {"collisions": collisions, "stay_only_share": float(np.mean(shares))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="warehouse-10-20-10-2-1")
    parser.add_argument("--fleet-agents", type=int, default=32)
    parser.add_argument("--fleet-steps", type=int, default=20_000, help="joint steps x envs")
    parser.add_argument("--isr-steps", type=int, default=20_000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="local_shield.safetensors")
    args = parser.parse_args()
    t0 = time.perf_counter()
    isr = load_layout("isr")
    data = LocalData.empty()
    for k in (2, 3, 4):
        data = data.merge(collect_gridworld(isr, k, args.isr_steps, seed=args.seed + k))
    data = data.merge(collect_fleet(args.map, args.fleet_agents, args.fleet_steps, seed=args.seed))
    print(
        f"collected   {data.transitions:,} agent-steps, {len(data):,} distinct (view, action) "
        f"rows, {int(data.unsafe.sum()):,} unsafe, {time.perf_counter() - t0:.1f} s"
    )
    grid = load_map(args.map)
    # A gridworld layout needs a goal digit; the check enumerates every frozen flag anyway.
    warehouse = Layout.parse(grid.to_text().replace(".", "0", 1), grid.name)
    result = learn_local_shield(
        data, [warehouse], LocalLearnConfig(rounds=args.rounds, seed=args.seed)
    )
    for r in result.rounds:
        print(
            f"round {r.round}     {r.violations:,} violating hits, {r.counterexamples:,} rows "
            f"added, {r.seconds:.1f} s"
        )
    print(
        f"trained     {result.train_seconds:.1f} s; networks alone certified: "
        f"{result.network_certified}; exceptions: {result.exceptions:,}"
    )
    print(
        f"certified   {result.certified} for every K on {args.map} (total {result.seconds:.1f} s)"
    )
    path = result.shield.save(args.out)
    print(f"saved       {path}")
    run = drive(result.shield, args.map, args.robots, args.steps, args.seed)
    print(
        f"drive       {args.robots} robots x {args.steps} steps: {run['collisions']} collisions, "
        f"set = {{stay}} in {run['stay_only_share']:.1%} of moving robot-steps"
    )


if __name__ == "__main__":
    main()
