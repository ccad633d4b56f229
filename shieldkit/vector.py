"""``ShieldedVecEnv``: B shieldkit environments as one Gymnasium ``VectorEnv`` of B * K agent
slots, shielded with one shield evaluation per step for all of them.

Parameter-sharing learners (sb3-contrib MaskablePPO, Tianshou's DQN) see each agent of each
environment as one sub-environment: slot ``b * K + i`` is agent i of environment b. The B
environments are one batched numpy object (``shieldkit.envs.make(..., num_envs=B)``), and the
shield is called once per step on all observations ``[B, K, obs_dim]``, not once per
environment, which is what made ``ShieldedParallelEnv`` cost 4x per step.

- ``action_masks()`` -> bool ``[B * K, A]``: H_i(s) of every slot (sb3-contrib's convention).
- ``step(actions [B * K])`` -> obs ``[B * K, obs_dim (+ K)]`` uint8, rewards ``[B * K]`` (the
  team reward, to every agent), terminations, truncations ``[B * K]`` and infos with
  ``unsafe``, ``final_obs`` (same-step auto-reset, ``AutoresetMode.SAME_STEP``), and with
  ``enforce`` ``shield_overridden`` ``[B * K]``.
- ``shield=None`` is the unshielded baseline with the same interface (every action allowed).
- ``agent_id=True`` appends the one-hot agent index to each observation, so a shared policy
  can tell the agents apart; the shield still reads the observation without it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from shieldkit.envs.registry import make
from shieldkit.envs.spec import env_spec
from shieldkit.shield_meta import Shield


class ShieldedVecEnv(VectorEnv):
    """``num_envs`` environments of ``make(env_id, **kwargs)``, K agent slots each, masked by
    ``shield`` (None: unshielded). ``enforce``: replace a disallowed action by the allowed one
    with the highest safety value (counted in ``infos["shield_overridden"]``).

    Raises ShieldFileError when the shield does not fit the environment (the same check as
    ``ShieldedParallelEnv``: K, observation size, actions, env id, layout, env settings).
    """

    def __init__(
        self,
        env_id: str = "gridworld",
        shield: Shield | None = None,
        num_envs: int = 64,
        seed: int | None = None,
        agent_id: bool = False,
        enforce: bool = False,
        **kwargs: Any,
    ) -> None:
        self.vec_env = make(env_id, num_envs=num_envs, seed=seed, **kwargs)
        """The batched environment (B = ``num_envs``)."""
        if shield is not None:
            from shieldkit.envs import parallel_env
            from shieldkit.masking import check_shield_fits_env

            # A local-view shield reads any K: present it as this batch's K-agent shield.
            bind_env = getattr(shield, "bind_env", None)
            if callable(bind_env):
                shield = bind_env(self.vec_env)
            check_shield_fits_env(shield, parallel_env(env_id, **kwargs))
        self.shield = shield
        self.enforce = enforce
        self.agent_id = agent_id
        vec = self.vec_env
        self.envs, self.agents = vec.num_envs, vec.num_agents
        self.num_envs = self.envs * self.agents
        self._threshold = 0.5 if shield is None else float(shield.meta.threshold)
        high = env_spec(env_id).obs_high
        width = vec.obs_dim + (self.agents if agent_id else 0)
        self.single_observation_space = spaces.Box(0, high, (width,), dtype=np.uint8)
        self.single_action_space = spaces.Discrete(vec.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}
        self._ids = np.broadcast_to(
            np.eye(self.agents, dtype=np.uint8), (self.envs, self.agents, self.agents)
        )
        self._safety = np.ones((self.envs, self.agents, vec.num_actions), dtype=np.float32)
        self._allowed = np.ones((self.envs, self.agents, vec.num_actions), dtype=bool)
        self.shield_calls = 0
        """How many times the shield was evaluated (once per reset and step)."""

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        """Evaluate the shield on ``obs`` [B, K, obs_dim] once; the slots' observations."""
        if self.shield is not None:
            self._safety = np.asarray(self.shield.safety(obs), dtype=np.float32)
            self._allowed = self._safety > self._threshold
            self.shield_calls += 1
        return self._flat(obs)

    def _flat(self, obs: np.ndarray) -> np.ndarray:
        if self.agent_id:
            obs = np.concatenate([obs, self._ids], axis=-1)
        return obs.reshape(self.num_envs, -1)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every environment; observations ``[B * K, obs_dim (+ K)]``."""
        obs, _ = self.vec_env.reset(seed=seed)
        return self._observe(obs), {}

    def action_masks(self) -> np.ndarray:
        """H_i(s) of every slot, bool ``[B * K, A]`` (all True without a shield)."""
        out: np.ndarray = self._allowed.reshape(self.num_envs, -1).copy()
        return out

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One step of every environment with ``actions`` ``[B * K]`` (slot b * K + i)."""
        joint = np.asarray(actions).reshape(self.envs, self.agents)
        overridden = np.zeros((self.envs, self.agents), dtype=bool)
        if self.enforce and self.shield is not None:
            joint = joint.astype(np.int64)
            chosen = np.take_along_axis(self._allowed, joint[..., None], axis=-1)[..., 0]
            overridden = ~chosen
            best = np.where(self._allowed, self._safety, -np.inf).argmax(axis=-1)
            joint = np.where(overridden, best, joint)
        obs, reward, terminated, truncated, info = self.vec_env.step(joint)
        k = self.agents
        infos = {
            "unsafe": np.repeat(info["unsafe"], k),
            "final_obs": self._flat(info["final_obs"]),
            "shield_overridden": overridden.reshape(-1),
        }
        return (
            self._observe(obs),
            np.repeat(reward, k).astype(np.float32),
            np.repeat(terminated, k),
            np.repeat(truncated, k),
            infos,
        )

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release."""
