"""``shieldkit.cegis.overcooked``: the search of an Overcooked shield on its replay window."""

from __future__ import annotations

import numpy as np
import pytest

from shieldkit.cegis.overcooked import recent_window, search_overcooked
from shieldkit.cegis.overcooked_geometry import overcooked_positions
from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBuffer
from tests.core.cegis_fixtures import AllowAll, all_joint_actions, random_kitchens


def test_an_overcooked_round_labels_every_allowed_joint_action_of_the_recent_states() -> None:
    from shieldkit.envs import make
    from shieldkit.envs.overcooked import overcooked_unsafe

    env = make("overcooked", layout="cramped_room", num_envs=4, seed=1)
    buffer = ReplayBuffer(4_000, 4, 2, env.obs_dim, env.state_dim)
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=1)
    positions = []
    for _ in range(60):
        actions = rng.integers(0, env.num_actions, (4, 2))
        positions.append(env.get_states().positions)
        state = env.state()
        obs_next, _, _, _, info = env.step(actions)
        buffer.add(obs, state, actions, info["unsafe"], np.zeros(4, bool))
        obs = np.array(obs_next, copy=True)
    found = search_overcooked(AllowAll(env), env.layout, buffer, window=40)
    # The newest 10 steps of each of the 4 kitchens, every one of the 36 joint actions.
    envs, steps = recent_window(buffer, 40)
    assert envs.size == 40 and steps.min() == 50
    recent = np.stack(positions)[steps, envs]  # [40, 2, 2]
    joints = all_joint_actions(2, env.num_actions)
    expected = set()
    for p in recent:
        for a in joints[overcooked_unsafe(env.layout, np.repeat(p[None], 36, 0), None, joints)]:
            expected.add((tuple(p.ravel()), tuple(a)))
    got_pos = overcooked_positions(env.layout, found.rows.state)
    got = {
        (tuple(p.ravel()), tuple(int(x) for x in a))
        for p, a in zip(got_pos, found.rows.joint_actions)
    }
    assert got == expected and found.rows.unsafe.all()


def test_overcooked_overblocked_rows_are_the_blocked_actions_safe_with_every_partner_action() -> (
    None
):
    from shieldkit.cegis.overcooked import overcooked_overblocked

    rng = np.random.default_rng(7)
    n, a = 40, 6
    bad = rng.random((n, a, a)) < 0.15
    allowed = rng.random((n, 2, a)) < 0.5
    allowed[:, :, 0] = True
    index, joint = overcooked_overblocked(bad, allowed, limit=10**9)
    expected = set()
    for s_ in range(n):
        for i in range(2):
            for act in range(a):
                if allowed[s_, i, act]:
                    continue
                partner = np.flatnonzero(allowed[s_, 1 - i])
                pairs = [(act, b) if i == 0 else (b, act) for b in partner]
                if not any(bad[s_, x, y] for x, y in pairs):
                    expected.add((s_, i, act))
    got = set()
    for s_, (x, y) in zip(index, joint):
        i = 0 if not allowed[s_, 0, x] else 1
        got.add((int(s_), i, int(x if i == 0 else y)))
        assert not bad[s_, x, y]  # every row is a safe joint action
    assert got == expected
    few, _ = overcooked_overblocked(bad, allowed, limit=5)
    assert few.size == 5


def test_an_overcooked_search_with_permissive_rows_adds_safe_rows_and_keeps_the_unsafe_ones() -> (
    None
):
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=4, seed=1)
    buffer = ReplayBuffer(4_000, 4, 2, env.obs_dim, env.state_dim)
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=1)
    for _ in range(60):
        actions = rng.integers(0, env.num_actions, (4, 2))
        state = env.state()
        obs_next, _, _, _, info = env.step(actions)
        buffer.add(obs, state, actions, info["unsafe"], np.zeros(4, bool))
        obs = np.array(obs_next, copy=True)

    class _AllowStay:
        meta = AllowAll(env).meta

        def allowed(self, o: np.ndarray) -> np.ndarray:
            out = np.zeros((len(o), 2, env.num_actions), bool)
            out[..., 4] = True  # stay only: every other action is blocked
            return out

    plain = search_overcooked(_AllowStay(), env.layout, buffer, window=40)
    more = search_overcooked(_AllowStay(), env.layout, buffer, window=40, permissive=50)
    assert more.unsafe_rows == plain.unsafe_rows
    assert 0 < more.overblocked_rows <= 50
    assert int((~more.rows.unsafe).sum()) == more.overblocked_rows


def test_a_posed_search_finds_collisions_where_no_chef_has_been() -> None:
    from shieldkit.cegis.overcooked_geometry import near_collision_poses
    from shieldkit.cegis.search import search
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=4, seed=1)
    buffer = ReplayBuffer(4_000, 4, 2, env.obs_dim, env.state_dim)
    obs, _ = env.reset(seed=1)
    for _ in range(30):  # every chef stays: the window holds the start poses alone
        actions = np.full((4, 2), 4)
        state = env.state()
        obs_next, _, _, _, info = env.step(actions)
        buffer.add(obs, state, actions, info["unsafe"], np.zeros(4, bool))
        obs = np.array(obs_next, copy=True)
    shield = AllowAll(env)
    window = search(shield, env, buffer, 40)
    posed = search(shield, env, buffer, 40, pose_configurations=1)
    poses = near_collision_poses(env)
    assert posed.unsafe_rows > window.unsafe_rows
    again = search(shield, env, buffer, 40, pose_configurations=1, poses=poses)
    assert again.unsafe_rows == posed.unsafe_rows
    assert np.array_equal(again.rows.obs, posed.rows.obs)
    got = {tuple(p.ravel()) for p in overcooked_positions(env.layout, posed.rows.state)}
    assert got == {tuple(p.ravel()) for p in poses[0]}  # every near pose, allow-all
    assert posed.rows.unsafe.all()
    assert np.array_equal(posed.rows.state, posed.rows.obs[:, 0])


def test_a_posed_search_without_pose_pairs_is_refused() -> None:
    env = random_kitchens("cramped_room", 2, 1, 0)
    buffer = ReplayBuffer(100, 2, 2, env.obs_dim, env.state_dim)
    buffer.add(
        env.encode(env.get_states()),
        env.state(),
        np.zeros((2, 2), int),
        np.zeros(2, bool),
        np.zeros(2, bool),
    )
    with pytest.raises(ShieldkitError, match="pose pairs"):
        search_overcooked(AllowAll(env), env.layout, buffer, 10, pose_configurations=1)


def test_a_search_cache_reuses_the_states_until_the_buffer_changes_and_finds_the_same() -> None:
    from shieldkit.cegis.overcooked import SearchCache
    from shieldkit.cegis.overcooked_geometry import near_collision_poses
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=4, seed=2)
    buffer = ReplayBuffer(4_000, 4, 2, env.obs_dim, env.state_dim)
    rng = np.random.default_rng(2)

    def steps(n: int) -> None:
        for _ in range(n):
            actions = rng.integers(0, env.num_actions, (4, 2))
            obs, state = env.encode(env.get_states()), env.state()
            _, _, _, _, info = env.step(actions)
            buffer.add(obs, state, actions, info["unsafe"], np.zeros(4, bool))

    steps(30)
    poses, cache, shield = near_collision_poses(env), SearchCache(), AllowAll(env)
    first = cache.states(env.layout, buffer, 80, 2, poses)
    assert cache.states(env.layout, buffer, 80, 2, poses) is first
    cached = search_overcooked(shield, env.layout, buffer, 80, 10, 2, poses, cache)
    plain = search_overcooked(shield, env.layout, buffer, 80, 10, 2, poses)
    assert cached.unsafe_rows == plain.unsafe_rows > 0
    assert np.array_equal(cached.rows.obs, plain.rows.obs)
    steps(1)
    assert cache.states(env.layout, buffer, 80, 2, poses) is not first
    assert cache.states(env.layout, buffer, 40, 2, poses) is not first
