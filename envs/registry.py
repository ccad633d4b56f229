"""The environment factory: ``make(env_id, ...)`` builds a batched ``VecEnv``.

Its own module so that the PettingZoo view (``shieldkit.envs.pettingzoo_env``) can import it
without importing the package that re-exports both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from shieldkit.envs.base import VecEnv

ENV_IDS = ("gridworld", "overcooked", "fleet")
"""The environment ids ``make`` knows."""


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
    if env_id == "gridworld":
        from shieldkit.envs.gridworld import make_gridworld

        return make_gridworld(layout, agents, num_envs, seed, **overrides)
    if env_id == "overcooked":
        from shieldkit.envs.overcooked import make_overcooked

        return make_overcooked(
            str(layout) if layout is not None else "cramped_room",
            agents if agents is not None else 2,
            num_envs,
            seed,
            **overrides,
        )
    if env_id == "fleet":
        from shieldkit.envs.fleet import make_fleet

        return make_fleet(layout, agents, num_envs, seed, **overrides)
    raise ValueError(f"unknown environment {env_id!r}: known environments are {', '.join(ENV_IDS)}")
