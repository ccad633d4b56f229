"""A shield evaluated on gridworld states (``verify.evaluation``): every state in any batch
size, the shield's own layout and the fit check, and the allowed unsafe agent pairs, which
decide constraint (1) exactly as the joint actions do."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.envs.gridworld import NUM_ACTIONS, Layout, enumerate_states, load_layout, unsafe
from shieldkit.errors import ShieldkitError
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.evaluation import (
    check_shield_fits,
    covers_all_states,
    evaluate_shield,
    pair_violations,
    shield_layout,
    violation_arrays,
)
from tests.helpers import isr_learned_shield, random_table

ISR = load_layout("isr")
SMALL = Layout.parse("....\n.#..\n0.1.\n..2.\n", "small")


def test_every_state_is_evaluated_the_same_in_any_batch_size() -> None:
    shield = isr_learned_shield(hidden=(16,))
    ev = evaluate_shield(shield)
    floor = len(ISR.floor_cells)
    assert len(ev.states) == math.perm(floor, 2) and covers_all_states(ev)
    assert np.array_equal(ev.states, enumerate_states(ISR, 2))
    assert ev.safety.dtype == np.float32 and np.array_equal(ev.allowed, ev.safety > ev.threshold)
    # float32 matmuls round by batch size (BATCH_TOLERANCE of shieldkit.testing): close, and
    # the same decisions away from the threshold; a table decides bit for bit.
    small_batches = evaluate_shield(shield, batch_size=7)
    np.testing.assert_allclose(small_batches.safety, ev.safety, atol=1e-6)
    clear = np.abs(ev.safety - ev.threshold) > 1e-4
    assert np.array_equal(small_batches.allowed[clear], ev.allowed[clear])
    table = random_table(ISR, 2, seed=4)
    assert np.array_equal(
        evaluate_shield(table, batch_size=7).safety, evaluate_shield(table).safety
    )
    assert ev.error_bound is not None and ev.error_bound.shape == ev.safety.shape
    assert ev.freeze_on_goal and ev.env_config == {"freeze_on_goal": True}


def test_given_states_are_evaluated_alone_and_do_not_cover_the_layout() -> None:
    shield = random_table(ISR, 2, seed=0)
    every = evaluate_shield(shield)
    some = evaluate_shield(shield, states=every.states[100:140])
    assert np.array_equal(some.allowed, every.allowed[100:140]) and not covers_all_states(some)


def test_the_layout_is_the_shields_own_then_its_recorded_text_then_its_name() -> None:
    table = stay_only(ISR, 2)
    assert shield_layout(table) is table.layout
    learned = isr_learned_shield(hidden=(8,))
    assert shield_layout(learned).text == ISR.text
    by_name = dataclasses.replace(learned.meta, layout_text=None)
    assert shield_layout(Described(by_name)).text == ISR.text
    with pytest.raises(ShieldkitError, match="shield layout: "):
        shield_layout(Described(dataclasses.replace(by_name, layout="no-such-layout")))
    with pytest.raises(ShieldkitError, match="Overcooked shields get a sampled audit"):
        shield_layout(Described(dataclasses.replace(learned.meta, env_id="overcooked")))


class Described:
    """A shield that is only its metadata, and returns ``shape`` from ``safety``."""

    def __init__(self, meta: object, shape: tuple[int, ...] | None = None) -> None:
        self.meta = meta
        self.shape = shape

    def safety(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros(self.shape or (len(obs), 2, NUM_ACTIONS), dtype=np.float32)

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        return self.safety(obs) > 0.5


def test_a_shield_that_does_not_fit_the_layout_is_refused_naming_what_it_is_for() -> None:
    meta = isr_learned_shield(hidden=(8,)).meta
    with pytest.raises(ShieldkitError, match="observation size 42"):
        check_shield_fits(Described(dataclasses.replace(meta, obs_dim=42)), ISR)  # type: ignore[arg-type]
    with pytest.raises(ShieldkitError, match="6 actions, not 5"):
        check_shield_fits(Described(dataclasses.replace(meta, num_actions=6)), ISR)  # type: ignore[arg-type]
    with pytest.raises(ShieldkitError, match=r"shield does not fit layout: .*supports 1 to"):
        check_shield_fits(Described(dataclasses.replace(meta, agents=99)), ISR)  # type: ignore[arg-type]
    with pytest.raises(ShieldkitError, match="returned shape"):
        evaluate_shield(Described(meta, shape=(3, 2, NUM_ACTIONS)), ISR)  # type: ignore[arg-type]


@settings(max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), p=st.floats(0.2, 0.9), freeze=st.booleans())
def test_an_allowed_unsafe_pair_exists_exactly_where_an_allowed_joint_action_is_unsafe(
    seed: int, p: float, freeze: bool
) -> None:
    states = enumerate_states(SMALL, 3)
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(states), size=40, replace=False)
    pos = states[rows]
    allowed = rng.random((40, 3, NUM_ACTIONS)) < p
    allowed[:, :, 0] |= ~allowed.any(axis=-1)  # nonempty sets: a pair needs a completion
    by_pairs = pair_violations(SMALL, pos, allowed, freeze).any(axis=(1, 2, 3, 4))
    joints = np.array(list(itertools.product(range(NUM_ACTIONS), repeat=3)))
    for n in range(40):
        box = joints[allowed[n][np.arange(3), joints].all(axis=1)]
        flagged = unsafe(SMALL, np.repeat(pos[n : n + 1], len(box), 0), box, freeze).unsafe
        assert by_pairs[n] == flagged.any()


def test_the_violation_arrays_list_every_allowed_unsafe_pair_with_an_unsafe_completion() -> None:
    shield = random_table(SMALL, 3, seed=1, p=0.8)
    ev = evaluate_shield(shield)
    found = violation_arrays(SMALL, ev.states, ev.allowed, True)
    pairs = pair_violations(SMALL, ev.states, ev.allowed, True)
    nonempty = ev.allowed.any(axis=-1).all(axis=-1)
    assert len(found["state"]) == int(pairs[nonempty].sum()) > 0
    assert (found["i"] < found["j"]).all() and set(np.unique(found["kind"])) <= {0, 1}
    joint = found["joint"]
    rows = np.arange(len(joint))
    assert (joint[rows, found["i"]] == found["a_i"]).all()
    assert ev.allowed[found["state"][:, None], np.arange(3)[None], joint].all()
    assert unsafe(SMALL, ev.states[found["state"]], joint).unsafe.all()
    assert list(found["state"]) == sorted(found["state"])


def test_no_states_give_empty_violation_arrays_of_the_right_shapes() -> None:
    empty = violation_arrays(
        ISR, np.zeros((0, 2, 2), dtype=np.int64), np.zeros((0, 2, 5), bool), True
    )
    assert all(len(v) == 0 for v in empty.values()) and empty["joint"].shape == (0, 2)


def test_a_table_that_allows_nothing_has_no_pair_violations() -> None:
    nothing = TableShield(ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.zeros((2, 5), bool))
    ev = evaluate_shield(nothing)
    assert not pair_violations(ISR, ev.states, ev.allowed).any()
    assert len(violation_arrays(ISR, ev.states, ev.allowed, True)["state"]) == 0
