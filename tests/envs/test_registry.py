"""``shieldkit.envs.make`` (``envs.registry``): every environment by id, its arguments, and
each bad argument refused with a ValueError that names what is known."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shieldkit.envs import ENV_IDS, env_spec, make
from shieldkit.envs.base import VecEnv
from shieldkit.envs.registry import make as registry_make


def test_the_package_make_is_the_registry_make() -> None:
    assert make is registry_make


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_make_builds_a_vec_env_of_the_asked_batch_size(env_id: str) -> None:
    env = make(env_id, num_envs=3, seed=0)
    assert isinstance(env, VecEnv) and env.env_id == env_id and env.num_envs == 3
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, env.num_agents, env.obs_dim) and obs.dtype == np.uint8
    assert env.state().shape == (3, env.state_dim)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_the_same_seed_makes_the_same_episode_and_another_seed_another(env_id: str) -> None:
    def rollout(seed: int) -> np.ndarray:
        env = make(env_id, num_envs=2, seed=seed)
        first, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        frames = [first]
        for _ in range(5):
            actions = rng.integers(0, env.num_actions, (2, env.num_agents))
            frames.append(env.step(actions)[0])
        return np.stack(frames)

    assert np.array_equal(rollout(4), rollout(4))
    if env_id != "overcooked":  # Overcooked starts from its layout's fixed cells, unseeded.
        assert not np.array_equal(rollout(4), rollout(5))


def test_make_passes_the_layout_and_the_agent_count_to_the_env() -> None:
    env = make("gridworld", layout="isr", agents=3, num_envs=1, seed=0)
    assert (env.layout_name, env.num_agents) == ("isr", 3)
    assert make("gridworld", seed=0).num_agents == env_spec("gridworld").default_agents


def test_make_reads_a_layout_file_by_its_path(tmp_path: Path) -> None:
    path = tmp_path / "tiny.txt"
    path.write_text("....\n.#..\n0.1.\n....\n")
    env = make("gridworld", layout=path, num_envs=2, seed=0)
    assert env.num_agents == 2 and str(path) in env.layout_name


def test_an_unknown_environment_is_one_error_naming_the_known_ones() -> None:
    with pytest.raises(ValueError, match="known environments are gridworld, overcooked, fleet"):
        make("chess")
    with pytest.raises(ValueError, match="unknown environment 'chess'"):
        env_spec("chess")


def test_a_spec_passes_overrides_to_its_config_and_refuses_unknown_ones() -> None:
    env = make("gridworld", num_envs=1, seed=0, unsafe_reward=-7.0)
    assert env.config.unsafe_reward == -7.0  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="unknown gridworld option"):
        make("gridworld", loudness=3)


@pytest.mark.parametrize(
    ("env_id", "kwargs", "needle"),
    [
        ("gridworld", {"layout": "nosuch"}, "known layouts are"),
        ("overcooked", {"layout": "nosuch"}, "known layouts are"),
        ("gridworld", {"layout": "isr", "agents": 9}, "supports 1 to 4 agents"),
        ("gridworld", {"layout": "isr", "agents": 0}, "supports 1 to 4 agents"),
    ],
)
def test_a_bad_layout_or_agent_count_is_a_value_error_saying_what_is_known(
    env_id: str, kwargs: dict[str, object], needle: str
) -> None:
    with pytest.raises(ValueError, match=needle):
        make(env_id, **kwargs)  # type: ignore[arg-type]
