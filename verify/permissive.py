"""How permissive a certified decentralized shield can be: the largest safe boxes per state.

A decentralized shield allows, in state s, the box H_1(s) x ... x H_K(s) of joint actions.
It satisfies constraints (1) and (2) in s exactly when every H_i(s) is nonempty and no agent
pair (i, j) has an unsafe (a_i, a_j) in H_i(s) x H_j(s) (see ``verify.exhaustive`` for why
pairs decide it). So the fewest safe joint actions any such shield must block in s is

    blocked_min(s) = safe(s) - max { |H_1| * ... * |H_K| : the box is nonempty and safe },

found exactly by trying every combination of nonempty subsets (``best_boxes``: 31 per agent
for A = 5, 961 boxes per state for K = 2, 31^K for K agents). Summed over the states it is the
bound that ``shieldkit verify`` prints next to a shield's measured conservativeness ("the most
permissive certified decentralized shield must block M"). Liveness can only raise it.

For K >= 3, ``largest_box_sizes`` finds the same sizes without trying 31^K boxes: it splits
each state's conflict graph into components and, in each, tries only the boxes of a smallest
vertex cover (its docstring says why that is exact; the time it saves:
docs/measurements.md).

``best_boxes`` also answers the repair questions: the largest safe box inside the shield's
current sets (fewest allowed joint actions lost), or the largest one that keeps a given joint
action (a way towards the goal).
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Mapping

import numpy as np

from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, enumerate_states, pair_unsafe_tables
from shieldkit.table import TableShield


@functools.cache
def _subset_tables(a: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For A = ``a`` actions: the codes of the nonempty subsets int ``[2^A - 1]`` (bit x set:
    action x in the subset), their sizes int ``[2^A - 1]``, and for every code c int
    ``[2^A]`` how many actions c leaves out."""
    subsets = np.arange(1, 1 << a, dtype=np.int64)
    size = ((subsets[:, None] >> np.arange(a)) & 1).sum(axis=1).astype(np.int64)
    every = (1 << a) - 1
    free = np.array([bin(every & ~c).count("1") for c in range(every + 1)], dtype=np.int32)
    return subsets, size, free


SUBSETS, _SIZE, _ = _subset_tables(NUM_ACTIONS)
"""The gridworld's (A = 5) subset codes and their sizes, both ``[31]``."""

MAX_BOXES_PER_CHUNK = 20_000_000
"""(state, box) entries tried at a time."""

MAX_COVER_BOXES_PER_CHUNK = 4_000_000
"""(state, cover box) entries ``largest_box_sizes`` tries at a time."""

STATES_PER_CHUNK = 65_536
"""States whose pair tables ``most_permissive_blocked`` builds at a time."""

BOUND_MAX_AGENTS = 4
"""The largest K for which the verifier computes the bound (``verify.streaming``; its cost
at K = 4: docs/measurements.md). Each further agent multiplies the states by about the floor
cells and a fully connected component's cover boxes by 31."""


def mask_codes(masks: np.ndarray) -> np.ndarray:
    """bool ``[..., A]`` -> int ``[...]`` subset codes."""
    masks = np.asarray(masks, dtype=np.int64)
    return (masks << np.arange(masks.shape[-1])).sum(axis=-1)


def code_masks(codes: np.ndarray, num_actions: int = NUM_ACTIONS) -> np.ndarray:
    """int ``[...]`` subset codes -> bool ``[..., A]`` (A = ``num_actions``)."""
    return (np.asarray(codes)[..., None] >> np.arange(num_actions)) & 1 == 1


def _conflicts(bad: np.ndarray) -> np.ndarray:
    """``bad`` bool ``[n, A, A]`` (pair table of agents i, j) -> int ``[n, 31]``: for each
    subset S_i of agent i, the code of agent j's actions that are unsafe with some a in S_i."""
    return _subset_conflicts(mask_codes(bad))


def _subset_conflicts(rows: np.ndarray) -> np.ndarray:
    """``rows`` int ``[n, A]`` (row a: code of agent j's actions unsafe with a_i = a) -> int
    ``[n, 2^A - 1]`` of the same dtype: for each subset S_i (in subset-code order, as
    ``SUBSETS`` for A = 5), the code of j's actions unsafe with some a in S_i."""
    rows = np.asarray(rows)
    out = np.zeros((len(rows), 1 << rows.shape[1]), dtype=rows.dtype)  # by subset code
    for a in range(rows.shape[1]):  # the codes with highest bit a: a lower code, plus a
        out[:, 1 << a : 2 << a] = out[:, : 1 << a] | rows[:, a, None]
    return out[:, 1:]


def best_boxes(
    bad: np.ndarray,
    within: np.ndarray | None = None,
    contain: np.ndarray | None = None,
    priority: bool = False,
    prefer: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The largest safe nonempty box of each state: ``(masks bool [n, K, A], size int [n])``.

    ``bad`` bool ``[n, K, K, A, A]``: unsafe (a_i, a_j) of each pair i < j (as from
    ``pair_unsafe_tables``, same | swap). ``within`` bool ``[n, K, A]``: only boxes inside
    these sets; ``contain`` int ``[n, K]``: only boxes holding this joint action. Where no box
    qualifies, size is 0 and the masks are all False. Ties go to the first box in subset-code
    order. Exact: every combination of nonempty subsets is tried (31^K per state).
    ``priority``: instead of the largest box, the one with the largest H_0, then among those
    the largest H_1, and so on (agent 0 moves most freely, the others yield). ``prefer`` bool
    ``[n, K, A]``: among the largest boxes, the one that keeps the most joint actions of the
    box of these sets (the product of |H_i & prefer_i|), then the first in subset-code order.
    """
    n, k = bad.shape[:2]
    n_sub = len(SUBSETS)
    ok_sub = np.ones((n, k, n_sub), dtype=bool)
    if within is not None:
        inside = mask_codes(within)  # [n, K]
        ok_sub &= (SUBSETS[None, None, :] & ~inside[:, :, None]) == 0
    if contain is not None:
        bit = np.int64(1) << np.asarray(contain, dtype=np.int64)  # [n, K]
        ok_sub &= (SUBSETS[None, None, :] & bit[:, :, None]) != 0
    shape = (n,) + (n_sub,) * k
    valid = np.ones(shape, dtype=bool)
    size = np.ones((1,) + (n_sub,) * k, dtype=np.int64)
    rank = np.zeros((1,) + (n_sub,) * k, dtype=np.int64)
    for i in range(k):
        view = [n] + [1] * k
        view[1 + i] = n_sub
        valid &= ok_sub[:, i].reshape(view)
        agent_size = _SIZE.reshape([1 if d != 1 + i else n_sub for d in range(k + 1)])
        size = size * agent_size
        rank = rank + agent_size * (NUM_ACTIONS + 1) ** (k - 1 - i)
        for j in range(i + 1, k):
            conflict = _conflicts(bad[:, i, j])  # [n, 31] over S_i
            pair_ok = (conflict[:, :, None] & SUBSETS[None, None, :]) == 0  # [n, S_i, S_j]
            view = [n] + [1] * k
            view[1 + i], view[1 + j] = n_sub, n_sub
            valid &= pair_ok.reshape(view)
    score = rank if priority else size
    if prefer is not None:
        # size first, then the kept joint actions (at most size, so never past the next size).
        ones = np.array([bin(c).count("1") for c in range(1 << NUM_ACTIONS)], dtype=np.int64)
        common = ones[SUBSETS[None, None, :] & mask_codes(prefer)[:, :, None]]  # [n, K, 31]
        kept = np.ones((n,) + (1,) * k, dtype=np.int64)
        for i in range(k):
            view = [n] + [1] * k
            view[1 + i] = n_sub
            kept = kept * common[:, i].reshape(view)
        score = score * (NUM_ACTIONS**k + 1) + kept
    scored = np.where(valid, score, 0).reshape(n, -1)
    best = scored.argmax(axis=1)
    best_size = np.where(valid, size, 0).reshape(n, -1)[np.arange(n), best]
    picks = np.stack(np.unravel_index(best, (n_sub,) * k), axis=1)  # [n, K] subset positions
    masks = code_masks(SUBSETS[picks]) & (best_size > 0)[:, None, None]
    return masks, best_size


def safe_counts(bad: np.ndarray) -> np.ndarray:
    """Safe joint actions of each state: ``bad`` bool ``[n, K, K, A, A]`` -> int ``[n]``."""
    n, k = bad.shape[:2]
    unsafe = np.zeros((n,) + (NUM_ACTIONS,) * k, dtype=bool)
    for i, j in itertools.combinations(range(k), 2):
        view = [n] + [1] * k
        view[1 + i], view[1 + j] = NUM_ACTIONS, NUM_ACTIONS
        unsafe |= bad[:, i, j].reshape(view)
    out: np.ndarray = (~unsafe).reshape(n, -1).sum(axis=1)
    return out


def conflict_masks(bad: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """``bad`` bool ``[n, K, K, A, A]`` -> per pair i < j the int ``[n, A]`` codes of row a_i:
    agent j's actions unsafe with a_i (the masks ``verify.statespace.pair_conflicts`` gives)."""
    k = bad.shape[1]
    return {(i, j): mask_codes(bad[:, i, j]) for i, j in itertools.combinations(range(k), 2)}


@functools.cache
def _cover_plan(
    k: int, pattern: int
) -> tuple[int, tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]]:
    """The conflict graph with edge q (the q-th pair i < j) where bit q of ``pattern`` is set
    -> (agents in no edge, per component of 2 or more agents (a smallest vertex cover, the
    component's other agents))."""
    pairs = list(itertools.combinations(range(k), 2))
    edges = [pair for q, pair in enumerate(pairs) if pattern >> q & 1]
    label = list(range(k))
    for _ in range(k):
        for i, j in edges:
            label[i] = label[j] = min(label[i], label[j])
    parts = []
    for root in sorted(set(label)):
        agents = [a for a in range(k) if label[a] == root]
        inner = [(i, j) for i, j in edges if i in agents]
        if not inner:
            continue
        cover = next(
            c
            for size in range(1, len(agents))
            for c in itertools.combinations(agents, size)
            if all(i in c or j in c for i, j in inner)
        )
        parts.append((cover, tuple(a for a in agents if a not in cover)))
    return k - sum(len(c) + len(r) for c, r in parts), tuple(parts)


def _towards(conflicts: Mapping[tuple[int, int], np.ndarray], c: int, r: int) -> np.ndarray:
    """int ``[n, A]``: row a_c holds the code of agent r's actions unsafe with it."""
    if c < r:
        return np.asarray(conflicts[(c, r)], dtype=np.uint8)
    rows = np.asarray(conflicts[(r, c)])
    return mask_codes(code_masks(rows, rows.shape[1]).transpose(0, 2, 1)).astype(np.uint8)


def _cover_boxes(
    conflicts: Mapping[tuple[int, int], np.ndarray],
    edges: set[tuple[int, int]],
    cover: tuple[int, ...],
    rest: tuple[int, ...],
) -> np.ndarray:
    """The largest safe box of one component of every state: int ``[n]``. Every subset
    combination of the ``cover`` agents ((2^A - 1)^|cover|) that no edge between them rules out,
    times, for each agent of ``rest``, its actions that no cover agent's subset conflicts
    with (0 where none is left)."""
    n, a = np.shape(next(iter(conflicts.values())))
    subsets, subset_size, free = _subset_tables(a)
    p, n_sub = len(cover), len(subsets)
    shape = (n,) + (n_sub,) * p

    def along(*axes: int) -> list[int]:
        view = [n] + [1] * p
        for x in axes:
            view[1 + x] = n_sub
        return view

    wide = a ** (p + len(rest)) >= 2**31
    valid = np.ones(shape, dtype=bool)
    size = np.ones((1,) + (n_sub,) * p, dtype=np.int64 if wide else np.int32)
    for x, c in enumerate(cover):
        size = size * subset_size.reshape([1, *along(x)[1:]]).astype(size.dtype)
        for y in range(x + 1, p):
            if (c, cover[y]) in edges:
                hit = _subset_conflicts(conflicts[(c, cover[y])])  # [n, S_c]
                codes = subsets.astype(hit.dtype)[None, None, :]
                valid &= ((hit[:, :, None] & codes) == 0).reshape(along(x, y))
    total = np.where(valid, size, 0)
    for r in rest:
        taken = np.zeros(shape, dtype=np.uint8)
        for x, c in enumerate(cover):
            if (min(c, r), max(c, r)) in edges:
                taken = taken | _subset_conflicts(_towards(conflicts, c, r)).reshape(along(x))
        total = total * free[taken]
    out: np.ndarray = total.reshape(n, -1).max(axis=1).astype(np.int64)
    return out


def largest_box_sizes(
    conflicts: Mapping[tuple[int, int], np.ndarray], k: int, n: int
) -> np.ndarray:
    """The size of each state's largest safe nonempty box, 0 where there is none, as
    ``best_boxes(bad)[1]`` gives it: int ``[n]`` from ``conflicts`` (``conflict_masks(bad)``
    or ``verify.statespace.pair_conflicts``: per pair i < j, int ``[n, A]``) of n states.
    Any A up to 8 (the codes are taken as uint8): the gridworld's 5, Overcooked's 6.

    Exact, by three steps that each keep the maximum:

    - Components. The box is safe iff no edge (i, j) of the conflict graph (i, j adjacent
      when their pair table has an unsafe entry) has an unsafe pair in H_i x H_j. Agents of
      different components share no constraint, so the safe boxes are the products of one
      safe box per component and the largest is the product of the components' largest (0
      when some component has none, as for the whole state). An agent in no edge takes all A
      actions: a state without conflicts has A^K.
    - Vertex cover. In a component, fix the subsets of a vertex cover C; every other agent r
      is adjacent only to agents of C, so its constraints are "H_r avoids the actions that
      conflict with the fixed subsets", independent of the other agents outside C, and the
      product is largest with H_r all of its remaining actions. So the component's largest
      box is the maximum over the subset combinations of C alone (31^|C| instead of 31^c).
    - Grouping. States with the same conflict graph share the plan (components and a
      smallest cover) and are solved in one vectorised call per component.

    For K = 2 a conflicting state has one cover agent (31 boxes), for K = 3 at most two.
    """
    pairs = list(itertools.combinations(range(k), 2))
    a = np.shape(conflicts[pairs[0]])[1] if pairs else NUM_ACTIONS
    if a > 8:
        raise ValueError(f"largest_box_sizes takes at most 8 actions, got {a}")
    n_sub = (1 << a) - 1
    pattern = np.zeros(n, dtype=np.int64)
    for q, pair in enumerate(pairs):
        pattern |= (np.asarray(conflicts[pair]) != 0).any(axis=1).astype(np.int64) << q
    size = np.full(n, a**k, dtype=np.int64)
    order = np.argsort(pattern, kind="stable")
    kinds, starts = np.unique(pattern[order], return_index=True)
    for code, rows in zip(kinds, np.split(order, starts[1:])):
        if code == 0:
            continue
        alone, parts = _cover_plan(k, int(code))
        edges = {pair for q, pair in enumerate(pairs) if code >> q & 1}
        part = np.full(len(rows), a**alone, dtype=np.int64)
        for cover, rest in parts:
            step = max(1, MAX_COVER_BOXES_PER_CHUNK // n_sub ** len(cover))
            for lo in range(0, len(rows), step):
                sub = rows[lo : lo + step]
                picked = {pair: np.asarray(conflicts[pair], np.uint8)[sub] for pair in edges}
                part[lo : lo + step] *= _cover_boxes(picked, edges, cover, rest)
        size[rows] = part
    return size


def most_permissive_blocked(
    layout: Layout, states: np.ndarray, freeze_on_goal: bool = True, chunk: int | None = None
) -> tuple[int, int]:
    """``(M, safe)``: the fewest safe joint actions any shield satisfying (1) and (2) blocks
    over ``states`` int ``[N, K, 2]``, and the safe joint actions there (the pair tables of
    ``chunk`` states at a time; a state without an unsafe pair has all A^K actions safe and
    blocks none; the others' boxes by ``largest_box_sizes``)."""
    n, k = states.shape[:2]
    step = chunk or STATES_PER_CHUNK
    blocked = safe = 0
    for lo in range(0, n, step):
        same, swap = pair_unsafe_tables(layout, states[lo : lo + step], freeze_on_goal)
        bad = same | swap
        conflicted = np.flatnonzero(bad.any(axis=(1, 2, 3, 4)))  # the others: A^K, none blocked
        bad = bad[conflicted]
        counts = safe_counts(bad)
        blocked += int((counts - largest_box_sizes(conflict_masks(bad), k, len(bad))).sum())
        safe += int(counts.sum()) + NUM_ACTIONS**k * (len(same) - len(conflicted))
    return blocked, safe


def most_permissive_table(layout: Layout, agents: int, priority: bool = False) -> TableShield:
    """The table shield that allows the largest safe box in every state (``priority``: the
    box where agent 0 moves most freely and the others yield). For K = 2 on ISR it blocks
    exactly the bound M (807 of 44,488 safe joint actions) and is live."""
    states = enumerate_states(layout, agents)
    masks = np.zeros((len(states), agents, NUM_ACTIONS), dtype=bool)
    step = max(1, MAX_BOXES_PER_CHUNK // len(SUBSETS) ** agents)
    for lo in range(0, len(states), step):
        same, swap = pair_unsafe_tables(layout, states[lo : lo + step])
        masks[lo : lo + step], _ = best_boxes(same | swap, priority=priority)
    return TableShield(layout, agents, states, masks, np.zeros((agents, NUM_ACTIONS), bool))
