"""A shield as a PettingZoo ``action_mask``: pre-posed shielding for any mask-aware learner.

``ShieldedParallelEnv(env, shield)`` wraps a PettingZoo ``ParallelEnv`` whose agents all see
observations of the shape the shield was trained on. Each agent's observation becomes the
PettingZoo convention ``{"observation": obs, "action_mask": int8[A]}`` with the mask set to
the agent's allowed set H_i(s) (Section 2.4: the shield provides the actions an agent may
take; the learner renormalises its policy over them). The shield is evaluated once per step,
on all K observations together; ``action_masks()`` gives the same sets as bool ``[K, A]``
(sb3-contrib's convention). With ``enforce=True`` a disallowed action is replaced by the
allowed action with the highest safety value — a safety net for learners that ignore the mask:
``infos[agent]["shield_overridden"]`` says whether this step's action was replaced,
``infos[agent]["shield_overrides"]`` counts the replacements of the current episode (reset by
``reset()``), ``shield_overrides_total`` those of the wrapper's lifetime. ``allow_all(env)`` is
the unshielded baseline with the same interface (every action allowed). An env whose
observations end in an appended agent index (``VecParallelEnv(agent_id=True)``,
``agent_id_size`` entries) is shielded on the observation without it.

The wrapper refuses a shield made for another environment (``check_shield_fits_env``): K, the
observation shape and the action count always; for shieldkit's own environments
(``shieldkit.envs.parallel_env``) also the environment id, the layout and every recorded
environment setting that changes what is safe (rewards may differ), as ``shieldkit verify``
reads them from the shield file.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from shieldkit.errors import ShieldFileError
from shieldkit.shield_meta import Shield, ShieldMeta, fit_problems

REWARD_ONLY_FIELDS = frozenset(
    {
        # gridworld
        "step_reward",
        "wall_penalty",
        "unsafe_reward",
        "goal_reward",
        # Overcooked
        "placement_in_pot_reward",
        "dish_pickup_reward",
        "soup_pickup_reward",
        "delivery_reward",
        "order_bonus",
        "shaped_reward_coef",
    }
)
"""Environment settings that only change rewards: a shield may be used where they differ."""


def _vec_env(env: Any) -> Any:
    """The batched shieldkit environment behind ``env`` (None for any other PettingZoo env)."""
    vec = getattr(env, "vec_env", None)
    return vec if getattr(vec, "env_id", None) is not None else None


def _config_dict(vec: Any) -> dict[str, Any]:
    """The environment's config as JSON values (as the trainer records it in a shield file)."""
    cfg = getattr(vec, "config", None)
    if cfg is None or not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        return {}
    return dict(json.loads(json.dumps(dataclasses.asdict(cfg), default=str)))


def _same_layout(meta: ShieldMeta, vec: Any) -> bool:
    """Whether the shield's recorded layout is the environment's (grid and goals, not name)."""
    if meta.env_id != "gridworld":
        return meta.layout in (None, vec.layout_name)
    from shieldkit.envs.gridworld import Layout, load_layout

    try:
        if meta.layout_text:
            recorded = Layout.parse(meta.layout_text, meta.layout or "<recorded>")
        else:
            recorded = load_layout(meta.layout or "")
    except ValueError as exc:
        raise ShieldFileError(f"the shield's layout: {exc}") from None
    ours = vec.layout
    k = meta.agents
    return bool(
        recorded.walls.shape == ours.walls.shape
        and (recorded.walls == ours.walls).all()
        and recorded.goals[:k] == ours.goals[:k]
    )


def check_shield_fits_env(shield: Shield, env: ParallelEnv) -> None:
    """ShieldFileError (one line naming every mismatch) unless ``shield`` was made for ``env``.

    Any PettingZoo env: K, each agent's observation shape and action count. shieldkit's own
    PettingZoo views also: the environment id, the layout (walls and goals, compared cell by
    cell, so a different map of the same size is refused) and each recorded environment
    setting outside ``REWARD_ONLY_FIELDS``.
    """
    meta = shield.meta
    agents = list(env.possible_agents)
    problems = fit_problems(meta, agents=len(agents))
    for agent in agents:
        shape = env.observation_space(agent).shape
        if shape != (meta.obs_dim,):
            problems.append(f"observations of shape ({meta.obs_dim},), not {shape} ({agent})")
            break
    for agent in agents:
        n = getattr(env.action_space(agent), "n", None)
        if n is not None and int(n) != meta.num_actions:
            problems.append(f"{meta.num_actions} actions, not {int(n)} ({agent})")
            break
    vec = _vec_env(env)
    fix = ""
    if vec is not None and not problems:
        problems = fit_problems(meta, env_id=vec.env_id)
        if not problems and not _same_layout(meta, vec):
            problems.append(
                f"layout {meta.layout!r}, not this environment's layout {vec.layout_name!r}"
            )
        ours = _config_dict(vec)
        settings = [
            key
            for key, value in sorted(meta.env_config.items())
            if key in ours and key not in REWARD_ONLY_FIELDS and ours[key] != value
        ]
        problems += [
            f"{key}={json.dumps(meta.env_config[key])}, not {json.dumps(ours[key])}"
            for key in settings
        ]
        if settings:
            made = ", ".join(f"{key}={meta.env_config[key]!r}" for key in settings)
            fix = (
                f" (make the environment with {made}, or use a shield made and verified for "
                "this one)"
            )
    if problems:
        raise ShieldFileError(
            f"the shield does not fit this environment: it is for {'; '.join(problems)}{fix}"
        )


def shield_meta_for_env(
    env: ParallelEnv, architecture: dict[str, Any], threshold: float = 0.5
) -> ShieldMeta:
    """The ``ShieldMeta`` of a new shield for ``env`` (agents share one flat observation shape).

    For shieldkit's own environments it records the environment id, layout (with its grid
    text) and config, so ``shieldkit verify`` can check the shield file on its own; for any
    other PettingZoo env the env id is its ``metadata["name"]`` and the global state fed to D
    is the concatenation of the agents' observations.
    """
    agents = list(env.possible_agents)
    obs_dim = int(np.prod(env.observation_space(agents[0]).shape))
    num_actions = int(env.action_space(agents[0]).n)
    vec = _vec_env(env)
    if vec is None:
        name = str(getattr(env, "metadata", {}).get("name", type(env).__name__))
        return ShieldMeta(
            env_id=name,
            layout=None,
            layout_text=None,
            agents=len(agents),
            num_actions=num_actions,
            obs_dim=obs_dim,
            state_dim=obs_dim * len(agents),
            threshold=threshold,
            architecture=architecture,
        )
    return ShieldMeta(
        env_id=vec.env_id,
        layout=vec.layout_name,
        layout_text=getattr(vec.layout, "text", None),
        agents=len(agents),
        num_actions=num_actions,
        obs_dim=obs_dim,
        state_dim=int(vec.state_dim),
        threshold=threshold,
        env_config=_config_dict(vec),
        architecture=architecture,
    )


class _WithoutAgentId:
    """``env`` as the shield sees it: observation spaces without the appended agent index."""

    def __init__(self, env: ParallelEnv, size: int) -> None:
        self._env = env
        self._size = size
        self.possible_agents = list(env.possible_agents)
        self.vec_env = getattr(env, "vec_env", None)

    def observation_space(self, agent: str) -> spaces.Space:
        space = self._env.observation_space(agent)
        shape = (int(space.shape[0]) - self._size,)
        return spaces.Box(0, 1, shape, dtype=np.uint8)

    def action_space(self, agent: str) -> spaces.Space:
        return self._env.action_space(agent)


class AllowAll:
    """The unshielded baseline as a ``Shield``: every action allowed (F_i = 1) everywhere."""

    def __init__(self, meta: ShieldMeta) -> None:
        self._meta = meta

    @property
    def meta(self) -> ShieldMeta:
        """The environment's description (architecture ``{"kind": "allow_all"}``)."""
        return self._meta

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """1.0 for every state, agent and action: [B, K, obs_dim] -> [B, K, A]."""
        obs = np.asarray(obs)
        return np.ones((obs.shape[0], self._meta.agents, self._meta.num_actions), np.float32)

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """Every action: bool [B, K, A], all True."""
        out: np.ndarray = self.safety(obs) > self._meta.threshold
        return out


def allow_all(env: ParallelEnv) -> ShieldedParallelEnv:
    """``env`` wrapped like ``ShieldedParallelEnv`` but with every action allowed: the
    unshielded baseline with the same observations, ``action_mask`` and infos."""
    size = int(getattr(env, "agent_id_size", 0))
    view = _WithoutAgentId(env, size) if size else env
    meta = shield_meta_for_env(view, {"kind": "allow_all"})
    return ShieldedParallelEnv(env, AllowAll(meta))


class ShieldedParallelEnv(ParallelEnv):
    """``env`` with the shield's allowed sets as ``action_mask`` in every observation.

    ``enforce``: replace a disallowed action by the allowed one with the highest safety value
    (see the module docstring for the ``shield_overridden`` / ``shield_overrides`` infos).
    Raises ShieldFileError when the shield was made for another environment
    (``check_shield_fits_env``).
    """

    def __init__(self, env: ParallelEnv, shield: Shield, enforce: bool = False) -> None:
        # A local-view shield reads any K: present it as this env's K-agent shield.
        bind_env = getattr(shield, "bind_env", None)
        if callable(bind_env):
            shield = bind_env(env)
        self._strip = int(getattr(env, "agent_id_size", 0))
        check_shield_fits_env(shield, _WithoutAgentId(env, self._strip) if self._strip else env)
        self.env = env
        self.shield = shield
        self.enforce = enforce
        self.possible_agents = list(env.possible_agents)
        self.agents: list[str] = []
        self.metadata = getattr(env, "metadata", {})
        self.render_mode = getattr(env, "render_mode", None)
        meta = shield.meta
        self._threshold = float(meta.threshold)
        self._spaces = {
            a: spaces.Dict(
                {
                    "observation": env.observation_space(a),
                    "action_mask": spaces.Box(0, 1, (meta.num_actions,), dtype=np.int8),
                }
            )
            for a in self.possible_agents
        }
        self._safety: dict[str, np.ndarray] = {}
        self._allowed: dict[str, np.ndarray] = {}
        self._overrides = 0
        self.shield_overrides_total = 0
        """Actions replaced by ``enforce`` over the wrapper's lifetime."""

    def observation_space(self, agent: str) -> spaces.Space:
        """``Dict(observation=..., action_mask=Box(0, 1, (A,), int8))``."""
        return self._spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """The wrapped environment's action space."""
        return self.env.action_space(agent)

    def _mask(self, obs: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        """One shield evaluation on all agents' observations ``[1, K, obs_dim]``: F_i, then
        H_i = F_i > t (how every shield's ``allowed`` decides, and what verify checks)."""
        if not obs:
            return {}
        end = len(obs[self.possible_agents[0]]) - self._strip
        batch = np.stack([obs[a][:end] for a in self.possible_agents])[None]
        safety = np.asarray(self.shield.safety(batch))[0]
        allowed = safety > self._threshold
        self._safety = {a: safety[i] for i, a in enumerate(self.possible_agents)}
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
        self._overrides = 0
        return self._mask(obs), infos

    def action_masks(self) -> np.ndarray:
        """The current allowed sets H_i(s) of every agent, bool ``[K, A]`` (possible_agents
        order), as sb3-contrib's maskable algorithms read them."""
        if not self._allowed:
            raise RuntimeError("call reset() before action_masks()")
        return np.stack([self._allowed[a] for a in self.possible_agents])

    def step(self, actions: dict[str, Any]) -> tuple[Any, Any, Any, Any, Any]:
        """Step the wrapped env (replacing disallowed actions when ``enforce``)."""
        overridden = {a: False for a in actions}
        if self.enforce and self._allowed:
            actions = dict(actions)
            for agent, act in actions.items():
                if not self._allowed[agent][int(act)]:
                    score = np.where(self._allowed[agent], self._safety[agent], -np.inf)
                    actions[agent] = int(np.argmax(score))
                    overridden[agent] = True
                    self._overrides += 1
                    self.shield_overrides_total += 1
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        self.agents = list(self.env.agents)
        for agent in infos:
            infos[agent] = {
                **infos[agent],
                "shield_overridden": overridden.get(agent, False),
                "shield_overrides": self._overrides,
                "shield_overrides_total": self.shield_overrides_total,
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
