"""The ``cegis`` search of an Overcooked shield (its states cannot be enumerated).

The states searched are the distinct states of the replay buffer's newest ``window``
transitions; every one of the A^K = 36 joint actions of each is labelled by the environment's
own ``overcooked_unsafe``, and the allowed unsafe ones become rows labelled unsafe. With
``permissive``, over-blocked chef actions become rows labelled safe; with
``pose_configurations``, object configurations of the window with the chefs moved to every
pose pair within collision reach are searched too. Shapes: N states, K = 2 chefs, A actions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from shieldkit.cegis.overcooked_geometry import (
    near_collision_poses,
    overcooked_joint_actions,
    overcooked_unsafe_table,
    posed_configurations,
)
from shieldkit.cegis.rows import CounterexampleRows, SearchResult, overblocked_joint_actions
from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBuffer


def recent_window(buffer: ReplayBuffer, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(env [M], step [M]) of the newest ``window`` transitions held (all B streams, the
    newest ceil(window / B) steps of each, as many as are held)."""
    held = buffer.steps_held
    steps_per_env = min(held, -(-window // buffer.num_envs))
    steps = np.arange(held - steps_per_env, held, dtype=np.int64)
    envs = np.repeat(np.arange(buffer.num_envs, dtype=np.int64), steps.size)
    return envs, np.tile(steps, buffer.num_envs)


def overcooked_overblocked(
    bad: np.ndarray, allowed: np.ndarray, limit: int
) -> tuple[np.ndarray, np.ndarray]:
    """Blocked chef actions the shield could allow without a violation, as safe joint actions.

    ``bad`` bool [N, A, A]: joint action (a_0, a_1) unsafe in state n; ``allowed`` bool
    [N, 2, A]: the shield's H_i. An action a of chef i outside H_i(s) that is unsafe with no
    allowed action of the other chef could join H_i(s) keeping constraint (1) in s (far from the
    other chef every blocked action is such). Each gives the joint action with a for chef i and
    the other chef's first allowed action, which is then safe. Returns (state index [M], joint
    action int64 [M, 2]), at most ``limit``, evenly spaced over all found (state order).
    """
    conflict = np.stack(
        [
            (bad & allowed[:, 1, None, :]).any(axis=2),  # chef 0's a against chef 1's H
            (bad & allowed[:, 0, :, None]).any(axis=1),  # chef 1's b against chef 0's H
        ],
        axis=1,
    )  # [N, 2, A]
    return overblocked_joint_actions(allowed, conflict, limit)


def _allowed_unsafe(
    shield: Any, obs: np.ndarray, bad: np.ndarray, allowed: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(state index [M], joint action index [M]) of every joint action that ``bad`` [N, A^2]
    labels unsafe and the shield allows, in states ``obs`` [N, K, obs_dim]; ``allowed`` [N, K,
    A]: the shield's H_i where already evaluated (only states with some unsafe joint action
    are evaluated otherwise)."""
    from shieldkit.envs.overcooked import NUM_ACTIONS

    joint = overcooked_joint_actions()
    near = np.flatnonzero(bad.any(axis=1))
    if allowed is None:
        allowed = np.zeros((len(obs), joint.shape[1], NUM_ACTIONS), bool)
        if near.size:
            allowed[near] = np.asarray(shield.allowed(obs[near]))
    permitted = np.ones((near.size, len(joint)), bool)
    for agent in range(joint.shape[1]):
        permitted &= allowed[near, agent][:, joint[:, agent]]
    s_near, j_idx = np.nonzero(bad[near] & permitted)
    return near[s_near], j_idx


@dataclass(frozen=True)
class OvercookedSearchStates:
    """What an Overcooked search looks at, before any shield is evaluated: shapes N distinct
    window states, N' posed states."""

    obs: np.ndarray
    """uint8 [N, K, obs_dim]: the distinct (state, obs) of the window, first occurrence order."""

    state: np.ndarray
    """uint8 [N, S]: their global states."""

    bad: np.ndarray
    """bool [N, A^2]: ``overcooked_unsafe_table`` of each."""

    posed_obs: np.ndarray
    """uint8 [N', K, obs_dim]: ``posed_configurations`` of ``obs`` (N' = 0 without)."""

    posed_state: np.ndarray
    """uint8 [N', S]: their global states (chef 0's view)."""

    posed_bad: np.ndarray
    """bool [N', A^2]: their unsafe tables."""


def overcooked_search_states(
    layout: Any,
    buffer: ReplayBuffer,
    window: int,
    pose_configurations: int = 0,
    poses: tuple[np.ndarray, np.ndarray] | None = None,
) -> OvercookedSearchStates:
    """The states of ``search_overcooked`` and their unsafe tables (see there)."""
    envs, steps = recent_window(buffer, window)
    obs, state = buffer.gather_raw(envs, steps, ("obs", "state"))
    # One row per distinct (state, obs), in the order of the first occurrence.
    flat = np.ascontiguousarray(np.concatenate([state, obs.reshape(len(state), -1)], axis=1))
    keys = flat.view(np.dtype((np.void, flat.shape[1]))).reshape(-1)
    _, first = np.unique(keys, return_index=True)
    distinct = np.sort(first)
    state, obs = state[distinct], obs[distinct]
    posed = np.zeros((0, *obs.shape[1:]), np.uint8)
    if pose_configurations:
        if poses is None:
            raise ShieldkitError("a posed search needs the pose pairs (near_collision_poses)")
        posed = posed_configurations(layout, obs, pose_configurations, poses)
    posed_state = np.ascontiguousarray(posed[:, 0])  # the global state: chef 0's view
    return OvercookedSearchStates(
        obs=obs,
        state=state,
        bad=overcooked_unsafe_table(layout, state),
        posed_obs=posed,
        posed_state=posed_state,
        posed_bad=overcooked_unsafe_table(layout, posed_state),
    )


class SearchCache:
    """What repeated Overcooked searches of one run can share (derived data, never
    checkpointed): the near-collision pose pairs, found once, and the last
    ``OvercookedSearchStates`` with the buffer progress it was computed at (the certify and
    final rounds search again without an environment step between, so only the shield has
    changed)."""

    def __init__(self) -> None:
        self._key: tuple[int, int, int, int] | None = None
        self._states: OvercookedSearchStates | None = None
        self._poses: tuple[np.ndarray, np.ndarray] | None = None

    def poses(self, env: Any) -> tuple[np.ndarray, np.ndarray]:
        """``near_collision_poses(env)``, computed on the first call."""
        if self._poses is None:
            self._poses = near_collision_poses(env)
        return self._poses

    def states(
        self,
        layout: Any,
        buffer: ReplayBuffer,
        window: int,
        pose_configurations: int,
        poses: tuple[np.ndarray, np.ndarray] | None,
    ) -> OvercookedSearchStates:
        """``overcooked_search_states``, recomputed only when the buffer or the settings
        changed since the last call."""
        key = (id(buffer), buffer.steps_added, window, pose_configurations)
        if self._states is None or key != self._key:
            self._states = overcooked_search_states(
                layout, buffer, window, pose_configurations, poses
            )
            self._key = key
        return self._states


def search_overcooked(
    shield: Any,
    layout: Any,
    buffer: ReplayBuffer,
    window: int,
    permissive: int = 0,
    pose_configurations: int = 0,
    poses: tuple[np.ndarray, np.ndarray] | None = None,
    cache: SearchCache | None = None,
) -> SearchResult:
    """Counterexamples of an Overcooked shield on the states of the replay buffer's newest
    ``window`` transitions: every allowed joint action of every distinct state, labelled with
    ``overcooked_unsafe``; the unsafe ones become rows (labelled unsafe). With ``permissive``
    > 0, also up to that many blocked actions that could be allowed without a violation
    (``overcooked_overblocked``, over every distinct state of the window), labelled safe.
    With ``pose_configurations`` > 0, also that many object configurations of the window's
    states with the chefs moved to every pose pair of ``poses`` (``posed_configurations``;
    required then, e.g. ``near_collision_poses``), searched for allowed unsafe joint actions
    alone and counted with the window's states. ``cache``: reuse the states of the last
    search while the buffer has not changed."""
    from shieldkit.envs.overcooked import NUM_ACTIONS

    start = time.perf_counter()
    meta = shield.meta
    k = meta.agents
    if buffer.steps_held == 0:
        return SearchResult(
            CounterexampleRows.empty(k, meta.obs_dim, meta.state_dim), 0, 0, 0, 0, 0, 0.0
        )
    if cache is None:
        found = overcooked_search_states(layout, buffer, window, pose_configurations, poses)
    else:
        found = cache.states(layout, buffer, window, pose_configurations, poses)
    joint = overcooked_joint_actions()  # [A^2, 2]
    obs, state, bad = found.obs, found.state, found.bad
    n = len(state)
    # Only states where some joint action is unsafe (the chefs close enough to collide) can
    # hold a counterexample; the others are evaluated only for over-blocked actions.
    near = np.flatnonzero(bad.any(axis=1))
    evaluate = np.arange(n) if permissive else near
    allowed = np.zeros((n, k, NUM_ACTIONS), bool)
    if evaluate.size:
        allowed[evaluate] = np.asarray(shield.allowed(obs[evaluate]))
    s_idx, j_idx = _allowed_unsafe(shield, obs, bad, allowed)
    parts = [
        CounterexampleRows(
            obs=obs[s_idx],
            state=state[s_idx],
            joint_actions=joint[j_idx].astype(np.uint8),
            unsafe=np.ones(s_idx.size, bool),
        )
    ]
    searched, violating, unsafe_rows = int(evaluate.size), int(np.unique(s_idx).size), s_idx.size
    if len(found.posed_obs):
        p_obs, p_state, p_bad = found.posed_obs, found.posed_state, found.posed_bad
        p_idx, pj_idx = _allowed_unsafe(shield, p_obs, p_bad)
        parts.append(
            CounterexampleRows(
                obs=p_obs[p_idx],
                state=p_state[p_idx],
                joint_actions=joint[pj_idx].astype(np.uint8),
                unsafe=np.ones(p_idx.size, bool),
            )
        )
        searched += int(p_bad.any(axis=1).sum())
        violating += int(np.unique(p_idx).size)
        unsafe_rows += p_idx.size
    overblocked = 0
    if permissive:
        if k != 2:
            raise ShieldkitError("Overcooked counterexamples need exactly 2 chefs")
        o_idx, o_joint = overcooked_overblocked(
            bad.reshape(-1, NUM_ACTIONS, NUM_ACTIONS), allowed, permissive
        )
        parts.append(
            CounterexampleRows(
                obs=obs[o_idx],
                state=state[o_idx],
                joint_actions=o_joint.astype(np.uint8),
                unsafe=np.zeros(o_idx.size, bool),
            )
        )
        overblocked = int(o_idx.size)
    return SearchResult(
        rows=CounterexampleRows.concat(parts),
        states_searched=searched,
        violating_states=violating,
        unsafe_rows=int(unsafe_rows),
        deadlocked_states=0,
        progress_rows=0,
        seconds=time.perf_counter() - start,
        overblocked_rows=overblocked,
    )
