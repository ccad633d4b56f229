"""Property (3), liveness: from every state the agents can still all reach their goals.

Constraints (1) and (2) say nothing about usefulness: a table that lets every agent only stay
satisfies both in every state. Liveness asks, for every state s, whether some sequence of
joint actions, each in H_1 x ... x H_K of the state it is taken in and each safe, leads from
s to the goal configuration (agent i on goal i). A collision ends the episode, so an unsafe
joint action is no edge of the graph; the goal configuration ends the episode too.

It is decided exactly by a backward breadth-first search from the goal over the enumerated
states: the edges s -> s' (one per allowed safe joint action) are built chunk by chunk from
the simulator's own successor and pair-unsafety tables (``successor_table``,
``pair_unsafe_tables``), reversed into a compressed sparse row table, and searched level by
level. The same search over *every* safe joint action gives the states the map itself
deadlocks (no safe joint actions at all reach the goal, e.g. a goal in a dead end that another
agent's goal blocks); those are reported apart and do not fail the shield.

Where the edge list would not fit in memory (``max_edges``), a chunked fixpoint iteration
gives the same distances in bounded memory, more slowly.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, pair_unsafe_tables, successor_table
from shieldkit.verify.results import Liveness, positions_key

MAX_EDGES = 60_000_000
"""Above this many (state, joint action) entries the search runs as a chunked fixpoint."""

CHUNK_CELLS = 4_000_000
"""(state, joint action) entries classified at a time."""


class EvaluatedStates(Protocol):
    """What the search reads of a shield evaluation (``verify.exhaustive.ShieldEvaluation``)."""

    @property
    def layout(self) -> Layout:
        """The layout."""
        ...

    @property
    def agents(self) -> int:
        """K."""
        ...

    @property
    def states(self) -> np.ndarray:
        """int ``[N, K, 2]``: every state of the layout."""
        ...

    @property
    def allowed(self) -> np.ndarray:
        """bool ``[N, K, A]``: H_i(s)."""
        ...

    @property
    def freeze_on_goal(self) -> bool:
        """Whether an agent on its goal ignores its actions."""
        ...


@dataclass(frozen=True)
class LivenessFindings:
    """Distances to the goal configuration, under the shield and under every safe action."""

    distance: np.ndarray
    """int ``[N]``: fewest allowed safe joint actions from state n to the goal (-1: none)."""
    map_distance: np.ndarray
    """int ``[N]``: the same over every safe joint action (-1: the map deadlocks state n)."""
    goal_index: int
    """Index of the goal configuration among the states (-1 if it is not among them)."""
    seconds: float
    """Time of both searches."""

    @property
    def live(self) -> np.ndarray:
        """bool ``[N]``: the goal is reachable under the shield."""
        return self.distance >= 0

    @property
    def map_live(self) -> np.ndarray:
        """bool ``[N]``: the goal is reachable with safe joint actions at all."""
        return self.map_distance >= 0

    @property
    def deadlocked(self) -> np.ndarray:
        """bool ``[N]``: the shield, not the map, keeps state n from the goal."""
        return self.map_live & ~self.live


class StateIndex:
    """Positions -> index into an enumerated state array, by a dense floor-cell key table."""

    def __init__(self, layout: Layout, states: np.ndarray) -> None:
        self.floor_of = np.full(layout.height * layout.width, -1, dtype=np.int64)
        floor = layout.floor_cells
        self.floor_of[floor[:, 0] * layout.width + floor[:, 1]] = np.arange(len(floor))
        self.width = layout.width
        self.num_floor = len(floor)
        self.agents = int(states.shape[1])
        self.weights = self.num_floor ** np.arange(self.agents, dtype=np.int64)
        self.table = np.full(self.num_floor**self.agents, -1, dtype=np.int64)
        self.table[self.keys(states)] = np.arange(len(states))

    def floor_index(self, cells: np.ndarray) -> np.ndarray:
        """Floor-cell index of ``(row, col)`` positions ``[..., 2] -> [...]``."""
        return self.floor_of[cells[..., 0] * self.width + cells[..., 1]]

    def keys(self, states: np.ndarray) -> np.ndarray:
        """Dense key of states int ``[N, K, 2] -> [N]``."""
        return (self.floor_index(states) * self.weights).sum(axis=-1)

    def lookup(self, states: np.ndarray) -> np.ndarray:
        """Index of states int ``[N, K, 2]`` (-1 when not enumerated)."""
        return self.table[self.keys(states)]


def _joint_view(k: int, axes: tuple[int, ...]) -> list[int]:
    """Reshape ``[n, A..]`` to ``[n, 1.., A at axes.., 1]``, to broadcast over A^K joints."""
    view = [-1] + [1] * k
    for axis in axes:
        view[1 + axis] = NUM_ACTIONS
    return view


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
        key = key + (succ[:, i] * index.weights[i]).reshape(_joint_view(k, (i,)))
        if allowed is not None:
            ok &= allowed[:, i].reshape(_joint_view(k, (i,)))
        for j in range(i + 1, k):
            ok &= ~bad[:, i, j].reshape(_joint_view(k, (i, j)))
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


def check_liveness(ev: EvaluatedStates, max_edges: int = MAX_EDGES) -> LivenessFindings:
    """Property (3) on an evaluated shield (``ev`` must cover every state of the layout)."""
    start = time.perf_counter()
    index = StateIndex(ev.layout, ev.states)
    dist, map_dist = (
        goal_distances(
            ev.layout, ev.states, allowed, ev.freeze_on_goal, index=index, max_edges=max_edges
        )
        for allowed in (ev.allowed, None)
    )
    goal_pos = np.asarray(ev.layout.goals[: ev.agents], dtype=np.int64)[None]
    goal = int(index.lookup(goal_pos)[0])
    return LivenessFindings(dist, map_dist, goal, time.perf_counter() - start)


def liveness_summary(ev: EvaluatedStates, found: LivenessFindings) -> Liveness:
    """The ``liveness`` part of a VerificationResult."""
    dead = np.flatnonzero(found.deadlocked)
    map_dead = np.flatnonzero(~found.map_live)
    goal = positions_key(np.asarray(ev.layout.goals[: ev.agents]))
    return Liveness(
        holds=not len(dead),
        deadlocked=tuple(positions_key(ev.states[s]) for s in dead),
        map_deadlocked=tuple(positions_key(ev.states[s]) for s in map_dead),
        live_states=int(found.live.sum()),
        goal=goal,
        seconds=found.seconds,
    )


def progress_joint_actions(
    ev: EvaluatedStates, found: LivenessFindings
) -> tuple[np.ndarray, np.ndarray]:
    """One way out of each deadlocked state: ``(state indices [M], joint actions [M, K])``.

    For each state the shield deadlocks, a safe joint action (from all A^K, allowed or not)
    whose next state is live under the shield if one is (fewest steps to the goal first),
    else one that is a step closer to the goal over every safe joint action. Allowing it
    (together with what it leads to) is what liveness asks of the shield there.
    """
    dead = np.flatnonzero(found.deadlocked)
    k = ev.agents
    if not len(dead):
        return dead, np.zeros((0, k), dtype=np.int64)
    index = StateIndex(ev.layout, ev.states)
    states = ev.states[dead]
    n = len(dead)
    succ = index.floor_index(successor_table(ev.layout, states, ev.freeze_on_goal))
    same, swap = pair_unsafe_tables(ev.layout, states, ev.freeze_on_goal)
    bad = same | swap
    shape = (n,) + (NUM_ACTIONS,) * k
    key = np.zeros(shape, dtype=np.int64)
    safe = np.ones(shape, dtype=bool)
    for i in range(k):
        key = key + (succ[:, i] * index.weights[i]).reshape(_joint_view(k, (i,)))
        for j in range(i + 1, k):
            safe &= ~bad[:, i, j].reshape(_joint_view(k, (i, j)))
    nxt = index.table[key.reshape(n, -1)]
    big = np.int64(len(ev.states) + 1)
    shield_d = np.where(nxt >= 0, found.distance[np.maximum(nxt, 0)], -1)
    map_d = np.where(nxt >= 0, found.map_distance[np.maximum(nxt, 0)], -1)
    score = np.where(shield_d >= 0, shield_d, np.where(map_d >= 0, big + map_d, 4 * big))
    score = np.where(safe.reshape(n, -1), score, 8 * big)
    best = score.argmin(axis=1)
    joint = np.stack(np.unravel_index(best, (NUM_ACTIONS,) * k), axis=1).astype(np.int64)
    return dead, joint
