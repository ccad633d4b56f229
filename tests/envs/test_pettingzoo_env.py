"""``VecParallelEnv`` (``shieldkit.envs.pettingzoo_env``): the PettingZoo view of every
shieldkit environment passes PettingZoo's API and seed tests, flags unsafe steps, ends the
episode with the terminal observation, and appends the agent index only when asked."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import parallel_api_test, parallel_seed_test

from shieldkit.envs import parallel_env

STAY, UP, DOWN, LEFT, RIGHT = range(5)

VIEWS: list[tuple[str, dict[str, Any], int]] = [
    ("gridworld", {"layout": "isr", "agents": 2}, 300),
    ("gridworld", {"layout": "isr", "agents": 3}, 100),
    ("overcooked", {"layout": "cramped_room", "agents": 2}, 100),
    ("fleet", {"layout": "random-10-10-20", "agents": 4, "obs_radius": 2, "horizon": 50}, 60),
]


@pytest.mark.parametrize(("env_id", "kwargs", "cycles"), VIEWS, ids=lambda v: str(v))
def test_the_pettingzoo_view_passes_the_api_and_seed_tests(
    env_id: str, kwargs: dict[str, Any], cycles: int
) -> None:
    parallel_api_test(parallel_env(env_id, **kwargs), num_cycles=cycles)
    parallel_seed_test(lambda: parallel_env(env_id, **kwargs))


def test_the_pettingzoo_view_flags_unsafe_steps_and_ends_the_episode() -> None:
    env = parallel_env("gridworld", layout=None, agents=2)
    env.reset(seed=0)
    env.vec_env.place(np.array([[[1, 1], [1, 2]]]))
    _, rewards, terms, _, infos = env.step({"agent_0": RIGHT, "agent_1": LEFT})
    assert infos["agent_0"]["unsafe"] and terms["agent_1"] and rewards["agent_0"] == -100.0
    assert env.agents == []
    with pytest.raises(RuntimeError, match="call reset"):
        env.step({"agent_0": STAY, "agent_1": STAY})


def test_the_last_observation_is_the_terminal_one_not_the_next_episodes_start() -> None:
    env = parallel_env("gridworld", layout="isr", agents=2, horizon=3)
    start, _ = env.reset(seed=0)
    for _ in range(3):
        obs, rewards, _, truncs, _ = env.step(dict.fromkeys(env.agents, STAY))
    assert all(truncs.values()) and env.agents == []
    assert len(set(rewards.values())) == 1  # the team reward, to every agent
    # Everyone stayed: the terminal observation is the start's, and the batched env has reset.
    assert all(np.array_equal(obs[a], start[a]) for a in start)
    assert env.vec_env.state().shape == (1, env.state().shape[0])


def test_the_spaces_are_uint8_boxes_and_discrete_actions_the_same_object_each_call() -> None:
    env = parallel_env("gridworld", layout="isr", agents=2)
    box = env.observation_space("agent_0")
    assert isinstance(box, spaces.Box) and box.dtype == np.uint8
    assert box.shape == (env.vec_env.obs_dim,) and box is env.observation_space("agent_1")
    assert env.action_space("agent_0") == spaces.Discrete(5)
    kitchen = parallel_env("overcooked", layout="cramped_room", agents=2)
    assert kitchen.observation_space("agent_0").high.max() == 255


def test_agent_id_appends_the_one_hot_index_and_nothing_else() -> None:
    plain = parallel_env("gridworld", layout="isr", agents=3)
    tagged = parallel_env("gridworld", layout="isr", agents=3, agent_id=True)
    a, _ = plain.reset(seed=4)
    b, _ = tagged.reset(seed=4)
    assert tagged.agent_id_size == 3 and plain.agent_id_size == 0
    for i, agent in enumerate(plain.possible_agents):
        assert np.array_equal(b[agent][:-3], a[agent])
        assert np.array_equal(b[agent][-3:], np.eye(3, dtype=np.uint8)[i])
    assert tagged.observation_space("agent_0").shape == (plain.vec_env.obs_dim + 3,)


def test_a_missing_action_and_an_unknown_render_mode_are_value_errors() -> None:
    env = parallel_env("gridworld", layout="isr", agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action for agent_1"):
        env.step({"agent_0": STAY})
    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array'"):
        parallel_env("gridworld", render_mode="human")
    assert env.render() is None
    picture = parallel_env("gridworld", layout="isr", agents=2, render_mode="rgb_array")
    picture.reset(seed=0)
    frame = picture.render()
    assert frame is not None and frame.ndim == 3 and frame.dtype == np.uint8
