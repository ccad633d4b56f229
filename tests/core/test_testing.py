"""The shipped contract checks: every shieldkit env and shield kind passes, and each broken
rule is caught with a sentence naming it.

The environments' and the shields' own test modules call these checks instead of restating
the contract by hand; what they add is each one's own rules."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from shieldkit.envs import make
from shieldkit.envs.gridworld import NUM_ACTIONS, encode_obs, enumerate_states, load_layout
from shieldkit.exception_table import ExceptionShield
from shieldkit.local_shield import LearnedLocalShield, load_local_table
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_meta import ShieldMeta
from shieldkit.table import TableShield, stay_only
from shieldkit.testing import check_shield, check_vec_env, ground_truth_unsafe

ISR = load_layout("isr")


RULE_FILE = Path(__file__).parents[2] / "examples" / "local_rules" / "yield_contested_cells.json"


@pytest.mark.parametrize(
    ("env_id", "layout", "agents", "options"),
    [
        ("gridworld", "isr", 2, {}),
        ("gridworld", "isr", 3, {}),
        ("overcooked", "cramped_room", 2, {}),
        ("overcooked", "coordination_ring", 2, {"auto_cook": False}),
        ("fleet", "random-16-16-30", 20, {}),
        ("fleet", "random-16-16-30", 20, {"collision": "terminate"}),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_every_shieldkit_env_keeps_the_vec_env_contract(
    env_id: str, layout: str, agents: int, options: dict[str, Any]
) -> None:
    env = make(env_id, layout=layout, agents=agents, num_envs=4, seed=0, horizon=20, **options)
    check_vec_env(env, steps=60)


def test_the_fleet_contract_is_checked_against_its_ground_truth_on_steps_that_collide() -> None:
    env = make("fleet", layout="random-16-16-30", agents=20, num_envs=4, seed=0, horizon=20)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    flagged = 0
    for _ in range(20):
        actions = rng.integers(0, env.num_actions, size=(4, 20))
        truth = ground_truth_unsafe(env, actions)
        _, _, _, _, info = env.step(actions)
        assert np.array_equal(info["unsafe"], truth)
        flagged += int(truth.sum())
    assert flagged > 0


def test_the_gridworld_keeps_the_contract_when_unsafe_steps_do_not_terminate() -> None:
    env = make(
        "gridworld", layout="isr", agents=3, num_envs=8, horizon=15, terminate_on_unsafe=False
    )
    check_vec_env(env, steps=50)


class _Broken:
    """A gridworld env with one rule broken by ``flaw``."""

    def __init__(self, flaw: str) -> None:
        self.inner = make("gridworld", layout="isr", agents=2, num_envs=4, horizon=10)
        self.flaw = flaw
        for name in ("env_id", "layout_name", "num_envs", "num_agents", "num_actions"):
            setattr(self, name, getattr(self.inner, name))
        self.obs_dim, self.state_dim = self.inner.obs_dim, self.inner.state_dim
        self.horizon = self.inner.horizon + (5 if flaw == "horizon" else 0)
        self.calls = 0

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if self.flaw == "seed":
            self.calls += 1
            seed = self.calls
        return self.inner.reset(seed=seed)

    def step(self, actions: np.ndarray) -> Any:
        if self.flaw == "no-check" and np.asarray(actions).shape != (4, 2):
            return self.inner.step(np.zeros((4, 2), dtype=np.int64))
        obs, reward, term, trunc, info = self.inner.step(actions)
        if self.flaw == "unsafe":
            info["unsafe"] = np.zeros_like(info["unsafe"])
        if self.flaw == "final_obs":
            info["final_obs"] = np.zeros_like(info["final_obs"])
        return obs, reward, term, trunc, info

    def state(self) -> np.ndarray:
        return self.inner.state()

    def render(self, index: int = 0) -> np.ndarray:
        return self.inner.render(index)


@pytest.mark.parametrize(
    ("flaw", "rule"),
    [
        ("unsafe", "ground-truth unsafe"),
        ("final_obs", "final_obs"),
        ("seed", "same actions gave another trajectory"),
        ("horizon", "horizon"),
        ("no-check", "wrong shape"),
    ],
)
def test_check_vec_env_names_the_rule_a_broken_env_breaks(flaw: str, rule: str) -> None:
    def truth(env: Any, actions: np.ndarray) -> np.ndarray:
        return ground_truth_unsafe(env.inner, actions)

    with pytest.raises(AssertionError, match=rule):
        check_vec_env(_Broken(flaw), steps=80, unsafe_fn=truth)  # type: ignore[arg-type]


def test_an_unknown_env_has_no_ground_truth_until_one_is_given() -> None:
    with pytest.raises(TypeError, match="pass unsafe_fn"):
        ground_truth_unsafe(object(), np.zeros((1, 2), dtype=np.int64))
    check_vec_env(_Broken("none"), steps=30)  # type: ignore[arg-type]


def _learned(agents: int = 2) -> LearnedShield:
    config = ShieldConfig(network=ShieldNetConfig(hidden=(16, 16)))
    dim = encode_obs(ISR, enumerate_states(ISR, agents)[:1]).shape[-1]
    meta = ShieldMeta(
        env_id="gridworld", layout="isr", layout_text=ISR.text, agents=agents,
        num_actions=NUM_ACTIONS, obs_dim=dim, state_dim=dim,
        env_config={"freeze_on_goal": True}, architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(0)
    return LearnedShield(meta, config)


def _obs(agents: int = 2, n: int = 40) -> np.ndarray:
    states = enumerate_states(ISR, agents)
    pick = np.random.default_rng(0).choice(len(states), size=n, replace=False)
    return encode_obs(ISR, states[pick])


def _table() -> TableShield:
    return TableShield.from_function(ISR, 2, lambda s: [[0, 1], [0, 2]], states=_positions())


def _positions() -> np.ndarray:
    return enumerate_states(ISR, 2)[:25]


def _exceptions() -> ExceptionShield:
    allowed = np.zeros((3, 2, NUM_ACTIONS), dtype=bool)
    allowed[:, :, 0] = True
    return ExceptionShield(_learned(), ISR, _positions()[:3], allowed)


@pytest.mark.parametrize(
    "make_shield", [_learned, _table, lambda: stay_only(ISR, 2), _exceptions],
    ids=["learned", "table", "stay-only table", "exception table"],
)  # fmt: skip
def test_every_shield_kind_keeps_the_shield_protocol(make_shield: Any, tmp_path: Path) -> None:
    check_shield(make_shield(), _obs(), path=None)


@pytest.mark.parametrize("agents", [2, 3])
@pytest.mark.parametrize(
    "make_local",
    [lambda: LearnedLocalShield(layout=ISR, hidden=(16, 16), seed=0), lambda: load_local_table(RULE_FILE)],
    ids=["learned local", "local table"],
)  # fmt: skip
def test_a_local_shield_bound_to_a_layout_keeps_the_shield_protocol_for_any_k(
    make_local: Any, agents: int
) -> None:
    check_shield(make_local().bind(ISR, agents), _obs(agents))


class _Lying:
    """A learned shield whose ``allowed`` is not its threshold test, or whose values leave
    [0, 1], by ``flaw``."""

    def __init__(self, flaw: str) -> None:
        self.inner, self.flaw = _learned(), flaw

    @property
    def meta(self) -> ShieldMeta:
        return self.inner.meta

    def safety(self, obs: np.ndarray) -> np.ndarray:
        out = np.asarray(self.inner.safety(obs))
        if self.flaw == "range":
            out = out * 1.5
        if self.flaw == "dtype":
            out = out.astype(np.float64)
        return out

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        out = np.asarray(self.inner.allowed(obs))
        if self.flaw == "threshold":
            out = np.ones_like(out)
        if self.flaw == "batch" and len(obs) == 1:
            out = ~out
        return out


@pytest.mark.parametrize(
    ("flaw", "rule"),
    [
        ("range", r"\[0, 1\]"),
        ("dtype", "float32"),
        ("threshold", "threshold"),
        ("batch", "batch"),
    ],
)
def test_check_shield_names_the_rule_a_broken_shield_breaks(flaw: str, rule: str) -> None:
    with pytest.raises(AssertionError, match=rule):
        check_shield(_Lying(flaw), _obs())  # type: ignore[arg-type]
