"""The ``cegis`` counterexample search of the trainer's environment: one entry point for both
environments' searches (``shieldkit.cegis.gridworld``, ``shieldkit.cegis.overcooked``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from shieldkit.cegis.gridworld import search_gridworld
from shieldkit.cegis.overcooked import SearchCache, search_overcooked
from shieldkit.cegis.overcooked_geometry import near_collision_poses
from shieldkit.cegis.rows import SearchResult
from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBuffer


def search(
    shield: Any,
    env: Any,
    buffer: ReplayBuffer,
    window: int,
    liveness: bool = True,
    permissive: int = 0,
    deadlocks: int = 0,
    pose_configurations: int = 0,
    poses: tuple[np.ndarray, np.ndarray] | None = None,
    cache: SearchCache | None = None,
) -> SearchResult:
    """The counterexample search of the trainer's environment ``env``: ``search_gridworld``
    on a gridworld (every state), ``search_overcooked`` on Overcooked (the replay window).

    Overcooked with ``pose_configurations`` > 0: also that many object configurations of the
    window with the chefs moved to every pose pair of ``poses`` (None: ``near_collision_poses``,
    found once per ``cache``). ``cache`` (Overcooked): reuse the pose pairs, and the searched
    states while the buffer is unchanged.
    """
    if env.env_id == "gridworld":
        return search_gridworld(shield, liveness, permissive, deadlocks)
    if env.env_id == "overcooked":
        if pose_configurations and poses is None:
            poses = near_collision_poses(env) if cache is None else cache.poses(env)
        return search_overcooked(
            shield, env.layout, buffer, window, permissive, pose_configurations, poses, cache
        )
    raise ShieldkitError(f"no counterexample search for environment {env.env_id!r}")
