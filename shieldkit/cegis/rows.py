"""What a counterexample search returns: labelled (observation, state, joint action) rows.

``CounterexampleRows`` are the rows as the shield's losses read them, ``SearchResult`` one
search's rows and counts, ``overblocked_joint_actions`` the blocked decisions that could be
allowed without a violation, as joint actions (both environments' searches build them).
Shapes: M rows, N states, K agents, A actions, S state features.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

ROW_FIELDS = ("obs", "state", "joint_actions", "unsafe", "target_agents")
"""The fields of a row, in the order ``CounterexampleRows`` holds them."""


@dataclass(frozen=True)
class CounterexampleRows:
    """M labelled (observation, state, joint action) rows, as the shield's losses read them."""

    obs: np.ndarray
    """uint8 [M, K, obs_dim]: each agent's observation."""

    state: np.ndarray
    """uint8 [M, S]: the global state (input of D)."""

    joint_actions: np.ndarray
    """uint8 [M, K]: the joint action."""

    unsafe: np.ndarray
    """bool [M]: the environment's label of (state, joint action)."""

    target_agents: np.ndarray | None = None
    """bool [M, K] or None (all agents): whose F_i the row's target goes to
    (``ReplayBatch.target_agents``): for a row of an unsafe agent pair with K >= 3, the agents
    in a collision of the joint action, not those only completing it."""

    def __len__(self) -> int:
        return int(self.unsafe.shape[0])

    def agents_targeted(self) -> np.ndarray:
        """``target_agents`` as bool [M, K], all True where it is None."""
        if self.target_agents is None:
            return np.ones(self.joint_actions.shape, bool)
        return np.asarray(self.target_agents, bool)

    @staticmethod
    def empty(num_agents: int, obs_dim: int, state_dim: int, rows: int = 0) -> CounterexampleRows:
        """``rows`` all-zero rows (none by default), with the given sizes."""
        return CounterexampleRows(
            obs=np.zeros((rows, num_agents, obs_dim), np.uint8),
            state=np.zeros((rows, state_dim), np.uint8),
            joint_actions=np.zeros((rows, num_agents), np.uint8),
            unsafe=np.zeros(rows, bool),
            target_agents=np.zeros((rows, num_agents), bool),
        )

    @staticmethod
    def concat(parts: list[CounterexampleRows]) -> CounterexampleRows:
        """The rows of ``parts`` one after the other (at least one part)."""
        parts = [dataclasses.replace(p, target_agents=p.agents_targeted()) for p in parts]
        return CounterexampleRows(
            *(np.concatenate([getattr(p, name) for p in parts]) for name in ROW_FIELDS)
        )


@dataclass(frozen=True)
class SearchResult:
    """What one counterexample search found."""

    rows: CounterexampleRows
    """The labelled rows: allowed unsafe joint actions, then progress joint actions (safe)."""

    states_searched: int
    """States the shield was evaluated on."""

    violating_states: int
    """States where the shield allows an unsafe joint action."""

    unsafe_rows: int
    """Rows labelled unsafe (allowed unsafe joint actions)."""

    deadlocked_states: int
    """Gridworld states the shield deadlocks (0 where liveness is not checked)."""

    progress_rows: int
    """Rows labelled safe (one progress joint action per deadlocked state)."""

    seconds: float
    """Wall time of the search."""

    overblocked_rows: int = 0
    """Rows labelled safe for blocked actions that could be allowed without a violation
    (``gridworld_overblocked``; 0 unless ``permissive``)."""


def overblocked_joint_actions(
    allowed: np.ndarray, conflict: np.ndarray, limit: int
) -> tuple[np.ndarray, np.ndarray]:
    """The blocked (state, agent, action) entries with no conflict, as joint actions.

    ``allowed`` and ``conflict`` bool [N, K, A] (conflict: the action is unsafe with some
    allowed action of another agent). At most ``limit`` entries, evenly spaced over all found
    (state order); each becomes the joint action with that action for its agent and the other
    agents' first allowed action. Returns (state index int64 [M], joint action int64 [M, K]).
    """
    n, i, a = np.nonzero(~allowed & ~conflict & allowed.any(axis=-1, keepdims=True))
    if n.size > limit:
        keep = np.unique(np.linspace(0, n.size - 1, limit).round().astype(np.int64))
        n, i, a = n[keep], i[keep], a[keep]
    joint = allowed.argmax(axis=-1).astype(np.int64)[n]
    joint[np.arange(n.size), i] = a
    return n.astype(np.int64), joint
