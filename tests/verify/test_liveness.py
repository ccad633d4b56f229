"""Property (3), liveness (``verify.liveness``): the implicit backward searches against the
edge-list reference, the map's own deadlocks, the way out of each deadlocked state, and the
dense keys the searches run over."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    Layout,
    enumerate_states,
    load_layout,
    successor_table,
    unsafe,
)
from shieldkit.table import TableShield, stay_only
from shieldkit.verify import liveness
from shieldkit.verify.evaluation import evaluate_shield
from shieldkit.verify.liveness import (
    DenseKeys,
    StateIndex,
    check_liveness,
    implicit_goal_distances,
    joint_view,
    liveness_summary,
    map_live_keys,
    progress_joint_actions,
)
from shieldkit.verify.results import positions_key
from shieldkit.verify.statespace import PairTables, StateSpace, bits_to_codes
from shieldkit.verify.streaming import StreamOptions, verify_streaming
from tests.helpers import random_table
from tests.verify.reference import goal_distances

ISR = load_layout("isr")
SMALL = Layout.parse("....\n.#..\n0.1.\n..2.\n", "small")
DEAD_END = Layout.parse("01...\n##.#.\n..2..\n", "dead_end")
"""Agent 0's goal is a dead end behind agent 1's: the map itself deadlocks some states."""


@dataclass(frozen=True)
class Evaluated:
    """The ``EvaluatedStates`` the searches read, with any allowed sets."""

    layout: Layout
    agents: int
    states: np.ndarray
    allowed: np.ndarray
    freeze_on_goal: bool = True


def random_sets(layout: Layout, k: int, seed: int, p: float, freeze: bool = True) -> Evaluated:
    """Every state of ``layout`` with K = ``k``, each action allowed with probability ``p``."""
    states = enumerate_states(layout, k)
    allowed = np.random.default_rng(seed).random((len(states), k, NUM_ACTIONS)) < p
    return Evaluated(layout, k, states, allowed, freeze)


def step_of(ev: Evaluated, rows: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """Index of the state each joint action ``[M, K]`` leads to from state ``rows[m]``."""
    nxt = successor_table(ev.layout, ev.states[rows], ev.freeze_on_goal)  # [M, K, A, 2]
    agents = np.arange(ev.agents)
    moved = nxt[np.arange(len(rows))[:, None], agents[None, :], joint]  # [M, K, 2]
    return StateIndex(ev.layout, ev.states).lookup(moved)


# -- the searches against the edge-list reference -----------------------------------------------


@pytest.mark.parametrize(("layout", "k"), [(ISR, 2), (SMALL, 3)])
def test_the_implicit_backward_search_gives_the_edge_list_searchs_distances(
    layout: Layout, k: int
) -> None:
    space = StateSpace.of(layout, k)
    tables = PairTables.of(space)
    masks = np.random.default_rng(k).random((space.count, k, 5)) < 0.6
    keys = DenseKeys(space, tables)
    packed = np.zeros(keys.size, dtype=np.uint32)
    keys.pack_codes(0, bits_to_codes(masks), packed)
    states = enumerate_states(layout, k)
    for allowed, table in ((masks, packed), (None, None)):
        implicit = keys.by_rank(implicit_goal_distances(space, tables, table, keys=keys))
        assert np.array_equal(implicit, goal_distances(layout, states, allowed))


@settings(max_examples=30)
@given(
    layout=st.sampled_from([SMALL, DEAD_END]),
    k=st.integers(2, 3),
    seed=st.integers(0, 2**32 - 1),
    p=st.floats(0.3, 1.0),
    freeze=st.booleans(),
)
def test_check_liveness_equals_the_edge_list_reference_for_any_allowed_sets(
    layout: Layout, k: int, seed: int, p: float, freeze: bool
) -> None:
    ev = random_sets(layout, k, seed, p, freeze)
    found = check_liveness(ev)
    assert np.array_equal(found.distance, goal_distances(layout, ev.states, ev.allowed, freeze))
    assert np.array_equal(found.map_distance, goal_distances(layout, ev.states, None, freeze))


@settings(max_examples=30)
@given(seed=st.integers(0, 2**32 - 1), p=st.floats(0.2, 0.9), extra=st.floats(0.0, 0.5))
def test_allowing_more_actions_never_makes_a_live_state_dead_or_its_path_longer(
    seed: int, p: float, extra: float
) -> None:
    ev = random_sets(DEAD_END, 2, seed, p)
    more = ev.allowed | (np.random.default_rng(seed + 1).random(ev.allowed.shape) < extra)
    before, after = check_liveness(ev), check_liveness(replace(ev, allowed=more))
    assert not (before.live & ~after.live).any()
    assert (after.distance[before.live] <= before.distance[before.live]).all()
    # The shield's paths are paths of the map: live implies map-live, never shorter.
    assert not (after.live & ~after.map_live).any()
    assert (after.distance[after.live] >= after.map_distance[after.live]).all()


@pytest.mark.parametrize(("layout", "k"), [(DEAD_END, 2), (DEAD_END, 3), (ISR, 2)])
def test_check_liveness_gives_the_edge_list_searchs_distances_in_the_evaluations_order(
    layout: Layout, k: int
) -> None:
    ev = evaluate_shield(random_table(layout, k, seed=2, p=0.75))
    order = np.random.default_rng(0).permutation(len(ev.states))
    shuffled = replace(
        ev, states=ev.states[order], safety=ev.safety[order], allowed=ev.allowed[order]
    )
    for e in (ev, shuffled):
        found = check_liveness(e)
        assert np.array_equal(found.distance, goal_distances(layout, e.states, e.allowed))
        assert np.array_equal(found.map_distance, goal_distances(layout, e.states, None))
        goal = np.asarray(layout.goals[:k])
        assert np.array_equal(e.states[found.goal_index], goal)


def test_the_search_gives_the_same_distances_in_any_frontier_block_and_either_grouping(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ev = random_sets(SMALL, 3, seed=5, p=0.7)
    space = StateSpace.of(SMALL, 3)
    tables = PairTables.of(space)
    keys = DenseKeys(space, tables)
    packed = np.zeros(keys.size, dtype=np.uint32)
    keys.pack_codes(0, bits_to_codes(ev.allowed), packed)
    whole = implicit_goal_distances(space, tables, packed, keys=keys)
    assert np.array_equal(implicit_goal_distances(space, tables, packed, keys=keys, block=1), whole)
    # PAD_UP_TO 0: every frontier block grouped by predecessor counts instead of padded.
    monkeypatch.setattr(liveness, "PAD_UP_TO", 0)
    assert np.array_equal(implicit_goal_distances(space, tables, packed, keys=keys), whole)


def test_the_search_tells_its_progress_every_state_it_reaches() -> None:
    class Counter:
        total = 0

        def update(self, n: int) -> None:
            self.total += n

    space = StateSpace.of(ISR, 2)
    tables = PairTables.of(space)
    counter = Counter()
    dist = implicit_goal_distances(space, tables, None, progress=counter)
    assert counter.total == int((dist >= 0).sum())


# -- what the verifier reports ----------------------------------------------------------------


def test_a_shield_that_only_lets_agents_stay_is_live_at_the_goal_alone() -> None:
    ev = evaluate_shield(stay_only(ISR, 2))
    found = check_liveness(ev)
    assert found.live.sum() == 1 and found.live[found.goal_index]
    assert found.distance[found.goal_index] == 0 and found.map_distance[found.goal_index] == 0
    summary = liveness_summary(ev, found)
    assert not summary.holds and summary.live_states == 1
    assert summary.goal == positions_key(ISR.goals[:2])
    assert len(summary.deadlocked) == int(found.deadlocked.sum()) == int(found.map_live.sum()) - 1
    assert summary.deadlocked[0] == positions_key(ev.states[np.flatnonzero(found.deadlocked)[0]])


def test_a_shield_that_allows_everything_is_live_wherever_the_map_is() -> None:
    ev = random_sets(DEAD_END, 2, seed=0, p=1.0)
    found = check_liveness(ev)
    assert np.array_equal(found.distance, found.map_distance) and not found.deadlocked.any()
    summary = liveness_summary(ev, found)
    assert summary.holds and summary.deadlocked == ()
    dead = np.flatnonzero(~found.map_live)
    assert len(dead) and summary.map_deadlocked == tuple(positions_key(ev.states[s]) for s in dead)
    assert summary.seconds == found.seconds >= 0


@pytest.mark.parametrize(("k", "seed", "p"), [(2, 0, 0.6), (2, 1, 0.8), (3, 0, 0.6), (3, 1, 0.85)])
def test_the_map_search_from_the_shields_unreached_states_splits_them_like_the_edge_list(
    k: int, seed: int, p: float
) -> None:
    shield = random_table(DEAD_END, k, seed, p)
    states = enumerate_states(DEAD_END, k)
    masks = evaluate_shield(shield).allowed
    live = goal_distances(DEAD_END, states, masks) >= 0
    map_live = goal_distances(DEAD_END, states, None) >= 0
    assert (~live & map_live).any() and (~map_live).any() and not live.all()
    result = verify_streaming(shield, StreamOptions(chunk_size=97)).liveness
    assert result is not None
    positions = [tuple(map(tuple, s)) for s in states.tolist()]
    assert list(result.deadlocked) == [positions[n] for n in np.flatnonzero(map_live & ~live)]
    assert list(result.map_deadlocked) == [positions[n] for n in np.flatnonzero(~map_live)]
    # Both ways of the map's search (from the unreached states, from the goal) agree.
    space = StateSpace.of(DEAD_END, k)
    tables = PairTables.of(space)
    keys = DenseKeys(space, tables)
    packed = np.zeros(keys.size, dtype=np.uint32)
    keys.pack_codes(0, bits_to_codes(masks), packed)
    shield_live = implicit_goal_distances(space, tables, packed, keys=keys) >= 0
    for above in (0.0, 1.0):
        found = map_live_keys(space, tables, shield_live, keys=keys, from_goal_above=above)
        assert np.array_equal(keys.by_rank(found), map_live)


def test_the_map_search_returns_the_live_states_when_none_is_left_to_decide() -> None:
    space = StateSpace.of(SMALL, 2)
    tables = PairTables.of(space)
    keys = DenseKeys(space, tables)
    live = keys.valid_flags().copy()
    found = map_live_keys(space, tables, live, keys=keys)
    assert np.array_equal(found, live) and found is not live


# -- the way out of a deadlocked state ----------------------------------------------------------


def test_each_deadlocked_state_gets_a_safe_joint_action_one_step_nearer_the_goal() -> None:
    ev = evaluate_shield(stay_only(ISR, 2))
    found = check_liveness(ev)
    rows, joint = progress_joint_actions(ev, found)
    assert np.array_equal(rows, np.flatnonzero(found.deadlocked)) and joint.shape == (len(rows), 2)
    assert not unsafe(ISR, ev.states[rows], joint, ev.freeze_on_goal).unsafe.any()
    nxt = step_of(ev, rows, joint)
    assert (nxt >= 0).all()
    assert np.array_equal(found.map_distance[nxt], found.map_distance[rows] - 1)


@settings(max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), p=st.floats(0.3, 0.8))
def test_a_way_out_leads_into_the_shields_live_states_when_a_safe_one_does(
    seed: int, p: float
) -> None:
    ev = random_sets(DEAD_END, 2, seed, p)
    found = check_liveness(ev)
    rows, joint = progress_joint_actions(ev, found)
    if not len(rows):
        return
    assert not unsafe(DEAD_END, ev.states[rows], joint).unsafe.any()
    nxt = step_of(ev, rows, joint)
    into_live = found.live[nxt]
    # Where the chosen action does not enter a live state, no safe joint action does.
    every = np.stack(np.unravel_index(np.arange(NUM_ACTIONS**2), (NUM_ACTIONS,) * 2), axis=1)
    for r, entered in zip(rows, into_live):
        if entered:
            continue
        reps = np.repeat(np.array([r]), len(every))
        safe = ~unsafe(DEAD_END, ev.states[reps], every).unsafe
        assert not found.live[step_of(ev, reps[safe], every[safe])].any()


def test_a_live_shield_has_no_way_out_to_give() -> None:
    ev = random_sets(ISR, 2, seed=0, p=1.0)
    rows, joint = progress_joint_actions(ev, check_liveness(ev))
    assert rows.shape == (0,) and joint.shape == (0, 2)


# -- the state index and the dense keys ---------------------------------------------------------


@pytest.mark.parametrize(("layout", "k"), [(ISR, 1), (ISR, 2), (SMALL, 3)])
def test_the_state_index_finds_every_enumerated_state_and_no_other(layout: Layout, k: int) -> None:
    states = enumerate_states(layout, k)
    index = StateIndex(layout, states)
    assert np.array_equal(index.lookup(states), np.arange(len(states)))
    if k > 1:
        stacked = np.repeat(states[:5, :1], k, axis=1)  # every agent on agent 0's cell
        assert (index.lookup(stacked) == -1).all()


def test_joint_view_broadcasts_the_chosen_agents_actions_over_the_joint_actions() -> None:
    assert joint_view(3, (1,)) == [-1, 1, NUM_ACTIONS, 1]
    assert joint_view(3, (0, 2)) == [-1, NUM_ACTIONS, 1, NUM_ACTIONS]


@pytest.mark.parametrize(("layout", "k"), [(ISR, 2), (SMALL, 3)])
def test_dense_keys_are_the_states_in_index_order(layout: Layout, k: int) -> None:
    space = StateSpace.of(layout, k)
    keys = DenseKeys(space, PairTables.of(space))
    valid = keys.valid_flags()
    assert keys.size == space.num_floor**k and int(valid.sum()) == space.count
    ranked = keys.rank_keys(0, space.count)
    assert np.array_equal(ranked, np.flatnonzero(valid))
    assert np.array_equal(keys.rank_keys(7, 19), ranked[7:19])
    cells = keys.cells(ranked)
    assert np.array_equal(keys.keys(cells), ranked)
    assert np.array_equal(space.positions(cells), enumerate_states(layout, k))
    assert np.array_equal(keys.by_rank(np.arange(keys.size)), ranked)


@given(codes=st.lists(st.lists(st.integers(0, 31), min_size=3, max_size=3), min_size=1))
def test_packing_puts_each_agents_five_bit_mask_at_its_own_offset(codes: list[list[int]]) -> None:
    array = np.array(codes, dtype=np.uint8)
    packed = DenseKeys.pack(array)
    assert packed.dtype == np.uint32
    for i in range(3):
        assert np.array_equal((packed >> np.uint32(5 * i)) & np.uint32(31), array[:, i])


def test_a_table_shield_and_its_evaluation_agree_on_liveness() -> None:
    states = enumerate_states(SMALL, 2)
    masks = np.random.default_rng(3).random((len(states), 2, NUM_ACTIONS)) < 0.6
    shield = TableShield(SMALL, 2, states, masks, np.zeros((2, NUM_ACTIONS), dtype=bool))
    ev = evaluate_shield(shield)
    direct = check_liveness(Evaluated(SMALL, 2, states, masks))
    via_shield = check_liveness(ev)
    index = StateIndex(SMALL, ev.states).lookup(states)
    assert np.array_equal(via_shield.distance[index], direct.distance)
