"""The batched environment contract (``envs.base``): the ``VecEnv`` protocol, joint-action
validation and the joint-action grid."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from shieldkit.envs import ENV_IDS, env_spec, make
from shieldkit.envs.base import VecEnv, check_actions, joint_action_grid


@given(st.integers(1, 6), st.integers(1, 4))
def test_the_joint_action_grid_is_every_joint_action_once_agent_0_major(a: int, k: int) -> None:
    grid = joint_action_grid(a, k)
    assert grid.dtype == np.int64 and grid.shape == (a**k, k)
    assert [tuple(row) for row in grid.tolist()] == list(itertools.product(range(a), repeat=k))


@given(st.integers(1, 5), st.integers(1, 3), st.data())
def test_row_j_of_the_grid_is_the_unravelled_index_j(a: int, k: int, data: st.DataObject) -> None:
    j = data.draw(st.integers(0, a**k - 1))
    assert tuple(joint_action_grid(a, k)[j]) == np.unravel_index(j, (a,) * k)


@given(
    st.integers(1, 4),
    st.integers(1, 4),
    st.integers(1, 6),
    st.sampled_from([np.int8, np.int32, np.int64, np.uint8, np.float32, np.float64]),
    st.data(),
)
def test_every_integer_valued_action_array_in_range_is_accepted_as_integers(
    b: int, k: int, a: int, dtype: type, data: st.DataObject
) -> None:
    values = data.draw(hnp.arrays(np.int64, (b, k), elements=st.integers(0, a - 1)))
    out = check_actions(values.astype(dtype), b, k, a)
    assert out.dtype.kind in "iu" and np.array_equal(out, values)


@given(st.integers(1, 4), st.integers(1, 4), st.integers(1, 6), st.data())
def test_any_action_out_of_range_is_refused_naming_it(
    b: int, k: int, a: int, data: st.DataObject
) -> None:
    values = data.draw(hnp.arrays(np.int64, (b, k), elements=st.integers(0, a - 1)))
    bad = data.draw(st.one_of(st.integers(-50, -1), st.integers(a, a + 50)))
    at = data.draw(st.tuples(st.integers(0, b - 1), st.integers(0, k - 1)))
    values[at] = bad
    with pytest.raises(ValueError, match=rf"out of range: actions are integers in \[0, {a}\)"):
        check_actions(values, b, k, a)


@pytest.mark.parametrize(
    ("actions", "needle"),
    [
        (np.zeros((2, 3), np.int64), r"shape \(num_envs, agents\) = \(2, 2\), got \(2, 3\)"),
        (np.zeros(4, np.int64), r"got \(4,\)"),
        (np.array([[0.5, 1.0], [0.0, 0.0]]), "must be integers, got dtype float64"),
        (np.array([[np.nan, 1.0], [0.0, 0.0]]), "must be integers"),
        (np.array([["a", "b"], ["c", "d"]]), "must be integers"),
        (np.array([[True, False], [False, False]]), "must be integers, got dtype bool"),
    ],
)
def test_a_bad_joint_action_array_is_a_value_error_saying_what_was_expected(
    actions: np.ndarray, needle: str
) -> None:
    with pytest.raises(ValueError, match=needle):
        check_actions(actions, 2, 2, 5)


def test_an_empty_batch_of_actions_passes_the_range_check() -> None:
    assert check_actions(np.zeros((0, 2), np.int64), 0, 2, 5).shape == (0, 2)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_environment_is_a_vec_env_and_auto_resets_in_the_same_step(env_id: str) -> None:
    env = make(env_id, num_envs=2, seed=0, horizon=2)
    assert isinstance(env, VecEnv) and env.horizon == 2
    env.reset(seed=0)
    stay = np.full((2, env.num_agents), env_spec(env_id).action_names.index("stay"), np.int64)
    env.step(stay)
    obs, reward, term, trunc, info = env.step(stay)
    assert (term | trunc).all() and reward.shape == (2,) and reward.dtype == np.float32
    assert {"unsafe", "final_obs", "final_state"} <= set(info)
    assert info["final_obs"].shape == obs.shape
    assert info["final_state"].shape == env.state().shape
    # Same-step auto-reset: the episode restarts inside this step, so one more step is not
    # past the horizon.
    _, _, term, trunc, _ = env.step(stay)
    assert not (term | trunc).any()


def test_a_non_environment_is_not_a_vec_env() -> None:
    assert not isinstance(object(), VecEnv)
