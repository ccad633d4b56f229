"""``ShieldedParallelEnv``: the shield as a PettingZoo ``action_mask``, refused on the wrong env."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from shieldkit.envs import parallel_env
from shieldkit.envs.gridworld import NUM_ACTIONS, load_layout
from shieldkit.errors import ShieldFileError
from shieldkit.masking import ShieldedParallelEnv, check_shield_fits_env, shield_meta_for_env
from shieldkit.shield_io import load_shield
from shieldkit.shield_meta import ShieldMeta
from shieldkit.table import TableShield, stay_only

# Same size as ISR (10 x 9), so the observation shapes agree, but another map.
OTHER_10X9 = """\
#.#.#.#.#
....#....
#.#####.#
..#####..
#.#####.#
..#####..
#2#0###.#
1........
##..#.#.#
##.3#####
"""


class CountingShield:
    """A table shield that counts ``safety`` and ``allowed`` calls; its meta can be replaced."""

    def __init__(self, inner: TableShield, meta: ShieldMeta | None = None) -> None:
        self.inner = inner
        self._meta = meta or inner.meta
        self.calls = {"safety": 0, "allowed": 0}

    @property
    def meta(self) -> ShieldMeta:
        return self._meta

    def safety(self, obs: np.ndarray) -> np.ndarray:
        self.calls["safety"] += 1
        return self.inner.safety(obs)

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        self.calls["allowed"] += 1
        return self.inner.allowed(obs)


def only_up_for_agent_1() -> TableShield:
    """Agent 0 may do anything, agent 1 only stay or go up, in every state of ISR."""
    default = np.ones((2, NUM_ACTIONS), dtype=bool)
    default[1, 2:] = False
    return TableShield(load_layout("isr"), 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), default)


def test_every_observation_carries_the_shields_allowed_sets_as_an_int8_action_mask() -> None:
    env = ShieldedParallelEnv(
        parallel_env("gridworld", layout="isr", agents=2), only_up_for_agent_1()
    )
    obs, _ = env.reset(seed=0)
    assert obs["agent_0"]["action_mask"].tolist() == [1, 1, 1, 1, 1]
    assert obs["agent_1"]["action_mask"].tolist() == [1, 1, 0, 0, 0]
    assert obs["agent_1"]["action_mask"].dtype == np.int8
    obs, *_ = env.step({"agent_0": 0, "agent_1": 1})
    assert obs["agent_1"]["action_mask"].tolist() == [1, 1, 0, 0, 0]


def test_the_wrapped_env_passes_pettingzoos_parallel_api_test() -> None:
    env = ShieldedParallelEnv(
        parallel_env("gridworld", layout="isr", agents=2), stay_only("isr", 2)
    )
    parallel_api_test(env, num_cycles=50)


def test_the_shield_is_evaluated_once_per_step_not_once_for_safety_and_once_for_allowed() -> None:
    shield = CountingShield(only_up_for_agent_1())
    env = ShieldedParallelEnv(parallel_env("gridworld", layout="isr", agents=2), shield)
    env.reset(seed=0)
    for _ in range(5):
        env.step({"agent_0": 0, "agent_1": 0})
    assert shield.calls["safety"] + shield.calls["allowed"] == 6


def test_enforce_replaces_a_disallowed_action_and_counts_the_override() -> None:
    env = ShieldedParallelEnv(
        parallel_env("gridworld", layout="isr", agents=2), only_up_for_agent_1(), enforce=True
    )
    env.reset(seed=0)
    _, _, _, _, infos = env.step({"agent_0": 0, "agent_1": 4})
    assert infos["agent_1"]["shield_overridden"] and not infos["agent_0"]["shield_overridden"]
    assert infos["agent_1"]["shield_overrides"] == 1


def test_a_shield_for_another_map_of_the_same_size_is_refused(tmp_path: Path) -> None:
    other = tmp_path / "other.txt"
    other.write_text(OTHER_10X9)
    with pytest.raises(ShieldFileError, match="layout 'isr', not this environment's layout"):
        ShieldedParallelEnv(
            parallel_env("gridworld", layout=str(other), agents=2), stay_only("isr", 2)
        )


def test_the_same_map_under_another_file_name_is_accepted(tmp_path: Path) -> None:
    copy = tmp_path / "isr_copy.txt"
    copy.write_text(load_layout("isr").text)
    ShieldedParallelEnv(parallel_env("gridworld", layout=str(copy), agents=2), stay_only("isr", 2))


def test_a_shield_for_another_number_of_agents_is_refused() -> None:
    with pytest.raises(ShieldFileError, match="it is for 2 agents, not 3"):
        ShieldedParallelEnv(parallel_env("gridworld", layout="isr", agents=3), stay_only("isr", 2))


def test_a_gridworld_shield_on_overcooked_is_refused() -> None:
    with pytest.raises(ShieldFileError, match="it is for observations of shape"):
        ShieldedParallelEnv(parallel_env("overcooked", layout="cramped_room"), stay_only("isr", 2))


def test_a_shield_recorded_with_another_safety_setting_is_refused() -> None:
    table = stay_only("isr", 2)
    meta = dataclasses.replace(table.meta, env_config={"freeze_on_goal": False})
    with pytest.raises(ShieldFileError, match="freeze_on_goal=false, not true"):
        ShieldedParallelEnv(
            parallel_env("gridworld", layout="isr", agents=2), CountingShield(table, meta)
        )


def test_a_shield_recorded_with_other_rewards_is_accepted() -> None:
    table = stay_only("isr", 2)
    meta = dataclasses.replace(table.meta, env_config={"goal_reward": 1.0, "freeze_on_goal": True})
    env = parallel_env("gridworld", layout="isr", agents=2)
    check_shield_fits_env(CountingShield(table, meta), env)


def test_a_new_shields_meta_records_the_envs_id_layout_text_and_config() -> None:
    env = parallel_env("gridworld", layout="isr", agents=2)
    meta = shield_meta_for_env(env, {"hidden": [8], "posact": "softplus"})
    assert (meta.env_id, meta.layout, meta.agents, meta.num_actions) == ("gridworld", "isr", 2, 5)
    assert meta.layout_text == load_layout("isr").text
    assert meta.env_config["freeze_on_goal"] is True
    assert meta.obs_dim == env.observation_space("agent_0").shape[0]


def test_a_foreign_pettingzoo_env_is_checked_by_shapes_only() -> None:
    inner: Any = parallel_env("gridworld", layout="isr", agents=2)

    class Foreign:
        """A PettingZoo-like env that is not one of shieldkit's (no ``vec_env``)."""

        possible_agents = inner.possible_agents
        metadata: ClassVar[dict[str, str]] = {"name": "foreign_v0"}

        def observation_space(self, agent: str) -> Any:
            return inner.observation_space(agent)

        def action_space(self, agent: str) -> Any:
            return inner.action_space(agent)

    check_shield_fits_env(stay_only("isr", 2), Foreign())  # type: ignore[arg-type]
    assert shield_meta_for_env(Foreign(), {"hidden": [8]}).env_id == "foreign_v0"  # type: ignore[arg-type]


def test_an_overcooked_shield_for_another_kitchen_is_refused_even_when_the_shapes_agree() -> None:
    env = parallel_env("overcooked", layout="cramped_room")
    obs_dim = env.observation_space("agent_0").shape[0]
    meta = dataclasses.replace(
        stay_only("isr", 2).meta,
        env_id="overcooked",
        layout="coordination_ring",
        layout_text=None,
        num_actions=6,
        obs_dim=obs_dim,
    )
    with pytest.raises(ShieldFileError, match="layout 'coordination_ring', not this environment"):
        check_shield_fits_env(CountingShield(stay_only("isr", 2), meta), env)


def test_the_unreleased_old_names_are_gone() -> None:
    import importlib

    from shieldkit.envs import pettingzoo_env

    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("shieldkit.wrappers")
    assert not hasattr(pettingzoo_env, "ShieldkitParallelEnv")


def test_a_table_file_without_env_config_is_refused_where_agents_on_goals_move(
    tmp_path: Path,
) -> None:
    path = stay_only("isr", 2).save(tmp_path / "table.json")
    raw = json.loads(path.read_text())
    raw.pop("env_config", None)  # as written before tables recorded their env config
    path.write_text(json.dumps(raw))
    env = parallel_env("gridworld", layout="isr", agents=2, freeze_on_goal=False)
    with pytest.raises(ShieldFileError, match=r"freeze_on_goal=true, not false \(make the env"):
        ShieldedParallelEnv(env, load_shield(path))


def test_a_table_made_for_moving_agents_on_goals_fits_only_such_an_env(tmp_path: Path) -> None:
    table = TableShield.from_function(
        "isr", 2, lambda p: [[0], [0]], states=np.zeros((0, 2, 2)),
        env_config={"freeze_on_goal": False},
    )  # fmt: skip
    shield = load_shield(table.save(tmp_path / "table.json"))
    ShieldedParallelEnv(
        parallel_env("gridworld", layout="isr", agents=2, freeze_on_goal=False), shield
    )
    with pytest.raises(ShieldFileError, match="freeze_on_goal=false, not true"):
        ShieldedParallelEnv(parallel_env("gridworld", layout="isr", agents=2), shield)
