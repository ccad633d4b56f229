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
- ``memo`` (on by default for gridworlds of at most ``MEMO_MAX_STATES`` position tuples): a
  gridworld observation is a function of the agents' cells, so the shield's values are too; a
  ``StateMemo`` keeps them per state, and each step evaluates the shield only on the states
  it has not seen (the same floats as evaluating them in the step's batch: for a shield whose
  rows are batch independent, which ``shieldkit.testing.check_shield`` checks).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from shieldkit.envs.gridworld import GridworldVecEnv
from shieldkit.envs.registry import make
from shieldkit.envs.spec import env_spec
from shieldkit.shield_meta import Shield

MEMO_MAX_STATES = 4_000_000
"""Largest number of position tuples F^K (F floor cells) for which ``memo=None`` turns the
per-state memo on: its index is 4 bytes per tuple (16 MB here; ISR K = 4 is 3.4 million)."""


class StateMemo:
    """A shield's safety values and allowed sets per gridworld state, filled lazily.

    States are keyed densely by their floor-cell indices, sum_i c_i F^i over F floor cells,
    so a lookup is one gather; ``slot`` int32 ``[F^K]`` says where a state's values are (-1:
    not seen yet), and the values grow in rows as new states come.
    """

    def __init__(self, vec: GridworldVecEnv, threshold: float) -> None:
        layout, k = vec.layout, vec.num_agents
        floor = layout.floor_cells
        self.floor_of = np.full(layout.height * layout.width, -1, dtype=np.int64)
        """int ``[H * W]``: the floor index of each flat cell (-1 on walls)."""
        self.floor_of[floor[:, 0] * layout.width + floor[:, 1]] = np.arange(len(floor))
        self.weights = len(floor) ** np.arange(k, dtype=np.int64)
        """int ``[K]``: F^i, the weight of agent i's floor index in a key."""
        self.slot = np.full(len(floor) ** k, -1, dtype=np.int32)
        """int32 ``[F^K]``: the row of each key's values (-1: not evaluated yet)."""
        self.threshold = threshold
        """t: allowed = safety > t."""
        self.safety = np.empty((0, k, vec.num_actions), dtype=np.float32)
        """float32 ``[capacity, K, A]``: F_i of the seen states, by row."""
        self.allowed = np.empty((0, k, vec.num_actions), dtype=bool)
        """bool ``[capacity, K, A]``: H_i of the seen states, by row."""
        self.size = 0
        """Rows in use: the number of distinct states evaluated."""

    @staticmethod
    def fits(vec: Any) -> bool:
        """Whether ``vec`` is a gridworld whose F^K is at most ``MEMO_MAX_STATES``."""
        if not isinstance(vec, GridworldVecEnv):
            return False
        return bool(len(vec.layout.floor_cells) ** vec.num_agents <= MEMO_MAX_STATES)

    def _grow(self, rows: int) -> None:
        capacity = max(2 * len(self.safety), self.size + rows, 1024)
        safety = np.empty((capacity, *self.safety.shape[1:]), dtype=np.float32)
        allowed = np.empty((capacity, *self.allowed.shape[1:]), dtype=bool)
        safety[: self.size] = self.safety[: self.size]
        allowed[: self.size] = self.allowed[: self.size]
        self.safety, self.allowed = safety, allowed

    def lookup(
        self, cells: np.ndarray, obs: np.ndarray, evaluate: Any
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """``(safety [B, K, A], allowed [B, K, A], evaluated)`` of the states at ``cells``
        (flat cell indices int ``[B, K]``) whose observations are ``obs`` ``[B, K, D]``;
        ``evaluate(obs [n, K, D]) -> [n, K, A]`` is called once, on the unseen states only
        (each once), and ``evaluated`` says whether it was."""
        key = (self.floor_of[cells] * self.weights).sum(axis=1)
        slot = self.slot[key]
        new = slot < 0
        evaluated = bool(new.any())
        if evaluated:
            fresh, first = np.unique(key[new], return_index=True)
            values = np.asarray(evaluate(obs[np.flatnonzero(new)[first]]), dtype=np.float32)
            if self.size + len(fresh) > len(self.safety):
                self._grow(len(fresh))
            rows = np.arange(self.size, self.size + len(fresh))
            self.safety[rows] = values
            self.allowed[rows] = values > self.threshold
            self.slot[fresh] = rows
            self.size += len(fresh)
            slot = self.slot[key]
        return self.safety[slot], self.allowed[slot], evaluated


class ShieldedVecEnv(VectorEnv):
    """``num_envs`` environments of ``make(env_id, **kwargs)``, K agent slots each, masked by
    ``shield`` (None: unshielded). ``enforce``: replace a disallowed action by the allowed one
    with the highest safety value (counted in ``infos["shield_overridden"]``). ``memo``: keep
    the shield's values per state (``StateMemo``; None: on for a gridworld of at most
    ``MEMO_MAX_STATES`` position tuples, off otherwise; True where it does not fit is refused).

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
        memo: bool | None = None,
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
        """How many times the shield was evaluated (once per reset and step; with the memo,
        only on the resets and steps that reach a state not seen before)."""
        fits = StateMemo.fits(vec)
        if memo and not fits:
            raise ValueError(
                "memo=True needs a gridworld of at most "
                f"{MEMO_MAX_STATES:,} position tuples; use memo=False or None"
            )
        use = fits if memo is None else memo
        self.memo: StateMemo | None = None
        """The per-state memo of the shield's values (None: the shield runs every step)."""
        self._grid: GridworldVecEnv | None = None
        if use and shield is not None and isinstance(vec, GridworldVecEnv):
            self.memo, self._grid = StateMemo(vec, self._threshold), vec

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        """Evaluate the shield on ``obs`` [B, K, obs_dim] once; the slots' observations."""
        if self.memo is not None and self._grid is not None and self.shield is not None:
            self._safety, self._allowed, evaluated = self.memo.lookup(
                self._grid.cells, obs, self.shield.safety
            )
            self.shield_calls += evaluated
        elif self.shield is not None:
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
