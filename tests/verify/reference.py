"""The references the verifier is tested against: an explicit edge list and full enumeration.

``goal_distances`` builds every allowed safe joint action of every state as an edge (from the
simulator's ``successor_table`` and ``pair_unsafe_tables``), reverses the edges into a
compressed sparse row table and searches it breadth first; ``joint_action_counts`` enumerates
the A^K joint actions of each state. Both are the plain statements of what
``verify.liveness`` (the implicit graph) and ``verify.statespace.safe_box_counts`` (agent by
agent) compute, and cost memory per edge or joint action, so they serve small state spaces.
"""

from __future__ import annotations

import numpy as np

from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, pair_unsafe_tables, successor_table
from shieldkit.verify.liveness import StateIndex, joint_view

MAX_EDGES = 60_000_000
"""Above this many (state, joint action) entries the search runs as a chunked fixpoint."""

CHUNK_CELLS = 4_000_000
"""(state, joint action) entries classified at a time."""


def _chunk_edges(
    layout: Layout,
    index: StateIndex,
    states: np.ndarray,
    allowed: np.ndarray | None,
    freeze_on_goal: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """``(state row [E], next state index [E])`` of every allowed safe joint action.

    ``states`` int ``[n, K, 2]``; ``allowed`` bool ``[n, K, A]`` or None for every action.
    """
    n, k = states.shape[:2]
    succ = index.floor_index(successor_table(layout, states, freeze_on_goal))  # [n, K, A]
    same, swap = pair_unsafe_tables(layout, states, freeze_on_goal)
    bad = same | swap
    shape = (n,) + (NUM_ACTIONS,) * k
    key = np.zeros(shape, dtype=np.int64)
    ok = np.ones(shape, dtype=bool)
    for i in range(k):
        key = key + (succ[:, i] * index.weights[i]).reshape(joint_view(k, (i,)))
        if allowed is not None:
            ok &= allowed[:, i].reshape(joint_view(k, (i,)))
        for j in range(i + 1, k):
            ok &= ~bad[:, i, j].reshape(joint_view(k, (i, j)))
    rows, flat = np.nonzero(ok.reshape(n, -1))
    return rows, index.table[key.reshape(n, -1)[rows, flat]]


def _bfs_backward(n: int, src: np.ndarray, dst: np.ndarray, goal: int) -> np.ndarray:
    """Distances to ``goal`` along edges src -> dst, by BFS over the reversed graph."""
    dist = np.full(n, -1, dtype=np.int64)
    if goal < 0:
        return dist
    order = np.argsort(dst, kind="stable")
    preds = src[order]
    indptr = np.searchsorted(dst[order], np.arange(n + 1))
    dist[goal] = 0
    frontier = np.array([goal], dtype=np.int64)
    level = 0
    while len(frontier):
        starts, ends = indptr[frontier], indptr[frontier + 1]
        lengths = ends - starts
        total = int(lengths.sum())
        if total == 0:
            break
        offsets = np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(total)
        cand = np.unique(preds[offsets])
        frontier = cand[dist[cand] < 0]
        level += 1
        dist[frontier] = level
    return dist


def _fixpoint_backward(
    layout: Layout,
    index: StateIndex,
    states: np.ndarray,
    allowed: np.ndarray | None,
    freeze_on_goal: bool,
    goal: int,
    chunk: int,
) -> np.ndarray:
    """The same distances as ``_bfs_backward`` in memory bounded by ``chunk`` states."""
    n = len(states)
    dist = np.full(n, -1, dtype=np.int64)
    if goal < 0:
        return dist
    dist[goal] = 0
    level = 0
    while True:
        reached = dist >= 0
        new = np.zeros(n, dtype=bool)
        for lo in range(0, n, chunk):
            al = None if allowed is None else allowed[lo : lo + chunk]
            rows, nxt = _chunk_edges(layout, index, states[lo : lo + chunk], al, freeze_on_goal)
            hit = np.zeros(min(chunk, n - lo), dtype=bool)
            hit[rows[reached[nxt]]] = True
            new[lo : lo + chunk] = hit & ~reached[lo : lo + chunk]
        if not new.any():
            return dist
        level += 1
        dist[new] = level


def goal_distances(
    layout: Layout,
    states: np.ndarray,
    allowed: np.ndarray | None,
    freeze_on_goal: bool = True,
    *,
    index: StateIndex | None = None,
    max_edges: int = MAX_EDGES,
) -> np.ndarray:
    """Fewest allowed safe joint actions from each state to the goal configuration.

    ``states`` int ``[N, K, 2]`` (every state of the layout), ``allowed`` bool ``[N, K, A]``
    (None: every action) -> int ``[N]``, -1 where the goal is unreachable.
    """
    n, k = states.shape[:2]
    idx = index if index is not None else StateIndex(layout, states)
    goal_pos = np.asarray(layout.goals[:k], dtype=np.int64)[None]
    goal = int(idx.lookup(goal_pos)[0])
    per_state = NUM_ACTIONS**k
    step = max(1, CHUNK_CELLS // per_state)
    if n * per_state > max_edges:
        return _fixpoint_backward(layout, idx, states, allowed, freeze_on_goal, goal, step)
    srcs, dsts = [], []
    for lo in range(0, n, step):
        al = None if allowed is None else allowed[lo : lo + step]
        rows, nxt = _chunk_edges(layout, idx, states[lo : lo + step], al, freeze_on_goal)
        srcs.append(rows + lo)
        dsts.append(nxt)
    src = np.concatenate(srcs) if srcs else np.zeros(0, dtype=np.int64)
    dst = np.concatenate(dsts) if dsts else np.zeros(0, dtype=np.int64)
    return _bfs_backward(n, src, dst, goal)


def joint_action_counts(
    layout: Layout,
    states: np.ndarray,
    allowed: np.ndarray,
    freeze_on_goal: bool = True,
    chunk_cells: int = 4_000_000,
) -> tuple[int, int, int]:
    """(safe joint actions, safe ones the shield blocks, allowed unsafe ones) over all states.

    Enumerates the A^K joint actions of each state, ``chunk_cells`` (state, joint action)
    entries at a time; the unsafe table of a joint action is the OR of its pairs' tables.
    The third count is a full-enumeration cross-check of the pairwise constraint (1) test.
    """
    n, k = states.shape[:2]
    per_state = NUM_ACTIONS**k
    step = max(1, chunk_cells // per_state)
    safe_total = blocked = allowed_unsafe = 0
    for lo in range(0, n, step):
        pos, al = states[lo : lo + step], allowed[lo : lo + step]
        same, swap = pair_unsafe_tables(layout, pos, freeze_on_goal)
        bad = same | swap
        m = len(pos)
        shape = (m,) + (NUM_ACTIONS,) * k
        joint_unsafe = np.zeros(shape, dtype=bool)
        joint_allowed = np.ones(shape, dtype=bool)
        for i in range(k):
            view = [m] + [1] * k
            view[1 + i] = NUM_ACTIONS
            joint_allowed &= al[:, i].reshape(view)
            for j in range(i + 1, k):
                view = [m] + [1] * k
                view[1 + i], view[1 + j] = NUM_ACTIONS, NUM_ACTIONS
                joint_unsafe |= bad[:, i, j].reshape(view)
        safe = ~joint_unsafe
        safe_total += int(safe.sum())
        blocked += int((safe & ~joint_allowed).sum())
        allowed_unsafe += int((joint_unsafe & joint_allowed).sum())
    return safe_total, blocked, allowed_unsafe
