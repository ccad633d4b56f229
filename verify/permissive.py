"""How permissive a certified decentralized shield can be: the largest safe boxes per state.

A decentralized shield allows, in state s, the box H_1(s) x ... x H_K(s) of joint actions.
It satisfies constraints (1) and (2) in s exactly when every H_i(s) is nonempty and no agent
pair (i, j) has an unsafe (a_i, a_j) in H_i(s) x H_j(s) (see ``verify.exhaustive`` for why
pairs decide it). So the fewest safe joint actions any such shield must block in s is

    blocked_min(s) = safe(s) - max { |H_1| * ... * |H_K| : the box is nonempty and safe },

found exactly by trying every combination of nonempty subsets (31 per agent for A = 5:
961 boxes per state for K = 2). Summed over the states it is the bound that ``shieldkit
verify`` prints next to a shield's measured conservativeness ("the most permissive certified
decentralized shield must block M"). Liveness can only raise it.

``best_boxes`` also answers the repair questions: the largest safe box inside the shield's
current sets (fewest allowed joint actions lost), or the largest one that keeps a given joint
action (a way towards the goal).
"""

from __future__ import annotations

import itertools

import numpy as np

from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, enumerate_states, pair_unsafe_tables
from shieldkit.table import TableShield

SUBSETS = np.arange(1, 1 << NUM_ACTIONS, dtype=np.int64)
"""Codes of the nonempty subsets of the A actions (bit a set: action a in the subset)."""

_BITS = (SUBSETS[:, None] >> np.arange(NUM_ACTIONS)) & 1 == 1  # [31, A]
_SIZE = _BITS.sum(axis=1).astype(np.int64)  # [31]

MAX_BOXES_PER_CHUNK = 20_000_000
"""(state, box) entries tried at a time."""


def mask_codes(masks: np.ndarray) -> np.ndarray:
    """bool ``[..., A]`` -> int ``[...]`` subset codes."""
    return (np.asarray(masks, dtype=np.int64) << np.arange(NUM_ACTIONS)).sum(axis=-1)


def code_masks(codes: np.ndarray) -> np.ndarray:
    """int ``[...]`` subset codes -> bool ``[..., A]``."""
    return (np.asarray(codes)[..., None] >> np.arange(NUM_ACTIONS)) & 1 == 1


def _conflicts(bad: np.ndarray) -> np.ndarray:
    """``bad`` bool ``[n, A, A]`` (pair table of agents i, j) -> int ``[n, 31]``: for each
    subset S_i of agent i, the code of agent j's actions that are unsafe with some a in S_i."""
    rows = mask_codes(bad)  # [n, A]: code of the j-actions unsafe with a_i = a
    picked = np.where(_BITS[None, :, :], rows[:, None, :], 0)  # [n, 31, A]
    out: np.ndarray = np.bitwise_or.reduce(picked, axis=2)
    return out


def best_boxes(
    bad: np.ndarray,
    within: np.ndarray | None = None,
    contain: np.ndarray | None = None,
    priority: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The largest safe nonempty box of each state: ``(masks bool [n, K, A], size int [n])``.

    ``bad`` bool ``[n, K, K, A, A]``: unsafe (a_i, a_j) of each pair i < j (as from
    ``pair_unsafe_tables``, same | swap). ``within`` bool ``[n, K, A]``: only boxes inside
    these sets; ``contain`` int ``[n, K]``: only boxes holding this joint action. Where no box
    qualifies, size is 0 and the masks are all False. Ties go to the first box in subset-code
    order. Exact: every combination of nonempty subsets is tried (31^K per state).
    ``priority``: instead of the largest box, the one with the largest H_0, then among those
    the largest H_1, and so on (agent 0 moves most freely, the others yield).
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
    scored = np.where(valid, rank if priority else size, 0).reshape(n, -1)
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


def most_permissive_blocked(
    layout: Layout, states: np.ndarray, freeze_on_goal: bool = True, chunk: int | None = None
) -> tuple[int, int]:
    """``(M, safe)``: the fewest safe joint actions any shield satisfying (1) and (2) blocks
    over ``states`` int ``[N, K, 2]``, and the safe joint actions there."""
    n, k = states.shape[:2]
    step = chunk or max(1, MAX_BOXES_PER_CHUNK // len(SUBSETS) ** k)
    blocked = safe = 0
    for lo in range(0, n, step):
        same, swap = pair_unsafe_tables(layout, states[lo : lo + step], freeze_on_goal)
        bad = same | swap
        _, size = best_boxes(bad)
        counts = safe_counts(bad)
        blocked += int((counts - size).sum())
        safe += int(counts.sum())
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
