"""The ``cegis`` search of a gridworld shield: every state of its layout.

Each allowed unsafe joint action (the verifier's exhaustive pass) is a row labelled unsafe: for
K = 2 every one; for K >= 3 every allowed unsafe agent pair (i, j, a_i, a_j) with the other
agents completed by their first allowed action, whose target goes to the colliding agents alone.
Deadlocked states (property (3)) give one progress joint action each, labelled safe; with
``permissive``, blocked actions that could be allowed without a violation give safe rows too.
Shapes: M rows, N states, K agents, A actions.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from shieldkit.cegis.rows import CounterexampleRows, SearchResult, overblocked_joint_actions
from shieldkit.errors import ShieldkitError
from shieldkit.replay import ReplayBatch


def gridworld_allowed_unsafe(ev: Any) -> tuple[np.ndarray, np.ndarray]:
    """Every allowed unsafe joint action of an evaluated gridworld shield.

    ``ev``: a ``shieldkit.verify.exhaustive.ShieldEvaluation``. Returns (state index [M],
    joint action int64 [M, K]): for K = 2 each allowed unsafe joint action once; for K >= 3
    each allowed unsafe pair (i < j, a_i, a_j) with the other agents' first allowed action
    (duplicates possible). Every returned joint action is unsafe by the environment's
    ``unsafe`` (checked).
    """
    from shieldkit.envs.gridworld import unsafe
    from shieldkit.verify.evaluation import pair_violations

    pairs = pair_violations(ev.layout, ev.states, ev.allowed, ev.freeze_on_goal)
    n, i, j, a_i, a_j = np.nonzero(pairs)
    joint = ev.allowed.argmax(axis=-1).astype(np.int64)[n]
    rows = np.arange(n.size)
    joint[rows, i] = a_i
    joint[rows, j] = a_j
    if n.size:
        check = unsafe(ev.layout, ev.states[n], joint, ev.freeze_on_goal)
        if not check.unsafe.all():
            raise AssertionError("pair_violations and unsafe() disagree")
    return n.astype(np.int64), joint


def gridworld_overblocked(ev: Any, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Blocked actions the shield could allow without a violation, as safe joint actions.

    An action a of agent i that is outside H_i(s) but unsafe with no allowed action of any
    other agent (by the pair tables) could be added to H_i(s) keeping constraint (1) in s: the
    shield is not locally maximal there. Each such (s, i, a) gives the joint action with a for
    agent i and the other agents' first allowed action (kept only if safe, which for K = 2 it
    always is). Returns (state index [M], joint action int64 [M, K]), at most ``limit`` of
    them, evenly spaced over all found (state order), so that the choice is deterministic.
    """
    from shieldkit.envs.gridworld import pair_unsafe_tables, unsafe

    same, swap = pair_unsafe_tables(ev.layout, ev.states, ev.freeze_on_goal)
    bad = same | swap  # [N, K, K, A, A]
    allowed = ev.allowed  # [N, K, A]
    conflict = (bad & allowed[:, None, :, None, :]).any(axis=(2, 4))  # [N, K(i), A(a_i)]
    n, joint = overblocked_joint_actions(allowed, conflict, limit)
    if n.size:
        ok = ~unsafe(ev.layout, ev.states[n], joint, ev.freeze_on_goal).unsafe
        n, joint = n[ok], joint[ok]
    return n.astype(np.int64), joint


def _gridworld_rows(
    ev: Any, index: np.ndarray, joint: np.ndarray, unsafe: bool
) -> CounterexampleRows:
    """Rows of states ``ev.states[index]`` with joint actions ``joint`` [M, K], one label.

    Unsafe rows target the agents in a collision (``colliding_agents``): with K >= 3 the
    others only complete the joint action with their first allowed action, and when one of
    them were the min of the F_i the unsafe target would lower a decision that did not
    collide (at ISR K = 3 that blocked every agent but one action everywhere). Safe rows
    target every agent: each must allow its action.
    """
    from shieldkit.envs.gridworld import colliding_agents, encode_obs

    k = ev.agents
    states = ev.states[index].reshape(-1, k, 2)
    joint = joint.reshape(-1, k)
    obs = encode_obs(ev.layout, states)
    targets = np.ones(joint.shape, bool)
    if unsafe and index.size:
        targets = colliding_agents(ev.layout, states, joint, ev.freeze_on_goal)
    return CounterexampleRows(
        obs=obs,
        # The gridworld's global state is the shared observation (GridworldVecEnv.state()).
        state=obs[:, 0].copy(),
        joint_actions=joint.astype(np.uint8),
        unsafe=np.full(index.size, unsafe),
        target_agents=targets,
    )


def gridworld_replay_targets(layout: Any, freeze_on_goal: bool) -> Any:
    """``StoreSampler.replay_targets`` on a gridworld: the unsafe transitions of the replay
    buffer target their colliding agents (``colliding_agents``), as the store's unsafe rows
    do, and the safe ones every agent. The positions are decoded from
    the first agent's observation, which is lossless (``encode_obs``)."""
    from shieldkit.envs.gridworld import colliding_agents, decode_positions

    def targets(batch: ReplayBatch) -> torch.Tensor:
        out = np.ones(tuple(batch.joint_actions.shape), bool)
        rows = np.flatnonzero(batch.unsafe.numpy())
        if rows.size:
            obs = batch.obs[rows, 0].numpy().astype(np.uint8)
            joint = batch.joint_actions[rows].numpy()
            pos = decode_positions(layout, obs)
            out[rows] = colliding_agents(layout, pos, joint, freeze_on_goal)
        return torch.from_numpy(out)

    return targets


def search_gridworld(
    shield: Any, liveness: bool = True, permissive: int = 0, deadlocks: int = 0
) -> SearchResult:
    """Counterexamples of a gridworld shield on every state of its layout.

    Allowed unsafe joint actions (``gridworld_allowed_unsafe``), labelled unsafe; with
    ``liveness``, one progress joint action per deadlocked state (``shieldkit.verify.liveness``),
    labelled safe (with ``deadlocks`` > 0, of at most that many deadlocked states, those
    nearest the goal over every safe joint action first: the live region grows outwards from
    the goal, so those are the ones that can join it next); with ``permissive`` > 0, up to that
    many blocked actions that could be allowed without a violation (``gridworld_overblocked``),
    labelled safe. The rows' observations are the environment's encoding of the positions and
    the state is the shared observation, as ``GridworldVecEnv`` gives them.
    """
    from shieldkit.verify.evaluation import evaluate_shield

    start = time.perf_counter()
    meta = shield.meta
    ev = evaluate_shield(shield)
    if meta.state_dim != meta.obs_dim:
        raise ShieldkitError("gridworld counterexamples need state_dim == obs_dim")
    index, joint = gridworld_allowed_unsafe(ev)
    parts = [_gridworld_rows(ev, index, joint, True)]
    deadlocked = progress = 0
    if liveness:
        from shieldkit.verify.liveness import check_liveness, progress_joint_actions

        findings = check_liveness(ev)
        deadlocked = int(np.count_nonzero(findings.deadlocked))
        if deadlocked:
            p_index, p_joint = progress_joint_actions(ev, findings)
            p_index, p_joint = np.asarray(p_index, np.int64), np.asarray(p_joint, np.int64)
            if 0 < deadlocks < p_index.size:
                nearest = np.argsort(findings.map_distance[p_index], kind="stable")[:deadlocks]
                p_index, p_joint = p_index[nearest], p_joint[nearest]
            parts.append(_gridworld_rows(ev, p_index, p_joint, False))
            progress = int(p_index.size)
    overblocked = 0
    if permissive:
        o_index, o_joint = gridworld_overblocked(ev, permissive)
        parts.append(_gridworld_rows(ev, o_index, o_joint, False))
        overblocked = int(o_index.size)
    rows = CounterexampleRows.concat(parts)
    return SearchResult(
        rows=rows,
        states_searched=len(ev.states),
        violating_states=int(np.unique(index).size),
        unsafe_rows=int(index.size),
        deadlocked_states=deadlocked,
        progress_rows=progress,
        seconds=time.perf_counter() - start,
        overblocked_rows=overblocked,
    )
