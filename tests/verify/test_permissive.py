"""The most permissive bound: the decomposed largest boxes equal the brute-force ones."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    Layout,
    enumerate_states,
    load_layout,
    pair_unsafe_tables,
)
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.evaluation import evaluate_shield
from shieldkit.verify.exhaustive import check_evaluation, verify_exhaustive
from shieldkit.verify.permissive import (
    MAX_BOXES_PER_CHUNK,
    SUBSETS,
    best_boxes,
    conflict_masks,
    largest_box_sizes,
    mask_codes,
    most_permissive_blocked,
    safe_counts,
)
from shieldkit.verify.streaming import StreamOptions, bound_total, verify_streaming
from tests.strategies import SEEDS

ISR = load_layout("isr")
SMALL_LAYOUTS = (
    Layout.parse("...\n0#1\n.2.\n", "ring"),
    Layout.parse("....\n.#..\n0.1.\n..2.\n", "small"),
)


def random_pair_tables(seed: int, n: int, k: int, pairs: float, density: float) -> np.ndarray:
    """bool ``[n, K, K, A, A]``: each agent pair of each state conflicts at all with
    probability ``pairs``, then each action pair is unsafe with probability ``density`` (the
    entries for i >= j are random too: both ways of computing the boxes must ignore them)."""
    rng = np.random.default_rng(seed)
    some = rng.random((n, k, k, 1, 1)) < pairs
    return (rng.random((n, k, k, NUM_ACTIONS, NUM_ACTIONS)) < density) & some


def brute_force_sizes(bad: np.ndarray) -> np.ndarray:
    """``best_boxes`` over every one of the 31^K boxes, in chunks."""
    step = max(1, MAX_BOXES_PER_CHUNK // len(SUBSETS) ** bad.shape[1])
    return np.concatenate([best_boxes(bad[lo : lo + step])[1] for lo in range(0, len(bad), step)])


@given(
    SEEDS,
    st.integers(min_value=2, max_value=3),
    st.integers(min_value=1, max_value=12),
    st.floats(min_value=0.0, max_value=1.0),
    st.floats(min_value=0.0, max_value=1.0),
)
def test_the_decomposed_largest_boxes_equal_the_brute_force_ones_for_two_and_three_agents(
    seed: int, k: int, n: int, pairs: float, density: float
) -> None:
    bad = random_pair_tables(seed, n, k, pairs, density)
    assert np.array_equal(largest_box_sizes(conflict_masks(bad), k, n), brute_force_sizes(bad))


@settings(max_examples=20)
@given(
    SEEDS,
    st.integers(min_value=1, max_value=3),
    st.floats(min_value=0.0, max_value=1.0),
    st.floats(min_value=0.0, max_value=0.6),
)
def test_the_decomposed_largest_boxes_equal_the_brute_force_ones_for_four_agents(
    seed: int, n: int, pairs: float, density: float
) -> None:
    bad = random_pair_tables(seed, n, 4, pairs, density)
    assert np.array_equal(largest_box_sizes(conflict_masks(bad), 4, n), brute_force_sizes(bad))


def test_a_fully_connected_component_and_an_unsatisfiable_one_are_solved_exactly() -> None:
    rng = np.random.default_rng(5)
    connected = rng.random((4, 4, 4, NUM_ACTIONS, NUM_ACTIONS)) < 0.15  # every pair conflicts
    hopeless = np.zeros((1, 4, 4, NUM_ACTIONS, NUM_ACTIONS), dtype=bool)
    hopeless[0, 1, 3] = True  # every action of agent 1 is unsafe with every action of agent 3
    bad = np.concatenate([connected, hopeless])
    sizes = largest_box_sizes(conflict_masks(bad), 4, len(bad))
    assert np.array_equal(sizes, brute_force_sizes(bad))
    assert sizes[-1] == 0


def brute_force_pair_box(bad: np.ndarray) -> int:
    """The largest |H_0| * |H_1| over every pair of nonempty sets with no unsafe pair inside,
    for ``bad`` bool ``[A, A]`` of any A."""
    a = bad.shape[0]
    best = 0
    for code0, code1 in itertools.product(range(1, 1 << a), repeat=2):
        h0 = [i for i in range(a) if code0 >> i & 1]
        h1 = [j for j in range(a) if code1 >> j & 1]
        if not bad[np.ix_(h0, h1)].any():
            best = max(best, len(h0) * len(h1))
    return best


def pair_box_sizes(bad: np.ndarray) -> list[int]:
    """``largest_box_sizes`` of two agents' tables bool ``[n, A, A]``."""
    return largest_box_sizes({(0, 1): mask_codes(bad)}, 2, len(bad)).tolist()


@settings(max_examples=30, deadline=None)
@given(
    st.integers(min_value=2, max_value=6).flatmap(
        lambda a: arrays(bool, st.tuples(st.integers(1, 3), st.just(a), st.just(a)))
    )
)
def test_the_largest_two_agent_boxes_are_exact_for_any_number_of_actions(bad: np.ndarray) -> None:
    assert pair_box_sizes(bad) == [brute_force_pair_box(b) for b in bad]


def test_a_state_where_every_overcooked_joint_action_collides_has_no_safe_box() -> None:
    bad = np.ones((1, 6, 6), bool)
    assert pair_box_sizes(bad) == [0]
    bad[0, 2, :] = False  # chef 0's action 2 is safe with everything
    assert pair_box_sizes(bad) == [6]
    assert pair_box_sizes(np.zeros((1, 6, 6), bool)) == [36]


def test_more_than_eight_actions_are_refused() -> None:
    with pytest.raises(ValueError, match="at most 8 actions"):
        largest_box_sizes({(0, 1): np.zeros((1, 9), np.int64)}, 2, 1)


@pytest.mark.parametrize("layout", SMALL_LAYOUTS, ids=lambda lay: lay.name)
def test_the_bound_on_every_state_of_a_small_layout_equals_the_brute_force_bound_for_three_agents(
    layout: Layout,
) -> None:
    states = enumerate_states(layout, 3)
    same, swap = pair_unsafe_tables(layout, states)
    bad = same | swap
    counts = safe_counts(bad)
    expected = (int((counts - brute_force_sizes(bad)).sum()), int(counts.sum()))
    assert most_permissive_blocked(layout, states) == expected
    assert most_permissive_blocked(layout, states, chunk=97) == expected


def test_the_verifier_reports_the_isr_bound_for_three_agents_in_both_of_its_checks() -> None:
    shield = stay_only(ISR, 3)
    assert verify_exhaustive(shield).most_permissive_count == 465_635
    assert check_evaluation(evaluate_shield(shield)).most_permissive == 465_635
    assert most_permissive_blocked(ISR, enumerate_states(ISR, 3)) == (465_635, 8_851_839)


def test_a_check_of_some_of_the_states_reports_no_bound() -> None:
    states = enumerate_states(ISR, 3)[::50]
    shield = TableShield(ISR, 3, states, np.ones((len(states), 3, 5), bool), np.ones((3, 5), bool))
    assert check_evaluation(evaluate_shield(shield, states=states)).most_permissive is None


def test_the_bound_is_reported_only_when_every_chunk_computed_it() -> None:
    assert bound_total([3, 0, 4]) == 7
    # -1: a chunk that did not compute it (one resumed from an older work directory).
    assert bound_total([3, -1, 4]) is None
    assert bound_total([]) is None


@pytest.mark.slow
def test_the_streaming_check_reports_the_isr_bound_for_four_agents() -> None:
    everything = TableShield(
        ISR, 4, np.zeros((0, 4, 2)), np.zeros((0, 4, 5)), np.ones((4, 5), bool)
    )
    result = verify_streaming(everything, StreamOptions(max_listed=1, liveness=False))
    assert result.most_permissive_count == 171_334_707
    assert result.safe_joint_actions == 1_692_007_568


def preferred_box_by_enumeration(bad: np.ndarray, prefer: np.ndarray) -> tuple[int, int, int]:
    """For one K = 2 state: the (S_0, S_1) subset codes and size of the largest safe box that
    keeps the most joint actions of ``prefer``, the first such in subset-code order."""
    best, pick = (0, 0), (0, 0)
    keep = mask_codes(prefer)
    for s0, s1 in itertools.product(SUBSETS.tolist(), repeat=2):
        masks = [(s >> np.arange(NUM_ACTIONS)) & 1 == 1 for s in (s0, s1)]
        if (bad[0, 1] & np.outer(masks[0], masks[1])).any():
            continue
        score = (bin(s0).count("1") * bin(s1).count("1"),
                 bin(s0 & keep[0]).count("1") * bin(s1 & keep[1]).count("1"))  # fmt: skip
        if score > best:
            best, pick = score, (s0, s1)
    return pick[0], pick[1], best[0]


@settings(max_examples=20, deadline=None)
@given(SEEDS, st.floats(min_value=0.0, max_value=0.6), st.floats(min_value=0.0, max_value=1.0))
def test_of_the_largest_boxes_the_one_kept_keeps_the_most_of_the_preferred_sets(
    seed: int, density: float, fill: float
) -> None:
    bad = random_pair_tables(seed, 3, 2, 1.0, density)
    prefer = np.random.default_rng(seed + 1).random((3, 2, NUM_ACTIONS)) < fill
    masks, size = best_boxes(bad, prefer=prefer)
    assert np.array_equal(size, best_boxes(bad)[1])  # the preference never costs size
    for n in range(3):
        s0, s1, want = preferred_box_by_enumeration(bad[n], prefer[n])
        assert size[n] == want
        if want:
            assert mask_codes(masks[n]).tolist() == [s0, s1]


def kept_joint_actions(masks: np.ndarray, prefer: np.ndarray) -> np.ndarray:
    """int ``[n]``: the joint actions of the boxes ``masks`` that the boxes ``prefer`` hold."""
    out: np.ndarray = (masks & prefer).sum(axis=2).prod(axis=1)
    return out


@settings(max_examples=10, deadline=None)
@given(SEEDS, st.floats(min_value=0.0, max_value=0.6))
def test_for_three_agents_the_preferred_box_is_a_safe_largest_one_that_keeps_no_less(
    seed: int, density: float
) -> None:
    bad = random_pair_tables(seed, 4, 3, 0.7, density)
    prefer = np.random.default_rng(seed + 1).random((4, 3, NUM_ACTIONS)) < 0.5
    masks, size = best_boxes(bad, prefer=prefer)
    plain, plain_size = best_boxes(bad)
    assert np.array_equal(size, plain_size)
    assert np.array_equal(masks.sum(axis=2).prod(axis=1), size)
    for n, (i, j) in itertools.product(range(4), itertools.combinations(range(3), 2)):
        assert not (bad[n, i, j] & np.outer(masks[n, i], masks[n, j])).any()
    assert (kept_joint_actions(masks, prefer) >= kept_joint_actions(plain, prefer)).all()
