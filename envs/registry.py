"""The environment factory: ``make(env_id, ...)`` builds a batched ``VecEnv``.

Its own module so that the PettingZoo view (``shieldkit.envs.pettingzoo_env``) can import it
without importing the package that re-exports both. What ``make`` knows about each
environment is its ``EnvSpec`` (``shieldkit.envs.spec``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from shieldkit.envs.base import VecEnv
from shieldkit.envs.spec import env_spec

__all__ = ["make"]


def make(
    env_id: str,
    layout: str | Path | None = None,
    agents: int | None = None,
    num_envs: int = 1,
    seed: int | None = None,
    **overrides: Any,
) -> VecEnv:
    """A batched environment. ``overrides`` are fields of the environment's config dataclass.

    Raises ``ValueError`` for an unknown env or layout (naming the known ones), too many agents
    for the layout, or an unknown option.
    """
    return env_spec(env_id).make(layout, agents, num_envs, seed, **overrides)
