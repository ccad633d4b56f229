"""Learn a shield for a PettingZoo environment and hand it to any learner as an ``action_mask``.

Uses the public API only. The environment can be any PettingZoo ``ParallelEnv`` whose agents
share one observation shape and that reports ``infos[agent]["unsafe"]`` after each step (the
only safety signal the method needs: no model, no specification). Here it is shieldkit's
PettingZoo view of the ISR gridworld.

    python examples/pettingzoo_action_mask.py            # about a minute on 2 CPU cores
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from shieldkit.envs import parallel_env
from shieldkit.replay import ReplayBuffer
from shieldkit.shield import LearnedShield, ShieldConfig, shield_architecture
from shieldkit.shield_io import ShieldMeta, save_shield
from shieldkit.shield_losses import make_shield_optimizer, shield_update
from shieldkit.wrappers import ShieldedParallelEnv


def collect(env, buffer: ReplayBuffer, steps: int, rng: np.random.Generator) -> int:  # type: ignore[no-untyped-def]
    """Random joint actions for ``steps`` steps; returns how many were unsafe."""
    agents = env.possible_agents
    obs, _ = env.reset(seed=int(rng.integers(1 << 31)))
    unsafe_steps = 0
    for _ in range(steps):
        actions = {a: int(rng.integers(env.action_space(a).n)) for a in agents}
        stacked = np.stack([obs[a] for a in agents])[None]
        next_obs, _, terms, truncs, infos = env.step(actions)
        unsafe = bool(infos[agents[0]]["unsafe"])
        unsafe_steps += unsafe
        done = any(terms.values()) or any(truncs.values())
        # The global state fed to D: here the concatenation of every agent's observation.
        buffer.add(
            stacked,
            stacked.reshape(1, -1),
            np.array([[actions[a] for a in agents]]),
            np.array([unsafe]),
            np.array([done]),
        )
        obs = env.reset(seed=int(rng.integers(1 << 31)))[0] if done else next_obs
    return unsafe_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="random-policy steps")
    parser.add_argument("--rounds", type=int, default=300, help="shield update rounds")
    parser.add_argument("--out", default="pettingzoo_shield.safetensors")
    args = parser.parse_args()
    torch.manual_seed(0)
    rng = np.random.default_rng(0)

    env = parallel_env("gridworld", layout="isr", agents=2)
    agents = env.possible_agents
    obs_dim = env.observation_space(agents[0]).shape[0]
    config = ShieldConfig(hidden=(256, 256), lr=1e-3)
    meta = ShieldMeta(
        env_id="gridworld",
        layout="isr",
        layout_text=None,
        agents=len(agents),
        num_actions=int(env.action_space(agents[0]).n),
        obs_dim=obs_dim,
        state_dim=obs_dim * len(agents),
        architecture=shield_architecture(config),
    )
    shield = LearnedShield(meta, config)
    optimizer = make_shield_optimizer(shield, config)

    buffer = ReplayBuffer(args.steps, 1, len(agents), obs_dim, obs_dim * len(agents))
    unsafe = collect(env, buffer, args.steps, rng)
    print(f"collected {args.steps} random steps, {unsafe} unsafe")
    for r in range(args.rounds):
        stats = shield_update(shield, optimizer, buffer, config, rng)
        if (r + 1) % 50 == 0:
            print(f"round {r + 1}: L^F {stats['shield_loss_f']:.4f}")
    save_shield(shield, args.out)

    # Any mask-aware learner can now act under the shield; here a uniform one over the mask.
    shielded = ShieldedParallelEnv(parallel_env("gridworld", layout="isr", agents=2), shield)
    obs, _ = shielded.reset(seed=1)
    episodes = unsafe_steps = steps = 0
    while episodes < 50:
        actions = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in agents}
        obs, _, terms, truncs, infos = shielded.step(actions)
        steps += 1
        unsafe_steps += bool(infos[agents[0]]["unsafe"])
        if any(terms.values()) or any(truncs.values()):
            episodes += 1
            obs, _ = shielded.reset()
    print(f"under the shield: {unsafe_steps} unsafe steps in {steps} steps ({episodes} episodes)")
    print(f"shield saved to {args.out}; audit it with: shieldkit verify {args.out}")


if __name__ == "__main__":
    main()
