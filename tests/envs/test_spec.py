"""One record per environment: every EnvSpec builds its env, and what it says is what the env
and the rest of shieldkit use."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from shieldkit.envs import ENV_IDS, ENV_SPECS, EnvSpec, env_spec, fleet, gridworld, make, overcooked
from shieldkit.envs.spec import TRAINABLE_ENV_IDS


def test_every_environment_has_one_record_under_its_own_id() -> None:
    assert ENV_IDS == ("gridworld", "overcooked", "fleet") == tuple(ENV_SPECS)
    assert TRAINABLE_ENV_IDS == ("gridworld", "overcooked")
    for env_id, spec in ENV_SPECS.items():
        assert isinstance(spec, EnvSpec) and spec.id == env_id and env_spec(env_id) is spec
        assert dataclasses.is_dataclass(spec.config_class)
        with pytest.raises(dataclasses.FrozenInstanceError):
            spec.id = "other"  # type: ignore[misc]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_a_spec_builds_its_env_with_its_defaults_and_its_action_names(env_id: str) -> None:
    spec = env_spec(env_id)
    env = make(env_id, num_envs=2, seed=0)
    assert env.env_id == env_id
    assert env.layout_name == spec.default_layout and env.num_agents == spec.default_agents
    assert env.num_actions == spec.num_actions == len(spec.action_names)
    obs, _ = env.reset(seed=0)
    assert int(obs.max()) <= spec.obs_high
    joint = spec.joint_actions(env.num_agents if env.num_agents <= 3 else 2)
    assert len(np.unique(joint, axis=0)) == len(joint) == spec.num_actions ** joint.shape[1]


def test_the_records_repeat_the_modules_own_facts() -> None:
    assert ENV_SPECS["gridworld"].action_names == gridworld.ACTION_NAMES
    assert ENV_SPECS["overcooked"].action_names == overcooked.ACTION_NAMES
    assert ENV_SPECS["fleet"].action_names == fleet.ACTION_NAMES == gridworld.ACTION_NAMES
    assert ENV_SPECS["gridworld"].config_class is gridworld.GridworldConfig
    assert ENV_SPECS["overcooked"].config_class is overcooked.OvercookedConfig
    assert ENV_SPECS["fleet"].config_class is fleet.FleetConfig
    assert (ENV_SPECS["gridworld"].default_layout, ENV_SPECS["overcooked"].default_layout) == (
        "isr",
        "cramped_room",
    )


def test_verification_reads_action_names_and_coordinates_from_the_records() -> None:
    from shieldkit.verify.results import action_names, coordinates, describe_joint_action

    for env_id, spec in ENV_SPECS.items():
        assert action_names(env_id) == spec.action_names
        assert coordinates(env_id) == spec.coordinates
    assert coordinates("overcooked") == "(x, y)" and coordinates("gridworld") == "(row, col)"
    assert describe_joint_action("overcooked", (5, 4)) == "agent 0 interact, agent 1 stay"
    assert describe_joint_action("gridworld", (0, 1)) == "agent 0 stay, agent 1 up"
    assert describe_joint_action("chess", (0, 1)) == "agent 0 0, agent 1 1"


def test_the_training_config_reads_its_environments_from_the_records() -> None:
    from shieldkit.config import TrainConfig
    from shieldkit.errors import ShieldkitError

    for env_id in TRAINABLE_ENV_IDS:
        config = TrainConfig(env=env_id)
        assert config.resolved_layout == ENV_SPECS[env_id].default_layout
    with pytest.raises(ShieldkitError, match="environments: gridworld, overcooked"):
        TrainConfig(env="fleet")
