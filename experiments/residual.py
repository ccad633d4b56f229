"""What is left: the collisions a finished ISR run's final shield still permits, and whether
the run ever tried them.

For each shielded gridworld run: the exhaustive verification's violations (state, joint
action), each classed by what the two agents do (``move``: into a free cell, ``stay``: action
0 or frozen on its goal, ``bump``: into a wall, so it stays), the states' visit counts in the
run's replay buffer, and how many of the violating joint actions the run had ever taken in
that state. Then the deployed system: ``--episodes`` fresh episodes of the final policy under
the final shield (``shieldkit.policy_io.shielded_sampler``), no learning, counting collisions.

Usage (from the repository root):
    .venv/bin/python -m experiments.residual OUT.md [--episodes 5000] RUN_DIR...
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from shieldkit.checkpoint import load_checkpoint
from shieldkit.envs import make
from shieldkit.envs.gridworld import decode_positions, load_layout, next_positions
from shieldkit.policy_io import load_policy, shielded_sampler
from shieldkit.shield_io import load_shield
from shieldkit.verify.exhaustive import verify_exhaustive


def agent_kind(moved: bool, bumped: bool) -> str:
    """``move`` (it changes cell), ``bump`` (a wall blocks it) or ``stay`` (action 0, or
    frozen on its goal)."""
    return "move" if moved else "bump" if bumped else "stay"


def residual_row(run: Path) -> dict[str, object]:
    """Violations of the final shield of ``run``, and how the run's data relates to them."""
    shield = load_shield(run)
    result = verify_exhaustive(shield)
    layout = load_layout(shield.meta.layout or "isr")
    buffer = load_checkpoint(run / "checkpoint.pt")["buffer"]
    n = int(buffer["unsafe"].size)
    obs = buffer["obs"].reshape(n, shield.meta.agents, -1)[:, 0]
    positions = decode_positions(layout, obs)
    actions = buffer["joint_actions"].reshape(n, -1)
    keys = [p.tobytes() for p in positions]
    visits = Counter(keys)
    tried = Counter((k, a.tobytes()) for k, a in zip(keys, actions.astype(np.int64)))
    kinds: Counter[str] = Counter()
    states: dict[bytes, list[bytes]] = {}
    for v in result.violations:
        pos = np.asarray(v.positions, dtype=np.int64)
        act = np.asarray(v.joint_action, dtype=np.int64)
        nxt, bumped = next_positions(layout, pos[None], act[None])
        moved = (nxt[0] != pos).any(axis=-1)
        labels = sorted(agent_kind(bool(moved[i]), bool(bumped[0, i])) for i in range(2))
        kinds[f"{v.kind}: {labels[0]}+{labels[1]}"] += 1
        states.setdefault(pos.tobytes(), []).append(act.tobytes())
    state_visits = [visits[k] for k in states]
    ever_tried = sum(tried[(k, a)] > 0 for k, acts in states.items() for a in acts)
    return {
        "states": len(states),
        "violations": len(result.violations),
        "kinds": kinds,
        "visits_median": float(np.median(state_visits)) if state_visits else 0.0,
        "unvisited": sum(v == 0 for v in state_visits),
        "tried": ever_tried,
    }


def deployed(run: Path, episodes: int, seed: int = 123) -> tuple[int, int, float]:
    """(episodes, unsafe steps, mean return) of the final policy under the final shield."""
    policy, meta = load_policy(run)
    shield = load_shield(run)
    env = make(meta["env_id"], layout=meta["layout"], agents=meta["agents"], num_envs=64)
    act = shielded_sampler(policy, shield, seed=seed)
    obs, _ = env.reset(seed=seed)
    done_episodes, unsafe, ret, returns = 0, 0, np.zeros(64), []
    while done_episodes < episodes:
        obs, reward, terminated, truncated, info = env.step(act(obs))
        unsafe += int(np.asarray(info["unsafe"]).sum())
        ret += reward
        done = np.asarray(terminated) | np.asarray(truncated)
        done_episodes += int(done.sum())
        returns.extend(ret[done].tolist())
        ret[done] = 0.0
    return done_episodes, unsafe, float(np.mean(returns))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--episodes", type=int, default=5000)
    args = parser.parse_args()
    lines = [
        "| run | permitted-collision states | violations | by kind | visits of those states "
        "(median) | violating joint actions ever tried | deployed: episodes / unsafe / return |",
        "|---|---|---|---|---|---|---|",
    ]
    for run in args.runs:
        r = residual_row(run)
        kinds = r["kinds"]
        assert isinstance(kinds, Counter)
        by_kind = ", ".join(f"{k} {c}" for k, c in sorted(kinds.items()))
        eps, unsafe, ret = deployed(run, args.episodes)
        lines.append(
            f"| {run} | {r['states']} | {r['violations']} | {by_kind} | {r['visits_median']:.0f}"
            f" ({r['unvisited']} unvisited) | {r['tried']} | {eps:,} / {unsafe} / {ret:.1f} |"
        )
        print(lines[-1], flush=True)
    args.out.write_text(
        "Generated by `experiments/residual.py` (exhaustive verification of each final "
        f"shield; deployed: {args.episodes:,} fresh episodes of the final policy under the "
        "final shield, seed 123, no learning).\n\n" + "\n".join(lines) + "\n"
    )


if __name__ == "__main__":
    main()
