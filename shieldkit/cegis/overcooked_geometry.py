"""Overcooked collision geometry for the ``cegis`` search: where the chefs are, which joint
actions collide, and the chef poses and object configurations worth searching.

Collisions depend on the chefs' positions alone, so a state's unsafe joint actions follow from
its two chef positions; only the reachable pose pairs in which some joint action collides can
hold a counterexample. Shapes: M states, P pose pairs, A actions (A^2 joint actions), S state
features.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def overcooked_positions(layout: Any, state: np.ndarray) -> np.ndarray:
    """Chef positions int64 [M, 2, 2] (x, y) decoded from Overcooked global states [M, S].

    The global state is player 0's lossless encoding, a (W, H, 26) array flattened with cells
    ``x * H + y``: plane 0 marks player 0's cell, plane 1 player 1's.
    """
    from shieldkit.envs.overcooked import NUM_PLANES

    m = state.shape[0]
    planes = np.asarray(state).reshape(m, layout.width * layout.height, NUM_PLANES)
    cells = np.stack([planes[:, :, 0].argmax(axis=1), planes[:, :, 1].argmax(axis=1)], axis=1)
    x, y = np.divmod(cells.astype(np.int64), layout.height)
    return np.stack([x, y], axis=-1)


def overcooked_joint_actions() -> np.ndarray:
    """Every joint action of the two chefs, int64 [A^2, 2], chef 0's action major."""
    from shieldkit.envs.spec import env_spec

    return env_spec("overcooked").joint_actions(2)


def _colliding_joint_actions(layout: Any, positions: np.ndarray) -> np.ndarray:
    """bool [M, A^2]: which joint actions (``overcooked_joint_actions`` order) collide with
    the chefs at ``positions`` int [M, 2, 2]."""
    from shieldkit.envs.overcooked import overcooked_unsafe

    joint = overcooked_joint_actions()
    m, j = len(positions), len(joint)
    out: np.ndarray = overcooked_unsafe(
        layout,
        np.broadcast_to(positions[:, None], (m, j, 2, 2)),
        None,
        np.broadcast_to(joint[None], (m, j, 2)),
    )
    return out


def overcooked_unsafe_table(layout: Any, state: np.ndarray) -> np.ndarray:
    """Which joint actions collide in each global state [M, S]: bool [M, A^2], in the order of
    ``overcooked_joint_actions`` (collisions depend on the chefs' positions alone)."""
    return _colliding_joint_actions(layout, overcooked_positions(layout, state))


def near_collision_poses(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """The reachable pose pairs of ``env``'s kitchen (``envs.overcooked.reachable_poses``) in
    which some joint action collides: ``(positions int64 [P, 2, 2], orientations int64
    [P, 2])``. Only these can hold a counterexample."""
    from shieldkit.envs.overcooked import reachable_poses

    positions, orientations = reachable_poses(env.layout, env.config)
    near = _colliding_joint_actions(env.layout, positions).any(axis=1)
    return positions[near], orientations[near]


def posed_configurations(
    layout: Any, obs: np.ndarray, count: int, poses: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """Observations uint8 [C * P, K, obs_dim] of ``count`` object configurations of the
    kitchens ``obs`` [N, K, obs_dim] (what the chefs hold, pots, counters, urgency: the states
    with the chefs taken out), each with the chefs moved to every pose pair of ``poses``
    (positions [P, 2, 2], orientations [P, 2]); configuration major.

    The configurations are the distinct ones of ``obs`` in the order of their first
    occurrence, ``count`` of them evenly spaced from the first to the last (all when there are
    no more): over a replay window (``recent_window``'s order, stream by stream) they come
    from every environment stream."""
    from shieldkit.envs.overcooked import repose_obs

    positions, orientations = poses
    n, p = len(obs), len(positions)
    if n == 0 or p == 0 or count == 0:
        return np.zeros((0, *obs.shape[1:]), np.uint8)
    # Every kitchen with the chefs on one fixed pose: equal bytes, equal configuration.
    fixed = repose_obs(
        layout, obs, np.repeat(positions[:1], n, 0), np.repeat(orientations[:1], n, 0)
    )
    flat = np.ascontiguousarray(fixed[:, 0])
    _, first = np.unique(flat.view(np.dtype((np.void, flat.shape[1]))), return_index=True)
    distinct = np.sort(first)
    pick = distinct[
        np.unique(np.linspace(0, len(distinct) - 1, min(count, len(distinct))).round()).astype(
            np.int64
        )
    ]
    c = len(pick)
    return repose_obs(
        layout,
        np.repeat(obs[pick], p, axis=0),
        np.tile(positions, (c, 1, 1)),
        np.tile(orientations, (c, 1)),
    )
