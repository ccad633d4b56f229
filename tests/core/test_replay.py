"""The replay buffer: compact storage, sequences of one environment, ring, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBuffer
from tests.strategies import SEEDS

B, K, OBS, S = 3, 2, 5, 4


def step_arrays(t: int) -> tuple[np.ndarray, ...]:
    """One step where every field encodes (env, t), so samples can be traced back."""
    env = np.arange(B)
    obs = np.zeros((B, K, OBS), np.uint8)
    obs[:, :, 0] = env[:, None]
    obs[:, :, 1] = t % 256
    obs[:, :, 2] = t // 256
    state = np.zeros((B, S), np.uint8)
    state[:, 0] = env
    state[:, 1] = t % 256
    joint = np.stack([env, (env + t) % 5], axis=1)
    unsafe = (env + t) % 7 == 0
    done = (env + t) % 11 == 0
    return obs, state, joint, unsafe, done


def filled(steps: int, capacity: int = 3000) -> ReplayBuffer:
    buffer = ReplayBuffer(capacity, B, K, OBS, S)
    for t in range(steps):
        buffer.add(*step_arrays(t))
    return buffer


def decode_time(obs: torch.Tensor) -> np.ndarray:
    """The step index written into ``obs`` by step_arrays: [N, K, OBS] -> [N]."""
    o = obs.numpy().astype(np.int64)
    return o[:, 0, 1] + 256 * o[:, 0, 2]


def test_buffer_counts_transitions_of_all_environments() -> None:
    buffer = filled(10)
    assert len(buffer) == 10 * B
    assert buffer.steps_held == 10


def test_sample_has_the_documented_shapes_and_dtypes() -> None:
    batch = filled(50).sample(4, 10, np.random.default_rng(0))
    assert batch.obs.shape == (40, K, OBS) and batch.obs.dtype == torch.float32
    assert batch.state.shape == (40, S) and batch.state.dtype == torch.float32
    assert batch.joint_actions.shape == (40, K) and batch.joint_actions.dtype == torch.int64
    assert batch.unsafe.shape == (40,) and batch.unsafe.dtype == torch.bool
    assert len(batch) == 40


@given(SEEDS, st.integers(min_value=1, max_value=12), st.integers(min_value=1, max_value=80))
def test_each_sequence_is_consecutive_steps_of_one_environment(
    seed: int, length: int, steps: int
) -> None:
    buffer = filled(steps)
    batch = buffer.sample(5, length, np.random.default_rng(seed))
    used = min(length, steps)
    times = decode_time(batch.obs).reshape(5, used)
    envs = batch.obs[:, 0, 0].numpy().reshape(5, used)
    assert (envs == envs[:, :1]).all()
    assert (np.diff(times, axis=1) == 1).all()
    # Every other field comes from the same (env, t) as the observation.
    env_t = list(zip(envs.reshape(-1).astype(int), times.reshape(-1)))
    for n, (env, t) in enumerate(env_t):
        _, state, joint, unsafe, _ = step_arrays(int(t))
        assert batch.state[n].tolist() == state[env].tolist()
        assert batch.joint_actions[n].tolist() == joint[env].tolist()
        assert bool(batch.unsafe[n]) == bool(unsafe[env])


def test_full_buffer_keeps_the_newest_transitions_and_never_wraps_a_sequence() -> None:
    buffer = filled(500, capacity=3 * 64)  # 64 steps per environment
    assert len(buffer) == 3 * 64
    batch = buffer.sample(200, 10, np.random.default_rng(0))
    times = decode_time(batch.obs).reshape(200, 10)
    assert times.min() >= 500 - 64 and times.max() == 499
    assert (np.diff(times, axis=1) == 1).all()


def test_storage_grows_lazily_and_is_uint8() -> None:
    buffer = ReplayBuffer(2_000_000, 8, 2, 1040 // 2, 520)
    assert buffer.nbytes == 0
    obs = np.zeros((8, 2, 520), np.uint8)
    buffer.add(obs, np.zeros((8, 520), np.uint8), np.zeros((8, 2)), np.zeros(8), np.zeros(8))
    per_transition = 2 * 520 + 520 + 2 + 2
    assert buffer.nbytes <= 4096 * 8 * per_transition  # one block, not 2e6 transitions
    # 2e6 Overcooked transitions (obs 2 x 520 and state 520 bytes) fit in a few GB.
    assert 2_000_000 * per_transition < 3.2e9


def test_state_dict_round_trip_gives_the_same_samples() -> None:
    buffer = filled(300, capacity=3 * 128)  # wrapped ring
    restored = ReplayBuffer(3 * 128, B, K, OBS, S)
    restored.load_state_dict(buffer.state_dict())
    assert len(restored) == len(buffer)
    a = buffer.sample(8, 10, np.random.default_rng(7))
    b = restored.sample(8, 10, np.random.default_rng(7))
    for name in ("obs", "state", "joint_actions", "unsafe"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    # Both continue identically.
    for t in range(300, 340):
        buffer.add(*step_arrays(t))
        restored.add(*step_arrays(t))
    a = buffer.sample(8, 10, np.random.default_rng(8))
    b = restored.sample(8, 10, np.random.default_rng(8))
    assert torch.equal(a.obs, b.obs)


def test_state_dict_of_an_empty_buffer_round_trips() -> None:
    restored = ReplayBuffer(100, B, K, OBS, S)
    restored.load_state_dict(ReplayBuffer(100, B, K, OBS, S).state_dict())
    assert len(restored) == 0


def test_load_state_dict_rejects_a_buffer_of_other_sizes() -> None:
    state = filled(5).state_dict()
    with pytest.raises(ShieldkitError, match="sizes"):
        ReplayBuffer(3000, B, K, OBS + 1, S).load_state_dict(state)
    del state["done"]
    with pytest.raises(ShieldkitError, match="lacks"):
        ReplayBuffer(3000, B, K, OBS, S).load_state_dict(state)


def test_sampling_an_empty_buffer_is_an_error() -> None:
    with pytest.raises(ShieldkitError, match="empty"):
        ReplayBuffer(10, 1, 1, 1, 1).sample(1, 1, np.random.default_rng(0))


def test_add_rejects_wrong_shapes_and_values_that_uint8_cannot_hold() -> None:
    buffer = ReplayBuffer(100, B, K, OBS, S)
    obs, state, joint, unsafe, done = step_arrays(0)
    with pytest.raises(ShieldkitError, match="shape"):
        buffer.add(obs[:, :1], state, joint, unsafe, done)
    with pytest.raises(ShieldkitError, match="0, 255"):
        buffer.add(obs.astype(np.int64) + 300, state, joint, unsafe, done)
    with pytest.raises(ShieldkitError, match="0, 255"):
        buffer.add(obs.astype(np.float32) + 0.5, state, joint, unsafe, done)
    assert len(buffer) == 0


def test_buffer_rejects_capacity_below_the_number_of_environments() -> None:
    with pytest.raises(ShieldkitError, match="capacity"):
        ReplayBuffer(2, 3, 1, 1, 1)


def test_unsafe_fraction_places_sequences_around_unsafe_transitions() -> None:
    buffer = filled(200)
    rng = np.random.default_rng(0)
    batch = buffer.sample(20, 4, rng, unsafe_fraction=0.5)
    per_sequence = batch.unsafe.numpy().reshape(20, 4)
    assert per_sequence[:10].any(axis=1).all()
    envs, steps = buffer.unsafe_steps()
    assert len(envs) == sum(int(step_arrays(t)[3].sum()) for t in range(200))
    for env, t in zip(envs, steps):
        assert step_arrays(int(t))[3][env]


def test_unsafe_steps_follow_the_ring_when_the_buffer_is_full() -> None:
    buffer = filled(500, capacity=3 * 64)
    envs, steps = buffer.unsafe_steps()
    for env, t in zip(envs, steps):
        assert step_arrays(int(500 - 64 + t))[3][env]
    batch = buffer.sample(30, 1, np.random.default_rng(1), unsafe_fraction=1.0)
    assert batch.unsafe.all()


def scanned_unsafe(buffer: ReplayBuffer) -> set[tuple[int, int]]:
    """The held unsafe (env, step) pairs, read from the stored transitions themselves."""
    held = buffer.steps_held
    envs, steps = np.repeat(np.arange(B), held), np.tile(np.arange(held), B)
    unsafe = buffer.gather(envs, steps).unsafe.numpy()
    return {(int(e), int(t)) for e, t, u in zip(envs, steps, unsafe) if u}


def test_unsafe_steps_see_every_added_step_and_a_loaded_state_and_cannot_be_modified() -> None:
    buffer = ReplayBuffer(3 * 64, B, K, OBS, S)
    for t in range(200):
        buffer.add(*step_arrays(t))
        if t % 23 == 0 or t > 190:
            envs, steps = buffer.unsafe_steps()
            assert set(zip(envs.tolist(), steps.tolist())) == scanned_unsafe(buffer)
    other = ReplayBuffer(3 * 64, B, K, OBS, S)
    for t in range(200):  # as many steps, other contents: the cache must not match on size
        other.add(*step_arrays(t + 1))
    buffer.load_state_dict(other.state_dict())
    envs, steps = buffer.unsafe_steps()
    assert set(zip(envs.tolist(), steps.tolist())) == scanned_unsafe(buffer)
    with pytest.raises(ValueError, match="read-only"):
        envs[0] = 1


def test_gather_returns_the_transitions_at_the_given_environment_and_step() -> None:
    buffer = filled(500, capacity=3 * 64)
    envs, steps = np.array([0, 2, 1]), np.array([0, 63, 17])
    batch = buffer.gather(envs, steps)
    for n, (env, t) in enumerate(zip(envs, steps)):
        obs, state, joint, unsafe, _ = step_arrays(500 - 64 + int(t))
        assert torch.equal(batch.obs[n], torch.from_numpy(obs[env].astype(np.float32)))
        assert torch.equal(batch.state[n], torch.from_numpy(state[env].astype(np.float32)))
        assert torch.equal(batch.joint_actions[n], torch.from_numpy(joint[env].astype(np.int64)))
        assert bool(batch.unsafe[n]) == bool(unsafe[env])


def test_gather_rejects_indices_outside_the_held_steps() -> None:
    buffer = filled(10)
    with pytest.raises(ShieldkitError, match="held range"):
        buffer.gather(np.array([0]), np.array([10]))
    with pytest.raises(ShieldkitError, match="one shape"):
        buffer.gather(np.array([0, 1]), np.array([0]))


def test_unsafe_weights_draw_only_unsafe_transitions_of_positive_weight() -> None:
    buffer = filled(300)
    envs, steps = buffer.unsafe_steps()
    weights = np.zeros(envs.size)
    weights[3] = 1.0
    batch = buffer.sample(12, 1, np.random.default_rng(2), 1.0, weights)
    expected = buffer.gather(envs[3:4], steps[3:4])
    assert torch.equal(batch.obs, expected.obs.expand(12, -1, -1))


def test_unsafe_weights_of_the_wrong_size_or_all_zero_are_an_error() -> None:
    buffer = filled(300)
    size = buffer.unsafe_steps()[0].size
    rng = np.random.default_rng(0)
    for weights in (np.ones(size + 1), np.zeros(size), np.full(size, np.nan), -np.ones(size)):
        with pytest.raises(ShieldkitError, match="unsafe_weights"):
            buffer.sample(4, 2, rng, 0.5, weights)
