"""``shieldkit.cegis.overcooked_geometry``: chef positions, near-collision poses, posed kitchens."""

from __future__ import annotations

import numpy as np

from shieldkit.cegis.overcooked_geometry import overcooked_positions
from tests.core.cegis_fixtures import random_kitchens


def test_overcooked_positions_are_decoded_from_the_global_state() -> None:
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=8, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        env.step(rng.integers(0, env.num_actions, (8, 2)))
        decoded = overcooked_positions(env.layout, env.state())
        assert np.array_equal(decoded, env.get_states().positions)


def test_near_collision_poses_are_the_reachable_pose_pairs_where_some_joint_action_collides() -> (
    None
):
    from shieldkit.cegis.overcooked_geometry import near_collision_poses, overcooked_joint_actions
    from shieldkit.envs import make
    from shieldkit.envs.overcooked import overcooked_unsafe, reachable_poses

    env = make("overcooked", layout="cramped_room", num_envs=2, seed=0)
    positions, orientations = near_collision_poses(env)
    all_pos, all_ori = reachable_poses(env.layout, env.config)
    joint = overcooked_joint_actions()
    reach = {(tuple(p.ravel()), tuple(o)) for p, o in zip(all_pos, all_ori)}
    expected = {
        key
        for key in reach
        if overcooked_unsafe(
            env.layout, np.repeat(np.array(key[0]).reshape(1, 2, 2), 36, 0), None, joint
        ).any()
    }
    got = {(tuple(p.ravel()), tuple(o)) for p, o in zip(positions, orientations)}
    assert got == expected and 0 < len(got) < len(reach)


def test_posed_configurations_move_the_chefs_of_distinct_kitchens_and_keep_everything_else() -> (
    None
):
    import dataclasses

    from shieldkit.cegis.overcooked_geometry import near_collision_poses, posed_configurations

    env = random_kitchens("cramped_room", 6, 60, 3)
    poses = near_collision_poses(env)
    p = len(poses[0])
    states = env.get_states()
    obs = env.encode(states[[0, 1, 1, 2, 3, 4, 5]])  # kitchen 1 twice: one configuration
    out = posed_configurations(env.layout, obs, 3, poses)
    assert out.shape == (3 * p, 2, env.obs_dim)
    for c, kitchen in enumerate((0, 2, 5)):  # evenly spaced over the 6 distinct, ends included
        moved = dataclasses.replace(
            states[[kitchen] * p], positions=poses[0], orientations=poses[1]
        )
        assert np.array_equal(out[c * p : (c + 1) * p], env.encode(moved))
    assert len(posed_configurations(env.layout, obs, 50, poses)) == 6 * p  # all, no more
    assert len(posed_configurations(env.layout, obs, 0, poses)) == 0
