"""Train a Tianshou DQN inside a certified shield, and without one.

One Q-network is shared by every agent: ``shieldkit.ShieldedVecEnv`` presents B gridworlds of K
agents as B * K agent slots (``agent_id=True`` appends the one-hot agent index, so the shared
network tells the agents apart), and ``TianshouAgentSlots`` below is the small adapter that
gives Tianshou's ``Collector`` the vector-env interface it steps (``reset(env_id)``,
``step(action, id)``) with each observation as ``Batch(obs=..., mask=...)``: Tianshou's DQN
takes the argmax, explores and bootstraps only over the actions in ``obs.mask``, here the
slot's allowed set H_i(s). The shield is the most permissive table shield of ISR with two agents
(``most_permissive_table``: certified, so no shield is trained here); the baseline is the same
env with ``shield=None`` (every action allowed, the same interface).

The script trains both for the same budget of joint steps (epsilon-greedy, epsilon 0.2), then
plays the greedy policy with epsilon 0.05 for ``--eval-steps`` more, and prints collisions per
10,000 joint steps during training and evaluation and the share of finished evaluation episodes
in which every agent reached its goal. It exits 0 only if the shielded runs had no collision.
Needs the ``tianshou`` extra (``pip install -e '.[tianshou]'``); from the repository root::

    .venv/bin/python examples/tianshou_dqn.py
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tianshou.algorithm import DQN
from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
from tianshou.algorithm.optim import AdamOptimizerFactory
from tianshou.data import Batch, Collector, VectorReplayBuffer
from tianshou.trainer import OffPolicyTrainerParams
from tianshou.utils.net.common import Net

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


class TianshouAgentSlots:
    """``env`` (B * K agent slots) in the interface of Tianshou's ``BaseVectorEnv`` that its
    ``Collector`` uses: one sub-environment per slot, observations ``Batch(obs=..., mask=...)``
    with each slot's allowed set as ``mask``, and ``tally`` counting every step.

    Every slot of a gridworld ends its episode in the same step and the environment resets it
    in that step, so ``reset(env_id)`` after a step returns the observations that step already
    reset to; ``obs_next`` of a finished slot is its final observation, masked by the shield's
    allowed set there (what DQN bootstraps over when the horizon truncates the episode).
    """

    is_async = False
    """Every slot is stepped at once (the Collector asks)."""

    def __init__(self, env: ShieldedVecEnv) -> None:
        self.env = env
        self.tally = Tally()
        self.action_space = [env.single_action_space] * env.num_envs
        """Per-slot action spaces (the Collector samples from them for random steps)."""
        self._seed: int | None = None
        self._after_reset: Batch | None = None

    def __len__(self) -> int:
        return self.env.num_envs

    def seed(self, seed: int | None = None) -> None:
        """The seed of the next full reset."""
        self._seed = seed

    def _final_masks(self, final_obs: np.ndarray) -> np.ndarray:
        """The shield's allowed sets in the final states, bool ``[B * K, A]``."""
        shield = self.env.shield
        if shield is None:
            return np.ones((self.env.num_envs, self.env.single_action_space.n), dtype=bool)
        vec = self.env.vec_env
        raw = final_obs.reshape(vec.num_envs, vec.num_agents, -1)[..., : vec.obs_dim]
        allowed: np.ndarray = np.asarray(shield.allowed(raw)).reshape(self.env.num_envs, -1)
        return allowed

    def reset(self, env_id: Any = None, **kwargs: Any) -> tuple[Batch, np.ndarray]:
        """All slots (``env_id`` None), or the given finished slots of the last step."""
        if env_id is None:
            obs, _ = self.env.reset(seed=self._seed)
            self._seed = None
            batch = Batch(obs=obs, mask=self.env.action_masks())
            return batch, np.array([{} for _ in range(len(self))], dtype=object)
        if self._after_reset is None:
            raise RuntimeError("reset(env_id) before any step")
        ids = np.asarray(env_id)
        return self._after_reset[ids], np.array([{} for _ in ids], dtype=object)

    def step(self, action: np.ndarray, id: Any = None) -> tuple[Any, ...]:
        """One step of every slot (the Collector's n-step collection steps all at once)."""
        if id is not None and len(np.asarray(id)) != len(self):
            raise ValueError("the agent slots of a gridworld step together: step all of them")
        obs, reward, terminated, truncated, info = self.env.step(np.asarray(action))
        self.tally.add(terminated, truncated, info["unsafe"])
        masks = self.env.action_masks()
        self._after_reset = Batch(obs=obs.copy(), mask=masks.copy())
        done = terminated | truncated
        if done.any():
            obs = np.where(done[:, None], info["final_obs"], obs)
            masks = np.where(done[:, None], self._final_masks(info["final_obs"]), masks)
        infos = np.array([{} for _ in range(len(self))], dtype=object)
        return Batch(obs=obs, mask=masks), reward, terminated, truncated, infos

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class RunResult:
    """One training run and its evaluation."""

    name: str
    """``shielded`` or ``unshielded``."""
    train: Tally = field(compare=False)
    """Counts while DQN trained."""
    evaluation: Tally = field(compare=False)
    """Counts while the trained policy played."""
    seconds: float
    """Wall time of training and evaluation."""


def train_and_evaluate(
    name: str, shield: Shield | None, steps: int, eval_steps: int, num_envs: int, seed: int
) -> RunResult:
    """Train DQN for ``steps`` joint steps on ``num_envs`` ISR gridworlds masked by ``shield``
    (None: every action allowed), then play it for ``eval_steps`` joint steps."""
    start = time.perf_counter()
    torch.manual_seed(seed)
    np.random.seed(seed)  # noqa: NPY002  # Tianshou's exploration and replay sampling draw from numpy's global
    venv = ShieldedVecEnv("gridworld", shield, num_envs=num_envs, seed=seed, agent_id=True)
    slots = TianshouAgentSlots(venv)
    slots.seed(seed)
    net = Net(
        state_shape=venv.single_observation_space.shape,
        action_shape=int(venv.single_action_space.n),
        hidden_sizes=[64, 64],
    )
    policy = DiscreteQLearningPolicy(
        model=net, action_space=venv.single_action_space, eps_training=0.2, eps_inference=0.05
    )
    algorithm = DQN(
        policy=policy,
        optim=AdamOptimizerFactory(lr=1e-3),
        gamma=0.99,
        n_step_return_horizon=3,
        target_update_freq=200,
    )
    n = len(slots)
    buffer = VectorReplayBuffer(20_000 * AGENTS, n)
    collector = Collector(algorithm, slots, buffer, exploration_noise=True)  # type: ignore[arg-type]
    collector.reset()
    algorithm.run_training(
        OffPolicyTrainerParams(
            training_collector=collector,
            max_epochs=1,
            epoch_num_steps=steps * AGENTS,
            collection_step_num_env_steps=4 * n,
            update_step_num_gradient_steps_per_sample=0.125,
            batch_size=256,
            test_collector=None,
            verbose=False,
            show_progress=False,
        )
    )
    train = slots.tally
    slots.tally = Tally()
    policy.eval()
    evaluation = Collector(policy, slots, VectorReplayBuffer(n * 64, n), exploration_noise=True)  # type: ignore[arg-type]
    evaluation.reset()
    evaluation.collect(n_step=-(-eval_steps // num_envs) * n)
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
    steps: int = 10_000, eval_steps: int = 5_000, num_envs: int = 16, seed: int = 0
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
    parser.add_argument("--steps", type=int, default=10_000, help="joint training steps per run")
    parser.add_argument("--eval-steps", type=int, default=5_000, help="joint evaluation steps")
    parser.add_argument("--num-envs", type=int, default=16, help="gridworlds stepped together")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    shielded, unshielded = run(args.steps, args.eval_steps, args.num_envs, args.seed)
    print(table([shielded, unshielded]))
    return 0 if shielded.train.collisions == shielded.evaluation.collisions == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
