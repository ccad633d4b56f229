"""``ShieldedVecEnv``: B environments x K agent slots, one shield call per step for all."""

from __future__ import annotations

import numpy as np
import pytest

from shieldkit.envs.gridworld import NUM_ACTIONS, encode_obs, enumerate_states, load_layout
from shieldkit.errors import ShieldFileError
from shieldkit.table import TableShield, stay_only
from shieldkit.vector import ShieldedVecEnv
from shieldkit.verify.permissive import most_permissive_table
from tests.core.test_masking import CountingShield
from tests.helpers import isr_learned_shield

ISR = load_layout("isr")


def test_the_shield_is_called_once_per_step_for_all_environments() -> None:
    shield = CountingShield(stay_only(ISR, 2))
    env = ShieldedVecEnv("gridworld", shield, num_envs=16, seed=0, memo=False)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(32, dtype=np.int64))
    assert shield.calls["safety"] + shield.calls["allowed"] == 6 == env.shield_calls


def test_with_the_memo_the_shield_sees_only_states_it_has_not_seen_before() -> None:
    shield = CountingShield(stay_only(ISR, 2))
    env = ShieldedVecEnv("gridworld", shield, num_envs=16, seed=0)
    assert env.memo is not None
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(32, dtype=np.int64))  # everyone stays: the same 16 states
    assert shield.calls["safety"] == 1 == env.shield_calls
    assert env.memo.size == len(np.unique(env.vec_env.cells, axis=0))


def masks_on_every_state(env: ShieldedVecEnv, states: np.ndarray, seed: int) -> np.ndarray:
    """``env``'s masks bool ``[N, K, A]`` on every state, visited in a shuffled order in
    batches of the env's B (after some random play that fills part of a memo)."""
    b, k = env.envs, env.agents
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(20):
        masks = env.action_masks()
        env.step(np.where(masks, rng.random(masks.shape), -1.0).argmax(axis=1))
    out = np.zeros((len(states), k, NUM_ACTIONS), dtype=bool)
    order = rng.permutation(len(states))
    order = np.concatenate([order, order[: (-len(order)) % b]])
    for lo in range(0, len(order), b):
        rows = order[lo : lo + b]
        env.vec_env.place(states[rows])
        env._observe(env.vec_env._encode(env.vec_env.cells))
        out[rows] = env.action_masks().reshape(b, k, NUM_ACTIONS)
    return out


@pytest.mark.parametrize("agents", [2, 3])
def test_memoized_masks_are_the_unmemoized_masks_on_every_isr_state(agents: int) -> None:
    shield = isr_learned_shield(agents=agents, seed=agents)
    states = enumerate_states(ISR, agents)
    memo = ShieldedVecEnv("gridworld", shield, num_envs=64, seed=1, memo=True, agents=agents)
    plain = ShieldedVecEnv("gridworld", shield, num_envs=64, seed=1, memo=False, agents=agents)
    assert memo.memo is not None and plain.memo is None
    with_memo = masks_on_every_state(memo, states, seed=agents)
    assert memo.memo.size == len(states)
    assert np.array_equal(with_memo, masks_on_every_state(plain, states, seed=agents))
    assert np.array_equal(with_memo, shield.allowed(encode_obs(ISR, states)))


def test_the_memo_is_off_where_it_does_not_fit_and_refused_when_asked_for_there(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from shieldkit import vector

    shield = most_permissive_table(ISR, 2)
    monkeypatch.setattr(vector, "MEMO_MAX_STATES", 43**2 - 1)
    assert ShieldedVecEnv("gridworld", shield, num_envs=4).memo is None
    with pytest.raises(ValueError, match="memo=True needs a gridworld of at most 1,848"):
        ShieldedVecEnv("gridworld", shield, num_envs=4, memo=True)
    assert ShieldedVecEnv("gridworld", None, num_envs=4, memo=None).memo is None


def test_action_masks_are_every_slots_allowed_set() -> None:
    shield = most_permissive_table(ISR, 2)
    env = ShieldedVecEnv("gridworld", shield, num_envs=8, seed=1)
    env.reset(seed=1)
    masks = env.action_masks()
    expected = shield.allowed(env.vec_env._encode(env.vec_env._cells))
    assert masks.shape == (16, NUM_ACTIONS) and masks.dtype == np.bool_
    assert np.array_equal(masks, expected.reshape(16, NUM_ACTIONS))


def test_random_agents_within_a_certified_shield_never_collide() -> None:
    env = ShieldedVecEnv("gridworld", most_permissive_table(ISR, 2), num_envs=32, seed=2)
    rng = np.random.default_rng(2)
    env.reset(seed=2)
    for _ in range(200):
        masks = env.action_masks()
        actions = np.where(masks, rng.random(masks.shape), -1.0).argmax(axis=1)
        _, rewards, term, trunc, infos = env.step(actions)
        assert not infos["unsafe"].any()
        assert rewards.shape == term.shape == trunc.shape == (64,)


def test_without_a_shield_every_action_is_allowed_and_collisions_happen() -> None:
    env = ShieldedVecEnv("gridworld", None, num_envs=32, seed=3)
    rng = np.random.default_rng(3)
    env.reset(seed=3)
    unsafe = 0
    for _ in range(200):
        assert env.action_masks().all()
        _, _, _, _, infos = env.step(rng.integers(0, NUM_ACTIONS, 64))
        unsafe += int(infos["unsafe"].sum())
    assert unsafe > 0 and env.shield_calls == 0


def test_agent_id_appends_the_one_hot_index_and_leaves_the_masks_unchanged() -> None:
    shield = most_permissive_table(ISR, 2)
    plain = ShieldedVecEnv("gridworld", shield, num_envs=4, seed=4)
    tagged = ShieldedVecEnv("gridworld", shield, num_envs=4, seed=4, agent_id=True)
    a, _ = plain.reset(seed=4)
    b, _ = tagged.reset(seed=4)
    assert tagged.single_observation_space.shape == (a.shape[1] + 2,)
    assert np.array_equal(b[:, :-2], a) and np.array_equal(b[:, -2:], np.tile(np.eye(2), (4, 1)))
    assert np.array_equal(plain.action_masks(), tagged.action_masks())


def test_enforce_replaces_a_disallowed_action_by_an_allowed_one() -> None:
    default = np.ones((2, NUM_ACTIONS), dtype=bool)
    default[1, 1:] = False  # agent 1 may only stay
    shield = TableShield(ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), default)
    env = ShieldedVecEnv("gridworld", shield, num_envs=4, seed=5, enforce=True)
    env.reset(seed=5)
    before = env.vec_env.positions.copy()
    _, _, _, _, infos = env.step(np.full(8, 4))
    assert infos["shield_overridden"].tolist() == [False, True] * 4
    assert np.array_equal(env.vec_env.positions[:, 1], before[:, 1])


def test_a_shield_for_another_agent_count_is_refused() -> None:
    with pytest.raises(ShieldFileError, match="it is for 2 agents, not 3"):
        ShieldedVecEnv("gridworld", stay_only(ISR, 2), num_envs=4, agents=3)
