"""Shared test helpers: a small random learned ISR shield, a random table shield, and the
one-line stderr checks of the CLI's contract (no traceback, one line)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shieldkit.envs.gridworld import Layout, enumerate_states, load_layout, obs_dim
from shieldkit.shield import LearnedShield, ShieldConfig, shield_architecture
from shieldkit.shield_meta import ShieldMeta
from shieldkit.table import TableShield


def isr_learned_shield(
    hidden: tuple[int, ...] = (32, 32), agents: int = 2, seed: int = 0, dim: int | None = None
) -> LearnedShield:
    """A LearnedShield for ISR with K = ``agents``, random weights from ``seed`` (observation
    size ``dim``, default the layout's), ``freeze_on_goal`` on."""
    isr = load_layout("isr")
    config = ShieldConfig(hidden=hidden)
    d = obs_dim(isr, agents) if dim is None else dim
    meta = ShieldMeta(
        env_id="gridworld", layout="isr", layout_text=isr.text, agents=agents, num_actions=5,
        obs_dim=d, state_dim=d, env_config={"freeze_on_goal": True},
        architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(seed)
    return LearnedShield(meta, config)


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    """The captured stderr, asserted to be exactly one ``shieldkit: error:`` line (exit 2)."""
    err = capsys.readouterr().err
    assert err.startswith("shieldkit: error: ") and err.count("\n") == 1, err
    return err


def one_line(capsys: pytest.CaptureFixture[str]) -> str:
    """The captured stderr, asserted to be one line of any kind (a refusal or a verdict's
    reason) and no traceback."""
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    return err


def random_table(layout: Layout, k: int, seed: int, p: float = 0.7) -> TableShield:
    """A table shield listing every state of ``layout`` with K = ``k``: each action allowed
    with probability ``p`` (``seed``), agent 0's set empty in every 11th state."""
    states = enumerate_states(layout, k)
    rng = np.random.default_rng(seed)
    masks = rng.random((len(states), k, 5)) < p
    masks[::11, 0] = False  # some empty sets
    return TableShield(layout, k, states, masks, np.zeros((k, 5), dtype=bool))


TEN_GOALS = "............\n.0.1.2.3.4..\n............\n.5.6.7.8.9..\n............\n............\n"
"""A 72-cell open map with ten goals: about 1.9e18 states with K = 10."""
