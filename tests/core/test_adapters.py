"""The PettingZoo adapters: ``shieldkit.env``, ``agent_id``, ``action_masks()``,
``allow_all``, per-episode ``shield_overrides`` and the exported ``table_shield_from_dict``."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test

import shieldkit
from shieldkit.adapters import AECRewardTimingWarning
from shieldkit.envs import parallel_env
from shieldkit.envs.gridworld import NUM_ACTIONS, load_layout
from shieldkit.masking import ShieldedParallelEnv, allow_all
from shieldkit.table import TableShield
from shieldkit.verify.permissive import most_permissive_table

ISR = load_layout("isr")


def only_stay_for_agent_1() -> TableShield:
    default = np.ones((2, NUM_ACTIONS), dtype=bool)
    default[1, 1:] = False
    return TableShield(ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), default)


def test_shieldkit_env_is_a_masked_aec_env_that_passes_pettingzoos_api_test() -> None:
    with pytest.warns(AECRewardTimingWarning, match="previous joint step"):
        import shieldkit.adapters

        shieldkit.adapters._warned = False
        env = shieldkit.env("gridworld", most_permissive_table(ISR, 2), agents=2)
    api_test(env, num_cycles=30)
    env.reset(seed=0)
    observation = env.observe(env.agent_selection)
    assert observation["action_mask"].dtype == np.int8 and observation["action_mask"].any()


def test_agent_id_appends_the_one_hot_index_and_leaves_a_certified_shields_masks_unchanged() -> (
    None
):
    shield = most_permissive_table(ISR, 2)
    plain = ShieldedParallelEnv(parallel_env("gridworld", agents=2), shield)
    tagged = ShieldedParallelEnv(parallel_env("gridworld", agents=2, agent_id=True), shield)
    rng = np.random.default_rng(0)
    a, _ = plain.reset(seed=0)
    b, _ = tagged.reset(seed=0)
    for _ in range(100):
        if not plain.agents:
            a, _ = plain.reset()
            b, _ = tagged.reset()
        for i, agent in enumerate(plain.possible_agents):
            assert np.array_equal(b[agent]["observation"][:-2], a[agent]["observation"])
            assert b[agent]["observation"][-2:].tolist() == np.eye(2)[i].tolist()
            assert np.array_equal(b[agent]["action_mask"], a[agent]["action_mask"])
        actions = {x: int(rng.choice(np.flatnonzero(a[x]["action_mask"]))) for x in plain.agents}
        a, *_ = plain.step(actions)
        b, *_ = tagged.step(actions)
    parallel_api_test(tagged, num_cycles=20)


def test_action_masks_are_the_agents_allowed_sets_as_a_bool_array() -> None:
    env = ShieldedParallelEnv(parallel_env("gridworld", agents=2), only_stay_for_agent_1())
    with pytest.raises(RuntimeError, match="reset"):
        env.action_masks()
    obs, _ = env.reset(seed=0)
    masks = env.action_masks()
    assert masks.dtype == np.bool_ and masks.shape == (2, NUM_ACTIONS)
    assert masks.tolist() == [[True] * 5, [True, False, False, False, False]]
    assert np.array_equal(masks[1], obs["agent_1"]["action_mask"].astype(bool))


def test_allow_all_is_the_unshielded_baseline_with_the_same_interface() -> None:
    for env in (allow_all(parallel_env("gridworld", agents=2)),
                allow_all(parallel_env("gridworld", agents=3, agent_id=True))):  # fmt: skip
        obs, _ = env.reset(seed=1)
        assert env.action_masks().all()
        assert set(obs["agent_0"]) == {"observation", "action_mask"}
        parallel_api_test(env, num_cycles=20)


def test_shield_overrides_count_per_episode_and_the_total_over_the_lifetime() -> None:
    env = ShieldedParallelEnv(
        parallel_env("gridworld", agents=2), only_stay_for_agent_1(), enforce=True
    )
    env.reset(seed=0)
    _, _, _, _, infos = env.step({"agent_0": 0, "agent_1": 4})
    _, _, _, _, infos = env.step({"agent_0": 0, "agent_1": 4})
    assert infos["agent_1"]["shield_overrides"] == 2
    env.reset(seed=1)
    _, _, _, _, infos = env.step({"agent_0": 0, "agent_1": 3})
    assert infos["agent_1"]["shield_overrides"] == 1
    assert infos["agent_1"]["shield_overrides_total"] == 3 == env.shield_overrides_total


def test_table_shield_from_dict_is_exported() -> None:
    raw = {"format": "shieldkit.table/1", "env": "gridworld", "layout": "isr", "agents": 2,
           "default": "all", "states": []}  # fmt: skip
    shield = shieldkit.table_shield_from_dict(raw)
    assert shield.meta.agents == 2 and "table_shield_from_dict" in shieldkit.__all__
