"""The gridworld state space by index, and per-agent lookup tables, without enumerating it.

A state is an ordered placement of K agents on distinct floor cells; ``enumerate_states``
lists them in lexicographic order of floor-cell indices (``itertools.permutations``). The
state of index r in that order is computed arithmetically (``StateSpace.unrank``: the mixed
radix of falling factorials, then the q-th unused cell), and the index of a state likewise
(``StateSpace.rank``), so a verification can walk an index range in chunks, or look up the
index of a predecessor, in memory that does not grow with the number of states.

``PairTables`` are the simulator's successor cells per agent (wall blocking and goal freezing,
from ``successor_table``) and, per ordered agent pair, the unsafe action pairs as 5-bit masks:
``same[i, j, c_i, c_j, a_i]`` has bit a_j set when agents i and j at floor cells c_i, c_j
reach the same next cell under (a_i, a_j), ``swap`` when they exchange cells. They equal
``pair_unsafe_tables`` on every state (a test checks it) at a few bytes per pair of cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, check_agents, successor_table

POPCOUNT = np.array([bin(v).count("1") for v in range(256)], dtype=np.uint8)
"""Set bits of every byte value."""

ACTION_BITS = (np.uint8(1) << np.arange(NUM_ACTIONS, dtype=np.uint8)).astype(np.uint8)
"""uint8 ``[A]``: bit a_i of a mask."""

ALL_ACTIONS = np.uint8((1 << NUM_ACTIONS) - 1)
"""The mask of every action."""


@dataclass(frozen=True)
class StateSpace:
    """The states of a layout with K agents, addressed by their index in ``enumerate_states``."""

    layout: Layout
    """The layout."""
    agents: int
    """K."""
    floor: np.ndarray
    """int ``[F, 2]``: the floor cells (row, col), row-major (floor index = row of this)."""
    count: int
    """N = F! / (F - K)!, the number of states."""
    radix: tuple[int, ...]
    """``radix[i]`` = (F - 1 - i)! / (F - K)!: states per choice of agent i's cell."""

    @classmethod
    def of(cls, layout: Layout, agents: int) -> StateSpace:
        """The state space of ``layout`` with ``agents`` agents (ValueError if K is too big)."""
        check_agents(layout, agents)
        floor = layout.floor_cells
        f = len(floor)
        if agents > f:
            raise ValueError(f"layout {layout.name} has {f} floor cells, fewer than {agents}")
        radix = tuple(math.perm(f - 1 - i, agents - 1 - i) for i in range(agents))
        return cls(layout, agents, floor, math.perm(f, agents), radix)

    @property
    def num_floor(self) -> int:
        """F, the number of floor cells."""
        return len(self.floor)

    def unrank(self, index: np.ndarray) -> np.ndarray:
        """Floor-cell indices of the states ``index`` int ``[n]`` -> int64 ``[n, K]``."""
        r = np.asarray(index, dtype=np.int64).copy()
        n = len(r)
        out = np.empty((n, self.agents), dtype=np.int64)
        chosen = np.empty((n, 0), dtype=np.int64)
        for i, block in enumerate(self.radix):
            v = r // block
            r -= v * block
            # The v-th cell not taken yet: step over the taken ones in increasing order.
            for j in range(chosen.shape[1]):
                v += chosen[:, j] <= v
            out[:, i] = v
            chosen = np.sort(out[:, : i + 1], axis=1)
        return out

    def unrank_range(self, lo: int, hi: int) -> np.ndarray:
        """Floor-cell indices of the states lo, ..., hi - 1: int64 ``[hi - lo, K]``."""
        return self.unrank(np.arange(lo, hi, dtype=np.int64))

    def rank(self, cells: np.ndarray) -> np.ndarray:
        """Index of states given as floor-cell indices int ``[n, K]`` (distinct per row)."""
        c = np.asarray(cells, dtype=np.int64)
        out = np.zeros(len(c), dtype=np.int64)
        for i, block in enumerate(self.radix):
            smaller = c[:, i].copy()
            for j in range(i):
                smaller -= c[:, j] < c[:, i]
            out += smaller * block
        return out

    def positions(self, cells: np.ndarray) -> np.ndarray:
        """``(row, col)`` positions int64 ``[n, K, 2]`` of floor-cell indices ``[n, K]``."""
        return self.floor[np.asarray(cells, dtype=np.int64)]

    def floor_index(self, positions: np.ndarray) -> np.ndarray:
        """Floor-cell indices ``[...]`` of ``(row, col)`` positions ``[..., 2]`` (-1: a wall)."""
        table = np.full(self.layout.height * self.layout.width, -1, dtype=np.int64)
        table[self.floor[:, 0] * self.layout.width + self.floor[:, 1]] = np.arange(len(self.floor))
        pos = np.asarray(positions, dtype=np.int64)
        return table[pos[..., 0] * self.layout.width + pos[..., 1]]

    def goal_cells(self) -> np.ndarray:
        """Floor-cell indices of the goals of agents 0..K-1: int64 ``[K]``."""
        goals = np.asarray(self.layout.goals[: self.agents], dtype=np.int64)
        return self.floor_index(goals)


@dataclass(frozen=True)
class PairTables:
    """Successor cells per agent and unsafe action pairs per agent pair, as bit masks."""

    successor: np.ndarray
    """int64 ``[K, F, A]``: floor cell of agent i after action a from floor cell c."""
    same: np.ndarray
    """uint8 ``[K, K, F, F, A]``: bit a_j of ``[i, j, c_i, c_j, a_i]`` set when (a_i, a_j)
    puts agents i and j on the same next cell (diagonal i = j all zero)."""
    swap: np.ndarray
    """uint8 ``[K, K, F, F, A]``: the same for agents that exchange their cells (and do not
    meet on one cell)."""
    moves: np.ndarray
    """uint8 ``[K, F, F]``: bit a of ``[i, d, c]`` set when action a takes agent i from floor
    cell d to floor cell c."""
    pred_ptr: np.ndarray
    """int64 ``[K, F + 1]``: CSR row pointers of the cells from which agent i can reach c."""
    pred_cells: np.ndarray
    """int64 ``[K, F * A]`` (padded): the predecessor cells, row c at
    ``pred_ptr[i, c]:pred_ptr[i, c + 1]``."""
    same_words: np.ndarray
    """uint64 ``[K, K, F, F]``: ``same`` as one word per pair of cells, byte a_i the mask
    (``to_words``), so a pair's conflicts are one gather and a few word operations."""
    swap_words: np.ndarray
    """uint64 ``[K, K, F, F]``: the same for ``swap``."""

    @classmethod
    def of(cls, space: StateSpace, freeze_on_goal: bool = True) -> PairTables:
        """The tables of ``space`` under the simulator's rules."""
        k, f, a = space.agents, space.num_floor, NUM_ACTIONS
        # Every agent placed on every floor cell (successor_table treats agents separately).
        everywhere = np.repeat(space.floor[:, None, :], k, axis=1)  # [F, K, 2]
        nxt = space.floor_index(successor_table(space.layout, everywhere, freeze_on_goal))
        succ = np.ascontiguousarray(nxt.transpose(1, 0, 2))  # [K, F, A]
        here = np.arange(f)
        same = np.zeros((k, k, f, f, a), dtype=np.uint8)
        swap = np.zeros((k, k, f, f, a), dtype=np.uint8)
        for i in range(k):
            for j in range(k):
                if i == j:
                    continue
                ni = succ[i][:, None, :, None]  # [c_i, 1, a_i, 1]
                nj = succ[j][None, :, None, :]  # [1, c_j, 1, a_j]
                meet = ni == nj
                into_j = ni == here[None, :, None, None]
                into_i = nj == here[:, None, None, None]
                exch = into_j & into_i & ~meet
                same[i, j] = (meet * ACTION_BITS).sum(axis=-1, dtype=np.uint8)
                swap[i, j] = (exch * ACTION_BITS).sum(axis=-1, dtype=np.uint8)
        moves = np.zeros((k, f, f), dtype=np.uint8)
        ptr = np.zeros((k, f + 1), dtype=np.int64)
        preds = np.full((k, f * a), -1, dtype=np.int64)
        for i in range(k):
            for act in range(a):
                moves[i, here, succ[i, :, act]] |= ACTION_BITS[act]
            reach = moves[i] != 0  # [d, c]
            counts = reach.sum(axis=0)
            ptr[i, 1:] = np.cumsum(counts)
            _, d_sorted = np.nonzero(reach.T)  # sorted by target c, then d
            preds[i, : len(d_sorted)] = d_sorted
        return cls(succ, same, swap, moves, ptr, preds, to_words(same), to_words(swap))

    def conflicts(self, i: int, j: int, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(same, swap)`` masks uint8 ``[n, A]`` over a_j, indexed by a_i, for states
        ``cells`` int ``[n, K]``."""
        ci, cj = cells[:, i], cells[:, j]
        return self.same[i, j, ci, cj], self.swap[i, j, ci, cj]


_TABLES: dict[tuple[int, int, bool], tuple[StateSpace, PairTables]] = {}


def tables_for(layout: Layout, agents: int, freeze: bool) -> tuple[StateSpace, PairTables]:
    """The state space and pair tables of a layout (cached per process: a check and the
    searches after it share them)."""
    key = (id(layout), agents, freeze)
    if key not in _TABLES:
        space = StateSpace.of(layout, agents)
        _TABLES.clear()
        _TABLES[key] = (space, PairTables.of(space, freeze))
    return _TABLES[key]


def to_words(masks: np.ndarray) -> np.ndarray:
    """uint8 ``[..., A]`` masks -> uint64 ``[...]`` words whose byte a is mask a (others 0)."""
    buf = np.zeros((*masks.shape[:-1], 8), dtype=np.uint8)
    buf[..., :NUM_ACTIONS] = masks
    return buf.view(np.uint64)[..., 0]


def word_masks(words: np.ndarray) -> np.ndarray:
    """Inverse of ``to_words`` for uint64 ``[n]``: uint8 ``[n, A]`` (a view)."""
    return np.ascontiguousarray(words).reshape(-1, 1).view(np.uint8)[:, :NUM_ACTIONS]


def popcount_words(words: np.ndarray) -> np.ndarray:
    """Set bits of each uint64 word (``[...]`` -> int64 ``[...]``), by the SWAR bit sums."""
    x = np.asarray(words, dtype=np.uint64)
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return ((x * np.uint64(0x0101010101010101)) >> np.uint64(56)).astype(np.int64)


def mask_bits(codes: np.ndarray) -> np.ndarray:
    """uint8 ``[...]`` action masks -> bool ``[..., A]``."""
    return (np.asarray(codes)[..., None] & ACTION_BITS) != 0


def bits_to_codes(allowed: np.ndarray) -> np.ndarray:
    """bool ``[..., A]`` -> uint8 ``[...]`` action masks."""
    return (np.asarray(allowed, dtype=np.uint8) * ACTION_BITS).sum(axis=-1, dtype=np.uint8)


def pair_conflicts(tables: PairTables, cells: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """Per agent pair i < j, the masks ``same | swap`` uint8 ``[n, A]`` over a_j, indexed by
    a_i, of the states ``cells`` int ``[n, K]``."""
    k = cells.shape[1]
    return {
        (i, j): np.bitwise_or(*tables.conflicts(i, j, cells))
        for i in range(k)
        for j in range(i + 1, k)
    }


def safe_box_counts(
    tables: PairTables,
    cells: np.ndarray,
    codes: np.ndarray,
    conflicts: dict[tuple[int, int], np.ndarray] | None = None,
) -> np.ndarray:
    """Safe joint actions inside H_1 x ... x H_K per state: int64 ``[n]``.

    ``cells`` int ``[n, K]``, ``codes`` uint8 ``[n, K]`` (H_i as masks; all ones counts every
    safe joint action); ``conflicts``: ``pair_conflicts(tables, cells)`` when the caller has
    it. Exact: agent by agent, each choice of a_m removes the later agents' actions that
    conflict with it, and the last agent's remaining actions are counted, so 5^(K-1) mask
    steps per state instead of 5^K joint actions.
    """
    n, k = codes.shape
    conf = conflicts if conflicts is not None else pair_conflicts(tables, cells)
    # What a_i leaves of a_j's actions, one contiguous row per a_i (columns are strided).
    free = {pair: np.ascontiguousarray(~c.T) for pair, c in conf.items()}  # [A, n]
    # At most A^K per state: summed in uint16 where that fits (K <= 6), which adds faster.
    total: np.ndarray = np.zeros(n, dtype=np.uint16 if NUM_ACTIONS**k < 2**16 else np.int64)

    def walk(m: int, masks: list[np.ndarray]) -> None:
        if m == k - 1:
            total[:] += POPCOUNT[masks[0]]
            return
        head, rest = masks[0], masks[1:]
        for a in range(NUM_ACTIONS):
            keep = ((head >> np.uint8(a)) & np.uint8(1)) * np.uint8(0xFF)
            if not keep.any():
                continue
            nxt = [r & free[(m, m + 1 + q)][a] & keep for q, r in enumerate(rest)]
            walk(m + 1, nxt)

    walk(0, [codes[:, i].copy() for i in range(k)])
    return total.astype(np.int64)
