"""A shield as a PettingZoo ``action_mask``: pre-posed shielding for any mask-aware learner.

``ShieldedParallelEnv(env, shield)`` wraps a PettingZoo ``ParallelEnv`` whose agents all see
observations of the shape the shield was trained on. Each agent's observation becomes the
PettingZoo convention ``{"observation": obs, "action_mask": uint8[A]}`` with the mask set to
the agent's allowed set H_i(s) (Section 2.4: the shield provides the actions an agent may
take; the learner renormalises its policy over them). With ``enforce=True`` a disallowed action
is replaced by the allowed action with the highest safety value and counted in
``infos[agent]["shield_overrides"]`` — a safety net for learners that ignore the mask.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from shieldkit.shield_io import Shield


class ShieldedParallelEnv(ParallelEnv):
    """``env`` with the shield's allowed sets as ``action_mask`` in every observation."""

    def __init__(self, env: ParallelEnv, shield: Shield, enforce: bool = False) -> None:
        self.env = env
        self.shield = shield
        self.enforce = enforce
        self.possible_agents = list(env.possible_agents)
        self.agents: list[str] = []
        self.metadata = getattr(env, "metadata", {})
        self.render_mode = getattr(env, "render_mode", None)
        meta = shield.meta
        if meta.agents != len(self.possible_agents):
            raise ValueError(
                f"the shield is for {meta.agents} agents, the environment has "
                f"{len(self.possible_agents)}"
            )
        for agent in self.possible_agents:
            shape = env.observation_space(agent).shape
            if shape != (meta.obs_dim,):
                raise ValueError(
                    f"the shield expects observations of shape ({meta.obs_dim},), "
                    f"{agent} has {shape}"
                )
        self._spaces = {
            a: spaces.Dict(
                {
                    "observation": env.observation_space(a),
                    "action_mask": spaces.Box(0, 1, (meta.num_actions,), dtype=np.int8),
                }
            )
            for a in self.possible_agents
        }
        self._last: dict[str, np.ndarray] = {}
        self._overrides = 0

    def observation_space(self, agent: str) -> spaces.Space:
        """``Dict(observation=..., action_mask=Box(0, 1, (A,), int8))``."""
        return self._spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """The wrapped environment's action space."""
        return self.env.action_space(agent)

    def _mask(self, obs: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        """Evaluate the shield once on all agents' observations: ``[1, K, obs_dim]``."""
        if not obs:
            return {}
        batch = np.stack([obs[a] for a in self.possible_agents])[None]
        safety = self.shield.safety(batch)[0]
        allowed = self.shield.allowed(batch)[0]
        self._last = {a: safety[i] for i, a in enumerate(self.possible_agents)}
        self._allowed = {a: allowed[i] for i, a in enumerate(self.possible_agents)}
        return {
            a: {"observation": obs[a], "action_mask": allowed[i].astype(np.int8)}
            for i, a in enumerate(self.possible_agents)
            if a in obs
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Reset the wrapped env and mask its first observations."""
        obs, infos = self.env.reset(seed=seed, options=options)
        self.agents = list(self.env.agents)
        return self._mask(obs), infos

    def step(self, actions: dict[str, Any]) -> tuple[Any, Any, Any, Any, Any]:
        """Step the wrapped env (replacing disallowed actions when ``enforce``)."""
        overridden = {a: False for a in actions}
        if self.enforce and self._last:
            actions = dict(actions)
            for agent, act in actions.items():
                if not self._allowed[agent][int(act)]:
                    score = np.where(self._allowed[agent], self._last[agent], -np.inf)
                    actions[agent] = int(np.argmax(score))
                    overridden[agent] = True
                    self._overrides += 1
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        self.agents = list(self.env.agents)
        for agent in infos:
            infos[agent] = {
                **infos[agent],
                "shield_overridden": overridden.get(agent, False),
                "shield_overrides": self._overrides,
            }
        return self._mask(obs), rewards, terms, truncs, infos

    def render(self) -> Any:
        """The wrapped env's render."""
        return self.env.render()

    def close(self) -> None:
        """Close the wrapped env."""
        self.env.close()

    def state(self) -> np.ndarray:
        """The wrapped env's global state."""
        return self.env.state()
