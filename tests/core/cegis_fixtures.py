"""Shared helpers of the ``shieldkit.cegis`` tests: an allow-all Overcooked shield, every joint
action, random kitchens, a small cegis run's config, its schedule and its search log."""

from __future__ import annotations

import csv
import dataclasses
import itertools
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.cegis.schedule import CegisSchedule
from shieldkit.config import CI, apply_overrides
from shieldkit.envs.gridworld import NUM_ACTIONS
from shieldkit.train import Trainer

CEGIS = apply_overrides(
    dataclasses.replace(
        CI, total_steps=1_200, checkpoint_every=400, progress=False, method="cegis"
    ),
    ["shield.update_every=200", "counterexamples.every=2", "counterexamples.capacity=300"],
)
"""cegis at the ci preset with a shield round every 200 steps and a search every other round,
so that searches, store evictions and store draws happen before and after a checkpoint."""


def cegis_schedule(trainer: Trainer) -> CegisSchedule:
    """The cegis schedule ``make_trainer`` handed to ``trainer``."""
    assert isinstance(trainer.schedule, CegisSchedule)
    return trainer.schedule


def search_rows(run: Path) -> list[dict[str, str]]:
    """The rows of a run's ``counterexamples.csv``."""
    with open(run / "counterexamples.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def all_joint_actions(k: int, actions: int = NUM_ACTIONS) -> np.ndarray:
    """Every joint action of ``k`` agents with ``actions`` actions each, int64 [A^k, k]."""
    return np.array(list(itertools.product(range(actions), repeat=k)), np.int64)


class AllowAll:
    """A shield that allows every action (the Shield protocol's ``meta`` and ``allowed``)."""

    def __init__(self, env: object) -> None:
        from shieldkit.shield_meta import ShieldMeta

        self.meta = ShieldMeta(
            env_id="overcooked",
            layout="cramped_room",
            layout_text=None,
            agents=2,
            num_actions=env.num_actions,  # type: ignore[attr-defined]
            obs_dim=env.obs_dim,  # type: ignore[attr-defined]
            state_dim=env.state_dim,  # type: ignore[attr-defined]
            threshold=0.5,
        )

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        return np.ones((len(obs), 2, self.meta.num_actions), bool)


def random_kitchens(layout: str, n: int, steps: int, seed: int) -> Any:
    """An Overcooked env after ``steps`` random steps that interact often (chefs hold things)."""
    from shieldkit.envs import make

    env = make("overcooked", layout=layout, num_envs=n, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(np.where(rng.random((n, 2)) < 0.4, 5, rng.integers(0, 6, (n, 2))))
    return env
