"""``VecParallelEnv``: the PettingZoo ``ParallelEnv`` view of one shieldkit environment (a
``VecEnv`` of ``num_envs = 1``); ``shieldkit.masking.ShieldedParallelEnv`` adds a shield's
action masks to it, or to any other ``ParallelEnv``.

Agents are named ``agent_0 .. agent_{K-1}``. Observations are the agent's flattened uint8
observation (a gymnasium ``Box``), actions are ``Discrete(A)``. The team reward goes to every
agent. ``infos[agent]["unsafe"]`` carries the ground-truth safety flag of the step just taken.
When the episode ends every agent is removed (PettingZoo's convention) and the terminal
observation is returned; the next ``reset`` starts a new episode. Same seed, same trajectory.

Every gridworld agent sees the same observation (the state is fully observable), so a policy
shared by all agents cannot tell them apart; ``agent_id=True`` appends the one-hot agent index
(K entries) to each agent's observation. ``ShieldedParallelEnv`` strips it again before the
shield reads the observation (``agent_id_size``), so a shield's masks do not change.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from shieldkit.envs.registry import make
from shieldkit.envs.spec import env_spec


class VecParallelEnv(ParallelEnv):
    """One environment of ``shieldkit.envs.make(env_id, ...)`` with the PettingZoo parallel API."""

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"],
        "name": "shieldkit_v0",
        "is_parallelizable": True,
    }

    def __init__(
        self,
        env_id: str,
        render_mode: str | None = None,
        agent_id: bool = False,
        **kwargs: Any,
    ) -> None:
        """``agent_id``: append the one-hot agent index to every observation."""
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        kwargs.pop("num_envs", None)
        self._env = make(env_id, num_envs=1, **kwargs)
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(self._env.num_agents)]
        self.agents: list[str] = []
        self.agent_id_size = self._env.num_agents if agent_id else 0
        """Trailing observation entries that are the agent index, not the environment's."""
        self._ids = np.eye(self._env.num_agents, dtype=np.uint8)
        high = env_spec(env_id).obs_high
        width = self._env.obs_dim + self.agent_id_size
        self._obs_space = spaces.Box(0, high, (width,), dtype=np.uint8)
        self._act_space = spaces.Discrete(self._env.num_actions)

    @property
    def vec_env(self) -> Any:
        """The underlying batched environment (``num_envs == 1``)."""
        return self._env

    @functools.cache  # noqa: B019 - spaces must be the same object each call
    def observation_space(self, agent: str) -> spaces.Space:
        """``Box(0, high, (obs_dim (+ K with agent_id),), uint8)`` for every agent."""
        return self._obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        """``Discrete(A)`` for every agent."""
        return self._act_space

    def _split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        if self.agent_id_size:
            return {
                a: np.concatenate([obs[0, i], self._ids[i]])
                for i, a in enumerate(self.possible_agents)
            }
        return {a: obs[0, i].copy() for i, a in enumerate(self.possible_agents)}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode; ``seed`` makes it (and what follows) reproducible."""
        if seed is not None:
            obs, _ = self._env.reset(seed=seed)
            for i, agent in enumerate(self.possible_agents):
                self.action_space(agent).seed(seed + i)
        else:
            obs, _ = self._env.reset()
        self.agents = list(self.possible_agents)
        return self._split(obs), {a: {} for a in self.agents}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Step with one action per live agent (a missing agent is a ``ValueError``)."""
        if not self.agents:
            raise RuntimeError("the episode is over: call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {missing[0]}")
        joint = np.array([[int(actions[a]) for a in self.possible_agents]], dtype=np.int64)
        _, reward, term, trunc, info = self._env.step(joint)
        # Use the terminal observation, not the auto-reset one, when the episode ended.
        obs = self._split(info["final_obs"])
        r = float(reward[0])
        flags = {"unsafe": bool(info["unsafe"][0])}
        rewards = {a: r for a in self.agents}
        terms = {a: bool(term[0]) for a in self.agents}
        truncs = {a: bool(trunc[0]) for a in self.agents}
        infos = {a: dict(flags) for a in self.agents}
        if term[0] or trunc[0]:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        """The global state ``[state_dim]`` uint8."""
        return self._env.state()[0]

    def render(self) -> np.ndarray | None:
        """An RGB picture when ``render_mode == "rgb_array"``, else None."""
        if self.render_mode is None:
            return None
        return self._env.render(0)

    def close(self) -> None:
        """Nothing to release."""
