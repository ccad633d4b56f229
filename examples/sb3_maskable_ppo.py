"""Train sb3-contrib's MaskablePPO inside a certified shield, and without one.

One PPO policy is shared by every agent: ``shieldkit.ShieldedVecEnv`` presents B gridworlds of
K agents as B * K agent slots (``agent_id=True`` appends the one-hot agent index, so the shared
policy tells the agents apart), and ``SB3AgentSlots`` below is the small adapter that makes it a
Stable-Baselines3 ``VecEnv`` whose ``env_method("action_masks")`` hands MaskablePPO each slot's
allowed set H_i(s). The shield is the most permissive table shield of ISR with two agents
(``most_permissive_table``: certified, so no shield is trained here); the baseline is the same
env with ``shield=None`` (every action allowed, the same interface).

The script trains both for the same budget of joint steps, then plays the trained policy (its
stochastic, masked actions) for ``--eval-steps`` more, and prints collisions per 10,000 joint
steps during training and evaluation and the share of finished evaluation episodes in which
every agent reached its goal. It exits 0 only if the shielded runs had no collision. Needs the
``sb3`` extra (``pip install -e '.[sb3]'``); from the repository root::

    .venv/bin/python examples/sb3_maskable_ppo.py
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from sb3_contrib import MaskablePPO
from stable_baselines3.common.vec_env import VecEnv

from shieldkit import ShieldedVecEnv
from shieldkit.envs.gridworld import load_layout
from shieldkit.shield_meta import Shield
from shieldkit.verify.permissive import most_permissive_table

AGENTS = 2
"""K: agents per gridworld (ISR)."""


@dataclass
class Tally:
    """Collisions and finished episodes of a ``ShieldedVecEnv``, counted per joint step."""

    steps: int = 0
    """Joint steps (one per environment per vector step)."""
    collisions: int = 0
    """Joint steps whose joint action was unsafe."""
    episodes: int = 0
    """Finished episodes."""
    goals: int = 0
    """Episodes that ended with every agent on its goal."""

    def add(self, terminated: np.ndarray, truncated: np.ndarray, unsafe: np.ndarray) -> None:
        """Count one vector step from its per-slot arrays ``[B * K]`` (slot b * K + i)."""
        term, trunc, bad = terminated[::AGENTS], truncated[::AGENTS], unsafe[::AGENTS]
        self.steps += len(term)
        self.collisions += int(bad.sum())
        self.episodes += int((term | trunc).sum())
        self.goals += int((term & ~bad).sum())

    @property
    def per_10k(self) -> float:
        """Collisions per 10,000 joint steps."""
        return 1e4 * self.collisions / max(self.steps, 1)

    @property
    def goal_rate(self) -> float:
        """Share of finished episodes that reached the goal (0 when none finished)."""
        return self.goals / self.episodes if self.episodes else 0.0


class SB3AgentSlots(VecEnv):
    """``env`` (B * K agent slots) as a Stable-Baselines3 ``VecEnv``: one sub-environment per
    slot, ``env_method("action_masks")`` gives each slot's allowed set, and ``tally`` counts
    collisions and goals of every step."""

    def __init__(self, env: ShieldedVecEnv) -> None:
        self.env = env  # before VecEnv.__init__, which reads render_mode through get_attr
        self.render_mode = None
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self.tally = Tally()
        self._actions = np.zeros(env.num_envs, dtype=np.int64)

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self._seeds[0])
        self._reset_seeds()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.int64)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        obs, reward, terminated, truncated, info = self.env.step(self._actions)
        self.tally.add(terminated, truncated, info["unsafe"])
        done = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for slot in np.flatnonzero(done):  # SB3's convention for same-step auto-reset
            infos[slot] = {
                "terminal_observation": info["final_obs"][slot],
                "TimeLimit.truncated": bool(truncated[slot] and not terminated[slot]),
            }
        return obs, reward, done, infos

    def env_method(
        self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any
    ) -> list[Any]:
        if method_name != "action_masks":
            raise AttributeError(f"SB3AgentSlots has no per-slot method {method_name!r}")
        masks = self.env.action_masks()
        return [masks[i] for i in self._get_indices(indices)]

    def has_attr(self, attr_name: str) -> bool:
        return attr_name == "action_masks"

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        value = self.render_mode if attr_name == "render_mode" else getattr(self.env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError("the agent slots share one environment: set attributes on it")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class RunResult:
    """One training run and its evaluation."""

    name: str
    """``shielded`` or ``unshielded``."""
    train: Tally = field(compare=False)
    """Counts while MaskablePPO trained."""
    evaluation: Tally = field(compare=False)
    """Counts while the trained policy played."""
    seconds: float
    """Wall time of training and evaluation."""


def train_and_evaluate(
    name: str, shield: Shield | None, steps: int, eval_steps: int, num_envs: int, seed: int
) -> RunResult:
    """Train MaskablePPO for ``steps`` joint steps on ``num_envs`` ISR gridworlds masked by
    ``shield`` (None: every action allowed), then play it for ``eval_steps`` joint steps."""
    start = time.perf_counter()
    slots = SB3AgentSlots(
        ShieldedVecEnv("gridworld", shield, num_envs=num_envs, seed=seed, agent_id=True)
    )
    model = MaskablePPO(
        "MlpPolicy",
        slots,
        n_steps=128,
        batch_size=512,
        n_epochs=4,
        learning_rate=1e-3,
        ent_coef=0.01,
        policy_kwargs={"net_arch": [64, 64]},
        seed=seed,
        device="cpu",
    )
    model.learn(total_timesteps=steps * AGENTS)
    train = slots.tally
    slots.tally = Tally()
    obs = slots.reset()
    while slots.tally.steps < eval_steps:
        actions, _ = model.predict(obs, action_masks=slots.env.action_masks())
        obs, _, _, _ = slots.step(actions)
    return RunResult(name, train, slots.tally, time.perf_counter() - start)


def table(results: Sequence[RunResult]) -> str:
    """The comparison as a Markdown table."""
    lines = [
        "| run | training steps | collisions / 10k (training) | collisions / 10k (eval) "
        "| goal rate (eval) | time |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        lines.append(
            f"| {r.name} | {r.train.steps:,} | {r.train.per_10k:.1f} | {r.evaluation.per_10k:.1f}"
            f" | {r.evaluation.goal_rate:.0%} ({r.evaluation.goals}/{r.evaluation.episodes})"
            f" | {r.seconds:.0f} s |"
        )
    return "\n".join(lines)


def run(
    steps: int = 20_000, eval_steps: int = 5_000, num_envs: int = 16, seed: int = 0
) -> tuple[RunResult, RunResult]:
    """The shielded and the unshielded run at the same budget."""
    torch.set_num_threads(1)  # 64-64 networks: one thread is faster than several that contend
    shield = most_permissive_table(load_layout("isr"), AGENTS)
    shielded = train_and_evaluate("shielded", shield, steps, eval_steps, num_envs, seed)
    unshielded = train_and_evaluate("unshielded", None, steps, eval_steps, num_envs, seed)
    return shielded, unshielded


def main(argv: Sequence[str] | None = None) -> int:
    """Parse the flags, run both, print the table; 0 only if the shielded run never collided."""
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=20_000, help="joint training steps per run")
    parser.add_argument("--eval-steps", type=int, default=5_000, help="joint evaluation steps")
    parser.add_argument("--num-envs", type=int, default=16, help="gridworlds stepped together")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    shielded, unshielded = run(args.steps, args.eval_steps, args.num_envs, args.seed)
    print(table([shielded, unshielded]))
    return 0 if shielded.train.collisions == shielded.evaluation.collisions == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
