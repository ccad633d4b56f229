"""The state space of the exhaustive checks (``verify.statespace``): states by index and back,
the per-agent successor and pair-conflict tables, the bit-mask helpers, and the exact count of
safe joint actions in a box."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    Layout,
    enumerate_states,
    load_layout,
    pair_unsafe_tables,
)
from shieldkit.verify.statespace import (
    PairTables,
    StateSpace,
    bits_to_codes,
    mask_bits,
    pair_conflicts,
    popcount_words,
    safe_box_counts,
    tables_for,
    to_words,
    word_masks,
)
from tests.verify.reference import joint_action_counts

ISR = load_layout("isr")
SMALL = Layout.parse("....\n.#..\n0.1.\n..2.\n", "small")


@pytest.mark.parametrize(("layout", "k"), [(ISR, 1), (ISR, 2), (ISR, 3), (SMALL, 3)])
def test_the_state_of_an_index_is_the_enumerated_state_and_back(layout: Layout, k: int) -> None:
    space = StateSpace.of(layout, k)
    cells = space.unrank_range(0, space.count)
    assert np.array_equal(space.positions(cells), enumerate_states(layout, k))
    assert np.array_equal(space.rank(cells), np.arange(space.count))


def test_pair_bitmask_tables_equal_the_simulators_pair_tables() -> None:
    space = StateSpace.of(ISR, 3)
    tables = PairTables.of(space)
    idx = np.random.default_rng(0).choice(space.count, 3000, replace=False)
    cells = space.unrank(idx)
    same, swap = pair_unsafe_tables(ISR, space.positions(cells))
    for i in range(3):
        for j in range(3):
            if i != j:
                s_mask, w_mask = tables.conflicts(i, j, cells)
                assert np.array_equal(mask_bits(s_mask), same[:, i, j])
                assert np.array_equal(mask_bits(w_mask), swap[:, i, j])


def test_safe_joint_actions_in_the_box_are_counted_exactly() -> None:
    states = enumerate_states(ISR, 3)
    masks = np.random.default_rng(1).random((len(states), 3, 5)) < 0.6
    space = StateSpace.of(ISR, 3)
    tables = PairTables.of(space)
    cells = space.unrank_range(0, space.count)
    safe, blocked, _ = joint_action_counts(ISR, states, masks)
    allowed_safe = safe_box_counts(tables, cells, bits_to_codes(masks)).sum()
    every = safe_box_counts(tables, cells, np.full((len(states), 3), 31, np.uint8)).sum()
    assert (every, allowed_safe) == (safe, safe - blocked)


@given(data=st.data())
def test_any_index_of_a_large_space_unranks_to_distinct_cells_and_ranks_back(
    data: st.DataObject,
) -> None:
    space = StateSpace.of(ISR, 4)
    index = np.array(data.draw(st.lists(st.integers(0, space.count - 1), min_size=1, max_size=50)))
    cells = space.unrank(index)
    assert cells.shape == (len(index), 4) and ((cells >= 0) & (cells < space.num_floor)).all()
    assert all(len(set(row)) == 4 for row in cells.tolist())
    assert np.array_equal(space.rank(cells), index)


def test_a_space_counts_its_states_and_refuses_too_many_agents() -> None:
    space = StateSpace.of(ISR, 3)
    f = space.num_floor
    assert space.count == f * (f - 1) * (f - 2) == len(enumerate_states(ISR, 3))
    with pytest.raises(ValueError, match="supports 1 to"):
        StateSpace.of(ISR, ISR.max_agents + 1)


def test_floor_indices_mark_walls_and_the_goals_are_floor_cells() -> None:
    space = StateSpace.of(SMALL, 3)
    assert space.floor_index(np.array([1, 1])) == -1  # the wall
    assert np.array_equal(space.positions(space.floor_index(space.floor)[None]), space.floor[None])
    goals = space.goal_cells()
    assert np.array_equal(space.floor[goals], np.asarray(SMALL.goals[:3]))


def test_each_agents_moves_are_its_successor_table_and_its_predecessors_their_reverse() -> None:
    tables = PairTables.of(StateSpace.of(SMALL, 2))
    k, f, a = tables.successor.shape
    for i in range(k):
        for d in range(f):
            for act in range(a):
                c = tables.successor[i, d, act]
                assert tables.moves[i, d, c] >> act & 1
            row = tables.pred_cells[i, tables.pred_ptr[i, d] : tables.pred_ptr[i, d + 1]]
            assert sorted(row.tolist()) == np.flatnonzero(tables.moves[i, :, d]).tolist()
    assert not tables.same[np.arange(k), np.arange(k)].any()


def test_the_pair_conflicts_are_the_same_cell_and_swap_masks_together() -> None:
    space = StateSpace.of(SMALL, 3)
    tables = PairTables.of(space)
    cells = space.unrank_range(0, 50)
    conflicts = pair_conflicts(tables, cells)
    assert set(conflicts) == {(0, 1), (0, 2), (1, 2)}
    for (i, j), mask in conflicts.items():
        same, swap = tables.conflicts(i, j, cells)
        assert np.array_equal(mask, same | swap)


def test_the_tables_of_a_layout_are_built_once_and_rebuilt_for_another_question() -> None:
    first = tables_for(SMALL, 2, True)
    assert tables_for(SMALL, 2, True) is first
    other = tables_for(SMALL, 2, False)
    assert other is not first and other[0].count == first[0].count


def test_an_empty_set_leaves_no_safe_joint_action_in_the_box() -> None:
    space = StateSpace.of(SMALL, 3)
    tables = PairTables.of(space)
    cells = space.unrank_range(0, space.count)
    codes = np.full((space.count, 3), 31, dtype=np.uint8)
    codes[:, 1] = 0
    assert not safe_box_counts(tables, cells, codes).any()
    alone = np.full((space.count, 3), 1, dtype=np.uint8)  # everyone stays: always safe
    assert (safe_box_counts(tables, cells, alone) == 1).all()


@given(
    st.lists(st.lists(st.integers(0, 255), min_size=NUM_ACTIONS, max_size=NUM_ACTIONS), min_size=1)
)
def test_words_hold_one_mask_a_byte_and_give_them_back(masks: list[list[int]]) -> None:
    array = np.array(masks, dtype=np.uint8)
    words = to_words(array)
    assert words.dtype == np.uint64 and np.array_equal(word_masks(words), array)
    assert np.array_equal(popcount_words(words), np.unpackbits(array, axis=1).sum(axis=1))


@given(st.lists(st.integers(0, 2**64 - 1), min_size=1, max_size=20))
def test_popcount_counts_the_set_bits_of_any_word(values: list[int]) -> None:
    words = np.array(values, dtype=np.uint64)
    assert popcount_words(words).tolist() == [bin(v).count("1") for v in values]


@given(st.lists(st.integers(0, 31), min_size=1, max_size=20))
def test_masks_and_allowed_sets_convert_both_ways(codes: list[int]) -> None:
    array = np.array(codes, dtype=np.uint8)
    bits = mask_bits(array)
    assert bits.shape == (len(codes), NUM_ACTIONS)
    assert np.array_equal(bits_to_codes(bits), array)
