"""How far a finished ISR run's final shield generalises to collisions the run never tried.

For each shielded gridworld run (K = 2): every unsafe individual-action pair (a_1, a_2) of
every state the run visited (its replay buffer), split into the pairs the run took at least
once and the ones it never took, and classed by what the two agents do (as in
``residual.py``: ``move`` into a free cell, ``stay``, ``bump`` into a wall; ``swap`` when they
trade cells). Of the never-taken pairs, the fraction the final shield blocks (a_1 outside
H_1(s) or a_2 outside H_2(s)): the shield can only have learned those from other states.

Usage (from the repository root):
    .venv/bin/python -m experiments.generalization OUT.md RUN_DIR...
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.checkpoint import load_checkpoint
from shieldkit.envs.base import joint_action_grid
from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    Layout,
    decode_positions,
    encode_obs,
    enumerate_states,
    load_layout,
    next_positions,
    pair_unsafe_tables,
)
from shieldkit.shield_io import load_shield


def pair_kinds(layout: Layout, states: np.ndarray) -> np.ndarray:
    """Kind of every (state, a_1, a_2): str ``[N, A, A]``, e.g. ``move+stay``, ``swap``."""
    n, a = len(states), NUM_ACTIONS
    joint = joint_action_grid(a, 2)
    pos = np.repeat(states[:, None], a * a, axis=1)
    nxt, bumped = next_positions(layout, pos, np.broadcast_to(joint, (n, a * a, 2)))
    moved = (nxt != pos).any(-1)
    label = np.where(moved, "move", np.where(bumped, "bump", "stay"))
    ordered = np.sort(label, axis=-1)
    kinds: np.ndarray = np.char.add(np.char.add(ordered[..., 0], "+"), ordered[..., 1])
    return kinds.reshape(n, a, a)


def run_pairs(run: Path) -> dict[str, Any]:
    """What the shielded ISR run ``run`` did, pair by pair, from its final shield's metadata
    and its replay buffer: ``shield``; ``obs`` of every state [N, 2, obs_dim]; ``unsafe``,
    ``kinds`` and ``taken`` (the run took it at least once) [N, A, A]; ``visited`` [N]; and
    ``visited_state`` [B, T], the state index of every held step of every environment."""
    shield = load_shield(run)
    if shield.meta.env_id != "gridworld" or shield.meta.agents != 2:
        raise SystemExit(f"{run}: needs a gridworld shield with 2 agents")
    layout = load_layout(shield.meta.layout or "isr")
    states = enumerate_states(layout, 2)
    same, swap = pair_unsafe_tables(layout, states)
    unsafe = (same | swap)[:, 0, 1]
    buffer = load_checkpoint(run / "checkpoint.pt")["buffer"]
    envs, held = buffer["unsafe"].shape
    n = envs * held
    positions = decode_positions(layout, buffer["obs"].reshape(n, 2, -1)[:, 0])
    index = {p.tobytes(): i for i, p in enumerate(states)}
    visited_state = np.array([index[p.tobytes()] for p in positions])
    actions = buffer["joint_actions"].reshape(n, 2).astype(np.int64)
    taken = np.zeros(unsafe.shape, dtype=bool)
    taken[visited_state, actions[:, 0], actions[:, 1]] = True
    visited = np.zeros(len(states), dtype=bool)
    visited[visited_state] = True
    return {
        "shield": shield,
        "obs": encode_obs(layout, states),
        "unsafe": unsafe,
        "kinds": np.where(swap[:, 0, 1], "swap", pair_kinds(layout, states)),
        "taken": taken,
        "visited": visited,
        "visited_state": visited_state.reshape(envs, held),
    }


def generalisation_rows(run: Path) -> tuple[Counter[str], Counter[str], Counter[str]]:
    """(never-taken unsafe pairs, of them blocked, taken unsafe pairs) by kind, for ``run``."""
    data = run_pairs(run)
    unsafe, kinds, taken, visited = (data[k] for k in ("unsafe", "kinds", "taken", "visited"))
    allowed = np.asarray(data["shield"].allowed(data["obs"]))
    permitted = allowed[:, 0, :, None] & allowed[:, 1, None, :]
    relevant = unsafe & visited[:, None, None]
    never, blocked, tried = Counter[str](), Counter[str](), Counter[str]()
    for kind in np.unique(kinds[relevant]):
        of_kind = relevant & (kinds == kind)
        never[kind] = int((of_kind & ~taken).sum())
        blocked[kind] = int((of_kind & ~taken & ~permitted).sum())
        tried[kind] = int((of_kind & taken).sum())
    return never, blocked, tried


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("runs", type=Path, nargs="+")
    args = parser.parse_args()
    results = [generalisation_rows(run) for run in args.runs]
    kinds = sorted({k for never, _, _ in results for k in never})
    head = " | ".join(f"{k}: blocked / never taken (taken)" for k in kinds)
    lines = [f"| run | {head} | all kinds |", "|---|" + "---|" * (len(kinds) + 1)]
    for run, (never, blocked, tried) in zip(args.runs, results):
        cells = [f"{blocked[k]} / {never[k]} ({tried[k]})" for k in kinds]
        total = sum(never.values())
        share = sum(blocked.values()) / total if total else float("nan")
        lines.append(f"| {run} | " + " | ".join(cells) + f" | {share:.0%} of {total} |")
        print(lines[-1], flush=True)
    args.out.write_text(
        "Generated by `experiments/generalization.py`: the unsafe individual-action pairs "
        "of every state each run visited, by kind; `blocked / never taken` counts the pairs "
        "the run never took there that its final shield blocks anyway, `(taken)` the pairs it "
        "took at least once.\n\n" + "\n".join(lines) + "\n"
    )


if __name__ == "__main__":
    main()
