"""The batched environment contract shared by every shieldkit environment.

Shapes use fixed letters: B environments, K agents, A actions per agent.

Auto-reset semantics (same-step, as gymnasium's ``AutoresetMode.SAME_STEP``): when
environment b terminates or truncates in ``step``, it is reset inside that same call. The
returned ``obs[b]`` and ``state()[b]`` are then the first observation of the new episode, and the
last observation of the finished episode is in ``info["final_obs"][b]`` (and
``info["final_state"][b]``). ``reward[b]``, ``terminated[b]``, ``truncated[b]`` and
``info["unsafe"][b]`` always describe the transition that was just taken.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

StepResult = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]
"""``(obs [B, K, obs_dim] uint8, reward [B] float32, terminated [B] bool, truncated [B] bool,
info)``; ``info`` holds at least ``unsafe`` [B] bool, ``final_obs`` [B, K, obs_dim] and
``final_state`` [B, state_dim]."""


@runtime_checkable
class VecEnv(Protocol):
    """B copies of one cooperative K-agent environment, stepped together."""

    env_id: str
    """Environment id (``gridworld`` or ``overcooked``)."""
    layout_name: str
    """Layout name, or the path of the layout file it was read from."""
    num_envs: int
    """B, the number of parallel environments."""
    num_agents: int
    """K, the number of agents."""
    num_actions: int
    """A, the size of each agent's discrete action space."""
    obs_dim: int
    """Length of one agent's flattened observation."""
    state_dim: int
    """Length of the flattened global state (the centralized critic's input)."""
    horizon: int
    """Episode length limit; reaching it truncates (it never terminates)."""

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all B environments; returns ``(obs [B, K, obs_dim] uint8, info)``."""
        ...

    def step(self, actions: np.ndarray) -> StepResult:
        """Take joint actions ``[B, K]`` (integers in ``[0, A)``); see the module docstring."""
        ...

    def state(self) -> np.ndarray:
        """Global state ``[B, state_dim]`` uint8 of the current (post-reset) states."""
        ...

    def render(self, index: int = 0) -> np.ndarray:
        """An RGB picture ``[H, W, 3]`` uint8 of environment ``index``."""
        ...


def constant(value: Any, dtype: Any) -> np.ndarray:
    """A read-only 0-d array: the operand of a hot numpy call, where a Python scalar would be
    converted on every call (about 0.2-0.5 us each at K = 100)."""
    out = np.array(value, dtype=dtype)
    out.flags.writeable = False
    return out


_INT64 = np.dtype(np.int64)
_UINT64 = np.dtype(np.uint64)
_BOUNDS: dict[int, np.ndarray] = {}
"""``check_actions``'s A as uint64 0-d arrays, one per A seen."""


def check_actions(actions: Any, num_envs: int, num_agents: int, num_actions: int) -> np.ndarray:
    """Validate joint actions: shape ``[B, K]``, integer values in ``[0, A)``.

    Raises ``ValueError`` with the expected and the received shape or the bad value.
    """
    arr = np.asarray(actions)
    if arr.shape != (num_envs, num_agents):
        raise ValueError(
            f"actions must have shape (num_envs, agents) = ({num_envs}, {num_agents}), "
            f"got {arr.shape}"
        )
    if arr.dtype.kind not in "iu":
        if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            arr = arr.astype(np.int64)
        else:
            raise ValueError(f"actions must be integers, got dtype {arr.dtype}")
    # One compare of the values read as unsigned (a negative wraps above A) with A as a 0-d
    # array (a Python int is converted on every call): cheaper than a min and a max; int64 is
    # reinterpreted in place rather than cast into a copy.
    unsigned = arr.view(_UINT64) if arr.dtype is _INT64 else arr.astype(_UINT64)
    bound = _BOUNDS.get(num_actions)
    if bound is None:
        bound = _BOUNDS[num_actions] = np.array(num_actions, dtype=_UINT64)
    if arr.size and np.count_nonzero(unsigned >= bound):
        bad = arr[(arr < 0) | (arr >= num_actions)].flat[0]
        raise ValueError(f"action {bad} out of range: actions are integers in [0, {num_actions})")
    return arr


def joint_action_grid(num_actions: int, agents: int) -> np.ndarray:
    """Every joint action of K = ``agents`` agents with A = ``num_actions`` actions each:
    int64 [A^K, K], agent 0's action major (row j is ``np.unravel_index(j, (A,) * K)``).
    ``EnvSpec.joint_actions`` gives an environment's."""
    axes = np.meshgrid(*[np.arange(num_actions)] * agents, indexing="ij")
    return np.stack(axes, axis=-1).reshape(-1, agents).astype(np.int64)
