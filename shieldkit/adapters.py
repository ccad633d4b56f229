"""PettingZoo's AEC convention for shieldkit's environments: ``shieldkit.env(...)``, PettingZoo's
module-level constructor name (``env_fn.env()`` in its tutorials, beside ``parallel_env``).

It builds ``parallel_env(env_id, ...)``, mask it with a shield when one is given
(``ShieldedParallelEnv``) and convert it with PettingZoo's ``parallel_to_aec``.

Reward timing (why the parallel API is the better route to train on): ``parallel_to_aec``
steps the underlying parallel env only after the last agent of a cycle has acted, so the
reward an agent reads from ``last()`` on its turn belongs to the previous joint step, and an
agent whose turn comes before the step that ends the episode never sees that step's terminal
reward (the goal bonus, or the collision penalty) in its own transition (what that costs a
learner: docs/measurements.md). ``env`` warns once per process (``AECRewardTimingWarning``).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

from shieldkit.shield_meta import Shield

AEC_REWARD_TIMING = (
    "shieldkit's environments are simultaneous-move: in the AEC view (parallel_to_aec) an "
    "agent's reward is the previous joint step's and its last transition misses the terminal "
    "reward; train on shieldkit.parallel_env / ShieldedParallelEnv (or shieldkit.vector) instead"
)
"""The text of the one-time warning of ``env``."""

_warned = False


class AECRewardTimingWarning(UserWarning):
    """Warns that the AEC view of a simultaneous-move env delays each agent's reward."""


def env(
    env_id: str = "gridworld",
    shield: Shield | str | Path | None = None,
    *,
    enforce: bool = False,
    agent_id: bool = False,
    render_mode: str | None = None,
    **kwargs: Any,
) -> Any:
    """A PettingZoo ``AECEnv`` of ``parallel_env(env_id, **kwargs)``, masked by ``shield`` (a
    Shield or a shield file / run directory; None: unshielded). ``enforce`` and ``agent_id``
    as for ``ShieldedParallelEnv`` and ``VecParallelEnv``. Warns once about reward timing."""
    global _warned
    if not _warned:
        _warned = True
        warnings.warn(AEC_REWARD_TIMING, AECRewardTimingWarning, stacklevel=2)
    from pettingzoo.utils.conversions import parallel_to_aec

    from shieldkit.envs import parallel_env
    from shieldkit.masking import ShieldedParallelEnv

    parallel = parallel_env(env_id, render_mode=render_mode, agent_id=agent_id, **kwargs)
    if shield is not None:
        if isinstance(shield, str | Path):
            from shieldkit.shield_io import load_shield

            shield = load_shield(shield)
        parallel = ShieldedParallelEnv(parallel, shield, enforce=enforce)
    return parallel_to_aec(parallel)
