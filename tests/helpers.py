"""Shared test helpers: a small random learned ISR shield, a random table shield, the local
rule tables (the audited one and one with planted violations), and the one-line stderr checks
of the CLI's contract (no traceback, one line)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from shieldkit.envs.gridworld import Layout, enumerate_states, load_layout, obs_dim
from shieldkit.local_shield import LocalTableShield, load_local_table, local_table_from_dict
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_meta import ShieldMeta
from shieldkit.table import TableShield


def isr_learned_shield(
    hidden: tuple[int, ...] = (32, 32), agents: int = 2, seed: int = 0, dim: int | None = None
) -> LearnedShield:
    """A LearnedShield for ISR with K = ``agents``, random weights from ``seed`` (observation
    size ``dim``, default the layout's), ``freeze_on_goal`` on."""
    isr = load_layout("isr")
    config = ShieldConfig(network=ShieldNetConfig(hidden=hidden))
    d = obs_dim(isr, agents) if dim is None else dim
    meta = ShieldMeta(
        env_id="gridworld", layout="isr", layout_text=isr.text, agents=agents, num_actions=5,
        obs_dim=d, state_dim=d, env_config={"freeze_on_goal": True},
        architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(seed)
    return LearnedShield(meta, config)


RULE_FILE = Path(__file__).parents[1] / "examples" / "local_rules" / "yield_contested_cells.json"
"""The audited local rule table: never move into a cell another agent could move into."""


def rule_table() -> LocalTableShield:
    """The audited rule (certified for every K on ISR)."""
    return load_local_table(RULE_FILE)


def planted_table() -> LocalTableShield:
    """The audited rule without its two 'an agent two cells to my right / left' rules: two
    agents two cells apart in a row, the middle cell empty, may both step into it."""
    raw = json.loads(RULE_FILE.read_text())
    raw["rules"] = [
        r
        for r in raw["rules"]
        if not (r["pattern"][2] in ("????A", "A????") and r["note"].startswith("no "))
    ]
    assert len(raw["rules"]) == 18
    return local_table_from_dict(raw, "planted")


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


def flat_config(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dotted key -> value of a nested config dict (``env_config`` kept whole)."""
    out: dict[str, Any] = {}
    for key, value in d.items():
        if isinstance(value, dict) and key != "env_config":
            out.update(flat_config(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out
