"""Property (3), liveness: from every state the agents can still all reach their goals.

Constraints (1) and (2) say nothing about usefulness: a table that lets every agent only stay
satisfies both in every state. Liveness asks, for every state s, whether some sequence of
joint actions, each in H_1 x ... x H_K of the state it is taken in and each safe, leads from
s to the goal configuration (agent i on goal i). A collision ends the episode, so an unsafe
joint action is no edge of the graph; the goal configuration ends the episode too.

It is decided exactly by a backward breadth-first search from the goal over the implicit
state graph (``implicit_goal_distances``): the predecessors of each frontier state are
computed from the simulator's per-agent successor tables (``verify.statespace.PairTables``:
wall blocking and goal freezing) and filtered by safety and by the shield's sets, packed as
5-bit masks per agent; no edge list is built, so the memory is a few bytes per state (K = 4
and maps of tens of millions of states). The same search over *every* safe joint action
gives the states the map itself deadlocks (no safe joint actions at all reach the goal, e.g.
a goal in a dead end that another agent's goal blocks); those are reported apart and do not
fail the shield. The streaming check needs only which states those are, so its map search
(``map_live_keys``) decides just the states the shield's search left unreached: the shield's
live states are map-live already. ``check_liveness`` gives both searches' distances.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, pair_unsafe_tables, successor_table
from shieldkit.verify.results import Liveness, positions_key
from shieldkit.verify.statespace import PairTables, StateSpace, bits_to_codes, tables_for


class EvaluatedStates(Protocol):
    """What the search reads of a shield evaluation (``verify.evaluation.ShieldEvaluation``)."""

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


def joint_view(k: int, axes: tuple[int, ...]) -> list[int]:
    """Reshape ``[n, A..]`` to ``[n, 1.., A at axes.., 1]``, to broadcast over A^K joints."""
    view = [-1] + [1] * k
    for axis in axes:
        view[1 + axis] = NUM_ACTIONS
    return view


def check_liveness(ev: EvaluatedStates) -> LivenessFindings:
    """Property (3) on an evaluated shield (``ev`` must cover every state of the layout), by
    the implicit graph's backward searches: under the shield's sets and under every action
    (the map's distances are what ``progress_joint_actions`` steps along)."""
    start = time.perf_counter()
    space, tables = tables_for(ev.layout, ev.agents, ev.freeze_on_goal)
    keys = DenseKeys(space, tables)
    valid = keys.valid_flags()
    key = keys.keys(space.floor_index(ev.states))  # [N]: ev's rows, in whatever order
    packed = np.zeros(keys.size, dtype=np.uint32)
    packed[key] = keys.pack(bits_to_codes(ev.allowed))
    dist, map_dist = (
        implicit_goal_distances(space, tables, codes, keys=keys, valid=valid)[key]
        for codes in (packed, None)
    )
    goal = np.flatnonzero(key == keys.keys(space.goal_cells()[None])[0])
    return LivenessFindings(
        dist.astype(np.int64),
        map_dist.astype(np.int64),
        int(goal[0]) if len(goal) else -1,
        time.perf_counter() - start,
    )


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
        key = key + (succ[:, i] * index.weights[i]).reshape(joint_view(k, (i,)))
        for j in range(i + 1, k):
            safe &= ~bad[:, i, j].reshape(joint_view(k, (i, j)))
    nxt = index.table[key.reshape(n, -1)]
    big = np.int64(len(ev.states) + 1)
    shield_d = np.where(nxt >= 0, found.distance[np.maximum(nxt, 0)], -1)
    map_d = np.where(nxt >= 0, found.map_distance[np.maximum(nxt, 0)], -1)
    score = np.where(shield_d >= 0, shield_d, np.where(map_d >= 0, big + map_d, 4 * big))
    score = np.where(safe.reshape(n, -1), score, 8 * big)
    best = score.argmin(axis=1)
    joint = np.stack(np.unravel_index(best, (NUM_ACTIONS,) * k), axis=1).astype(np.int64)
    return dead, joint


# -- the implicit graph: bounded memory for K = 4 and large maps ------------------------------

FRONTIER_BLOCK = 65_536
"""Frontier states expanded at a time by ``implicit_goal_distances``."""

PAD_UP_TO = 1 << 18
"""A frontier block whose candidates, every agent padded to the widest predecessor count, are
at most this many is expanded as one group: a few larger array operations instead of one
round per group where the frontier is small (K = 2, the first and last levels)."""


class DenseKeys:
    """States as dense keys sum_i c_i F^(K-1-i) over floor-cell indices, with per-key tables.

    The candidate predecessors of a state are sums of one digit per agent, so a block of them
    is one broadcast addition. F^K is close to the state count (F! / (F - K)!: 86% for ISR
    with K = 4, 92% for a 74-cell map), so tables over the keys cost little more than tables
    over the states and need no ranking in the search's inner loop. Agent 0's cell is the
    most significant digit, so the keys of states are in the order of the states' indices
    (both are lexicographic in the cells): the r-th state is the r-th valid key, and tables
    convert between the two orders without ranking a state.
    """

    def __init__(self, space: StateSpace, tables: PairTables) -> None:
        self.space = space
        k, f = space.agents, space.num_floor
        self.base = f
        self.size = f**k
        self.dtype = np.int32 if self.size < 2**31 else np.int64
        self.weights = (f ** np.arange(k - 1, -1, -1, dtype=np.int64)).astype(self.dtype)
        counts = np.diff(tables.pred_ptr, axis=1)  # [K, F]
        self.counts = counts
        width = int(counts.max())
        pred = np.zeros((k, f, width), dtype=np.int64)
        for i in range(k):
            for c in range(f):
                lo, hi = tables.pred_ptr[i, c], tables.pred_ptr[i, c + 1]
                pred[i, c, : hi - lo] = tables.pred_cells[i, lo:hi]
        self.pred = pred
        """int64 ``[K, F, W]``: the slot-th cell from which agent i reaches cell c."""
        self.pred_moves = np.take_along_axis(
            tables.moves.transpose(0, 2, 1), pred, axis=2
        )  # [K, F(target), W]: actions of agent i from that cell to c
        self.pred_digit = (pred * self.weights[:, None, None].astype(np.int64)).astype(self.dtype)
        self.radix = int(width + 1)
        self._valid: np.ndarray | None = None
        self._block_rank: np.ndarray | None = None

    def keys(self, cells: np.ndarray) -> np.ndarray:
        """Dense keys of floor-cell indices ``[n, K]``."""
        c = np.asarray(cells, dtype=np.int64)
        return (c * self.weights.astype(np.int64)).sum(axis=1).astype(self.dtype)

    def cells(self, keys: np.ndarray) -> np.ndarray:
        """Floor-cell indices ``[n, K]`` of dense keys ``[n]``."""
        k = np.asarray(keys, dtype=self.dtype)
        out = np.empty((len(k), self.space.agents), dtype=self.dtype)
        for i in reversed(range(self.space.agents)):
            k, out[:, i] = np.divmod(k, self.dtype(self.base))
        return out

    def nbytes(self, with_codes: bool) -> int:
        """Bytes of one search's tables: int32 distances and the unvisited flags over the
        keys, and the packed allowed masks (uint32 per key) when the shield's sets count."""
        return self.size * (4 + 1 + (4 if with_codes else 0))

    def valid_flags(self, chunk: int = 1 << 20) -> np.ndarray:
        """bool ``[F^K]``: True on the keys of states (distinct cells). Computed once; the
        array is shared, so callers copy it before changing it."""
        if self._valid is None:
            flags = np.empty(self.size, dtype=bool)
            k = self.space.agents
            for lo in range(0, self.size, chunk):
                cells = self.cells(np.arange(lo, min(self.size, lo + chunk), dtype=self.dtype))
                ok = np.ones(len(cells), dtype=bool)
                for i in range(k):
                    for j in range(i + 1, k):
                        ok &= cells[:, i] != cells[:, j]
                flags[lo : lo + len(cells)] = ok
            self._valid = flags
        return self._valid

    def rank_keys(self, lo: int, hi: int, block: int = 1 << 16) -> np.ndarray:
        """Keys of the states of index lo, ..., hi - 1: the lo-th to (hi - 1)-th valid keys."""
        valid = self.valid_flags()
        if self._block_rank is None:
            per_block = np.add.reduceat(valid, np.arange(0, self.size, block), dtype=np.int64)
            self._block_rank = np.concatenate([[0], np.cumsum(per_block)])
        ranks = self._block_rank
        first = int(np.searchsorted(ranks, lo, side="right")) - 1
        last = int(np.searchsorted(ranks, hi, side="left"))
        keys = first * block + np.flatnonzero(valid[first * block : last * block])
        start = lo - int(ranks[first])
        return keys[start : start + hi - lo].astype(self.dtype)

    @staticmethod
    def pack(codes: np.ndarray) -> np.ndarray:
        """The masks ``codes`` uint8 ``[n, K]`` as one uint32 ``[n]`` each (5 bits per agent)."""
        packed = np.zeros(len(codes), dtype=np.uint32)
        for i in range(codes.shape[1]):
            packed |= codes[:, i].astype(np.uint32) << np.uint32(5 * i)
        return packed

    def pack_codes(self, lo: int, codes: np.ndarray, out: np.ndarray) -> None:
        """Write the masks ``codes`` uint8 ``[n, K]`` of states lo, lo + 1, ... into ``out``
        uint32 ``[F^K]`` at their keys."""
        out[self.rank_keys(lo, lo + len(codes))] = self.pack(codes)

    def by_rank(self, values: np.ndarray) -> np.ndarray:
        """``values`` ``[F^K]`` over the keys -> ``[N]`` in state index order."""
        return values[self.valid_flags()]


def _predecessors(
    keys: DenseKeys,
    tables: PairTables,
    targets: np.ndarray,
    unvisited: np.ndarray,
    packed: np.ndarray | None,
) -> np.ndarray:
    """Keys of the states not reached yet with an allowed safe joint action into one of
    ``targets`` (floor cells int ``[m, K]``), possibly repeated.

    Per agent, the cells from which one of its actions reaches its target cell (the
    simulator's successor table, goal freezing included); the candidates are their products
    (the frontier grouped by how many each agent has, so no slot is wasted), filtered by
    ``unvisited`` (bool over the keys: a state not reached yet). Whether a transition p -> s'
    is safe depends on p and s' only (s' has distinct cells, so only a swap can make it
    unsafe), and it is allowed when every agent i has an action in H_i(p) that takes p_i to
    s'_i. ``packed`` uint32 over the keys: the H_i as 5-bit masks (None: every action).
    """
    k = keys.space.agents
    cnt = keys.counts[np.arange(k)[None, :], targets]  # [m, K]
    width = keys.pred.shape[2]
    padded = len(targets) * width**k <= PAD_UP_TO
    if padded:
        groups = [(np.arange(len(targets)), [width] * k)]
    else:
        sig = (cnt * keys.radix ** np.arange(k)).sum(axis=1)
        order = np.argsort(sig, kind="stable")
        bounds = np.flatnonzero(np.diff(sig[order])) + 1
        groups = [(g, [int(w) for w in cnt[g[0]]]) for g in np.split(order, bounds)]
    out = []
    for group, widths in groups:
        tg = targets[group]
        cand = np.zeros((len(group),) + (1,) * k, dtype=keys.dtype)
        preds, slots = [], []
        valid_slot = np.ones((len(group),) + (1,) * k, dtype=bool)
        for i in range(k):
            shape = [len(group)] + [1] * k
            shape[1 + i] = widths[i]
            cand = cand + keys.pred_digit[i, tg[:, i], : widths[i]].reshape(shape)
            preds.append(keys.pred[i, tg[:, i], : widths[i]])  # [m_g, w_i]
            if padded:
                # Padded slots hold cell 0, a real cell: masked out of the candidates.
                slots.append(np.arange(width) < cnt[group, i, None])
                valid_slot = valid_slot & slots[i].reshape(shape)
        free = unvisited[cand]
        if padded:
            free &= valid_slot
        # A swap of i and j (p_i = s'_j and p_j = s'_i) is one slot pair per target row:
        # cleared here, before the candidates are listed.
        for i in range(k):
            for j in range(i + 1, k):
                eq_i = preds[i] == tg[:, j][:, None]
                eq_j = preds[j] == tg[:, i][:, None]
                if padded:
                    eq_i &= slots[i]
                    eq_j &= slots[j]
                rows = np.flatnonzero(eq_i.any(axis=1) & eq_j.any(axis=1))
                if not len(rows):
                    continue
                where: list[Any] = [rows] + [slice(None)] * k
                where[1 + i] = eq_i[rows].argmax(axis=1)
                where[1 + j] = eq_j[rows].argmax(axis=1)
                free[tuple(where)] = False
        hit = np.nonzero(free)
        if not len(hit[0]):
            continue
        key = cand[hit]
        if packed is None:
            out.append(key)
            continue
        codes, row = packed[key], hit[0]
        ok = np.ones(len(key), dtype=bool)
        for i in range(k):
            # The actions of agent i from its predecessor cell to its target cell, shifted
            # to agent i's 5 bits of the packed masks.
            need = keys.pred_moves[i, tg[:, i], : widths[i]].astype(np.uint32) << np.uint32(5 * i)
            ok &= (codes & need[row, hit[1 + i]]) != 0
        out.append(key[ok])
    if not out:
        return np.zeros(0, dtype=keys.dtype)
    return np.concatenate(out)


def implicit_goal_distances(
    space: StateSpace,
    tables: PairTables,
    packed: np.ndarray | None,
    *,
    keys: DenseKeys | None = None,
    valid: np.ndarray | None = None,
    block: int = FRONTIER_BLOCK,
    progress: Any = None,
) -> np.ndarray:
    """Fewest allowed safe joint actions from each state to the goal configuration: int32
    ``[F^K]`` over the dense keys (-1 where the goal is not reachable or the key is no
    state; ``DenseKeys.by_rank`` gives the ``[N]`` in state order), by a backward BFS that
    computes each frontier state's predecessors from the per-agent tables. Memory:
    ``DenseKeys.nbytes`` and one block.

    ``packed`` uint32 over the keys (``DenseKeys.pack_codes``: H_i as masks) or None for
    every action; ``keys``/``valid``: a ``DenseKeys`` and its ``valid_flags()`` to share
    between searches; ``progress``: an object with ``update(n)`` (a tqdm bar), told the
    number of states reached.
    """
    dk = keys if keys is not None else DenseKeys(space, tables)
    unvisited = (valid if valid is not None else dk.valid_flags()).copy()
    dist = np.full(dk.size, -1, dtype=np.int32)
    frontier = space.goal_cells()[None].astype(np.int64)
    goal = dk.keys(frontier)
    dist[goal] = 0
    unvisited[goal] = False
    if progress is not None:
        progress.update(1)
    _search(dk, tables, packed, frontier, unvisited, dist, block, progress)
    return dist


def _search(
    dk: DenseKeys,
    tables: PairTables,
    packed: np.ndarray | None,
    frontier: np.ndarray,
    unvisited: np.ndarray,
    dist: np.ndarray,
    block: int,
    progress: Any,
) -> None:
    """Backward BFS from ``frontier`` (floor cells ``[m, K]``, at distance 0 in ``dist``)
    through the keys flagged in ``unvisited`` (bool ``[F^K]``, cleared as they are reached);
    writes the level of every state reached into ``dist`` int32 ``[F^K]``."""
    k = dk.space.agents
    level = 0
    while len(frontier):
        level += 1
        reached = []
        for lo in range(0, len(frontier), block):
            key = _predecessors(dk, tables, frontier[lo : lo + block], unvisited, packed)
            if not len(key):
                continue
            # One representative per key: each writes its position, the last write wins.
            marker = -2 - np.arange(len(key), dtype=np.int32)
            dist[key] = marker
            key = key[dist[key] == marker]
            dist[key] = level
            unvisited[key] = False
            reached.append(dk.cells(key))
            if progress is not None:
                progress.update(len(key))
        frontier = np.concatenate(reached) if reached else np.zeros((0, k), np.int64)


def _steps_into(
    dk: DenseKeys, tables: PairTables, sources: np.ndarray, target: np.ndarray
) -> np.ndarray:
    """bool ``[m]``: whether some safe joint action takes state ``sources[r]`` (floor cells
    ``[m, K]``) to a state whose key is flagged in ``target`` (bool ``[F^K]``).

    Each agent's next cells are its successor table's row (repeats are harmless); a next
    state is one when its cells are distinct (``dk.valid_flags``, folded into ``target``),
    and the joint action is safe unless two agents swap cells.
    """
    m, k = sources.shape
    a = NUM_ACTIONS
    src = sources.astype(np.int64)
    nxt = tables.successor[np.arange(k)[None, :], src]  # [m, K, A]
    key = np.zeros((m,) + (a,) * k, dtype=np.int64)
    ok = np.ones((m,) + (a,) * k, dtype=bool)
    for i in range(k):
        key = key + (nxt[:, i] * int(dk.weights[i])).reshape(joint_view(k, (i,)))
        for j in range(i + 1, k):
            into_j = (nxt[:, i] == src[:, j, None]).reshape(joint_view(k, (i,)))
            into_i = (nxt[:, j] == src[:, i, None]).reshape(joint_view(k, (j,)))
            ok &= ~(into_j & into_i)
    hit = target[key.reshape(m, -1)] & ok.reshape(m, -1)
    return np.asarray(hit.any(axis=1))


MAP_SEARCH_FROM_GOAL_ABOVE = 0.5
"""Share of the states the shield's search leaves unreached above which the map's search
starts from the goal (every state expanded once) instead of from the unreached states."""


def map_live_keys(
    space: StateSpace,
    tables: PairTables,
    live: np.ndarray,
    *,
    keys: DenseKeys | None = None,
    valid: np.ndarray | None = None,
    block: int = FRONTIER_BLOCK,
    progress: Any = None,
    from_goal_above: float = MAP_SEARCH_FROM_GOAL_ABOVE,
) -> np.ndarray:
    """bool ``[F^K]``: the keys of states from which some sequence of safe joint actions
    reaches the goal, given ``live`` bool ``[F^K]``, the keys of states known to reach it
    (the shield's live states: its edges are a subset of the map's).

    Only the states outside ``live`` need deciding. A path from one of them to the goal enters
    ``live`` somewhere, so they are map-live exactly when they reach, through other such
    states, one with a safe joint action into ``live``: those are found by a forward step from
    each unreached state, then a backward search from them through the unreached states.
    That costs what the unreached states cost, not what all states cost; when they are more
    than ``from_goal_above`` of the states the search from the goal is the cheaper one.
    """
    dk = keys if keys is not None else DenseKeys(space, tables)
    flags = valid if valid is not None else dk.valid_flags()
    unreached = flags & ~live
    count = int(np.count_nonzero(unreached))
    if count == 0:
        return live.copy()
    if count > from_goal_above * space.count:
        dist = implicit_goal_distances(
            space, tables, None, keys=dk, valid=flags, block=block, progress=progress
        )
        return dist >= 0
    if progress is not None:
        progress.update(space.count - count)
    into_live = flags & live
    seeds = []
    step = max(1, block // 16)  # a source costs A^K entries
    todo = np.flatnonzero(unreached).astype(dk.dtype)
    for lo in range(0, len(todo), step):
        cells = dk.cells(todo[lo : lo + step])
        seeds.append(todo[lo : lo + step][_steps_into(dk, tables, cells, into_live)])
    seed: np.ndarray = np.concatenate(seeds) if seeds else np.zeros(0, dk.dtype)
    dist = np.full(dk.size, -1, dtype=np.int32)
    dist[seed] = 0
    unreached[seed] = False
    if progress is not None:
        progress.update(len(seed))
    _search(dk, tables, None, dk.cells(seed), unreached, dist, block, progress)
    return live | (dist >= 0)
