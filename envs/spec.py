"""One record per environment (Gymnasium's ``EnvSpec`` pattern): what the rest of shieldkit
knows about an environment, written once.

``ENV_SPECS`` maps each id to its ``EnvSpec``; ``env_spec(id)`` looks one up with a one-line
error naming the known ids. ``make`` (``shieldkit.envs.registry``), the training config, the
PettingZoo and Gymnasium views, verification and its reports all read these records, so adding
an environment is its module plus one record here (docs/architecture.md, "Adding an
environment").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.envs import fleet, gridworld, overcooked
from shieldkit.envs.base import VecEnv, joint_action_grid

__all__ = ["ENV_IDS", "ENV_SPECS", "TRAINABLE_ENV_IDS", "EnvSpec", "env_spec"]


@dataclass(frozen=True)
class EnvSpec:
    """Everything shieldkit needs to know about one environment besides its module."""

    id: str
    """The environment id: ``make(id)``, ``shieldkit train ID``, a shield file's ``env_id``."""

    factory: Callable[..., VecEnv]
    """``factory(layout, agents, num_envs, seed, **overrides)``: the batched env (``overrides``
    are fields of ``config_class``); ``make`` passes the defaults below for a None."""

    config_class: type
    """The environment's own config dataclass, whose fields ``--set env.FIELD=VALUE`` sets."""

    default_layout: str
    """The layout (or map) used when none is given."""

    default_agents: int
    """K when none is given."""

    action_names: tuple[str, ...]
    """Each agent's action names, by action index (A = their number)."""

    coordinates: str
    """How a position is written in reports: ``(row, col)`` or ``(x, y)``."""

    obs_high: int
    """The largest value of an observation entry (the Gymnasium ``Box`` bound)."""

    trainable: bool
    """``shieldkit train`` trains on it (``TrainConfig.env``)."""

    verify_method: str
    """The default ``shieldkit verify --method`` of its (non-local) shields: ``exhaustive``
    (every state enumerated), ``sampled`` (a rollout audit) or ``compositional`` (local-view
    shields only)."""

    @property
    def num_actions(self) -> int:
        """A, the size of each agent's action space."""
        return len(self.action_names)

    def joint_actions(self, agents: int) -> np.ndarray:
        """Every joint action of ``agents`` agents: int64 [A^K, K] (``joint_action_grid``)."""
        return joint_action_grid(self.num_actions, agents)

    def make(
        self,
        layout: str | Path | None = None,
        agents: int | None = None,
        num_envs: int = 1,
        seed: int | None = None,
        **overrides: Any,
    ) -> VecEnv:
        """The batched environment, with ``default_layout`` and ``default_agents`` for None."""
        return self.factory(
            self.default_layout if layout is None else layout,
            self.default_agents if agents is None else agents,
            num_envs,
            seed,
            **overrides,
        )


ENV_SPECS: dict[str, EnvSpec] = {
    "gridworld": EnvSpec(
        id="gridworld",
        factory=gridworld.make_gridworld,
        config_class=gridworld.GridworldConfig,
        default_layout=gridworld.DEFAULT_LAYOUT,
        default_agents=2,
        action_names=gridworld.ACTION_NAMES,
        coordinates="(row, col)",
        obs_high=1,
        trainable=True,
        verify_method="exhaustive",
    ),
    "overcooked": EnvSpec(
        id="overcooked",
        factory=overcooked.make_overcooked,
        config_class=overcooked.OvercookedConfig,
        default_layout=overcooked.DEFAULT_LAYOUT,
        default_agents=2,
        action_names=overcooked.ACTION_NAMES,
        coordinates="(x, y)",
        obs_high=255,
        trainable=True,
        verify_method="sampled",
    ),
    "fleet": EnvSpec(
        id="fleet",
        factory=fleet.make_fleet,
        config_class=fleet.FleetConfig,
        default_layout=fleet.DEFAULT_MAP,
        default_agents=fleet.DEFAULT_AGENTS,
        action_names=fleet.ACTION_NAMES,
        coordinates="(row, col)",
        obs_high=1,
        trainable=False,
        verify_method="compositional",
    ),
}
"""Every environment, by id (the order ``shieldkit envs`` and error messages list them)."""

ENV_IDS = tuple(ENV_SPECS)
"""The environment ids ``make`` knows."""

TRAINABLE_ENV_IDS = tuple(i for i, spec in ENV_SPECS.items() if spec.trainable)
"""The environment ids ``shieldkit train`` knows."""


def env_spec(env_id: str) -> EnvSpec:
    """The record of ``env_id``; ValueError naming the known ids for any other."""
    spec = ENV_SPECS.get(env_id)
    if spec is None:
        raise ValueError(
            f"unknown environment {env_id!r}: known environments are {', '.join(ENV_IDS)}"
        )
    return spec
