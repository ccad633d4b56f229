"""Learn a shield for a PettingZoo environment, certify it, and hand it to any learner as an
``action_mask``.

The environment can be any PettingZoo ``ParallelEnv`` whose agents share one observation shape
and that reports ``infos[agent]["unsafe"]`` after each step: the only safety signal the method
needs (no model, no specification). Here it is shieldkit's PettingZoo view of the ISR gridworld
with two agents, where uniformly random agents collide in about 1 step of 370. The script

1. plays random joint actions through the PettingZoo API and keeps the transitions
   (this is also the unshielded collision rate);
2. trains a shield on them (the paper's loss with most of the ``quick`` preset's settings: half
   of each minibatch drawn around unsafe transitions, which random play makes rare) and saves
   it;
3. runs ``shieldkit verify`` on the saved file: every state, every joint action;
4. runs ``shieldkit repair`` on it: the verifier's counterexamples become fine-tuning targets
   (and per-state exceptions where that is not enough) until (1) no allowed unsafe joint action,
   (2) no empty allowed set and (3) liveness hold in every state; the result gets a
   ``certificate.json``;
5. plays the same random agents again, now choosing only among the actions in
   ``obs[agent]["action_mask"]`` of ``ShieldedParallelEnv``, under the learned and under the
   repaired shield, and prints the three collision rates with their ratios.

It prints the time of every stage: about 100 s in all on 2 CPU cores shared with other jobs
(load about 4). One such run: 809 collisions in 300,000 unshielded steps (0.27%); the learned
shield still allowed 41 of the 662 unsafe joint actions and blocked 8.1% of the safe ones, and
cut the rate 7.1x (19 in 50,000 steps); the repaired shield was certified after two
fine-tuning rounds (no exception table, 7.5% of the safe joint actions blocked) and had no
collision in 50,000 steps. Run it from the repository root::

    .venv/bin/python examples/pettingzoo_action_mask.py --out runs/pettingzoo_example

Any mask-aware learner (MAPPO, PPO with invalid-action masking, ...) uses the wrapped env the
same way: it renormalises its policy over the mask. Instead of steps 1-2 you can also train a
shield with MAPPO (``shieldkit train gridworld --method cegis --preset quick``, whose
counterexample-guided shield training feeds the verifier's counterexamples back into training)
and wrap ``RUN/shield.safetensors`` the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shieldkit.cli import main as shieldkit
from shieldkit.config import QUICK
from shieldkit.envs import parallel_env
from shieldkit.masking import ShieldedParallelEnv, shield_meta_for_env
from shieldkit.replay import ReplayBuffer
from shieldkit.shield import LearnedShield, shield_architecture
from shieldkit.shield_io import load_shield, save_shield
from shieldkit.shield_losses import make_shield_optimizer, shield_update
from shieldkit.shield_meta import Shield, ShieldMeta

SHIELD = dataclasses.replace(QUICK.shield, batch_sequences=160, sequence_length=1, d_leak=0.0)
"""The shield's network and training: those of the ``quick`` preset (128-128 networks, Adam lr
5e-4, half of each minibatch drawn around unsafe transitions by priority, the true gradient of
the normalisation), on minibatches of 160 single transitions, without ``d_leak`` (on random
play it made the shield block most safe joint actions). On 300,000 random ISR steps, 4,000
updates left 34-41 of the 662 unsafe joint actions allowed and blocked 8% of the safe ones;
256-256 networks at lr 1e-3 without the priority left about 250 allowed."""


@dataclass(frozen=True)
class Rate:
    """Collisions of uniformly random agents over a number of steps."""

    unsafe: int
    """Steps whose joint action was unsafe."""

    steps: int
    """Steps played."""

    seconds: float
    """Wall-clock time the steps took."""

    @property
    def rate(self) -> float:
        """Unsafe steps per step."""
        return self.unsafe / self.steps

    def describe(self) -> str:
        """``"27 in 50,000 steps (0.054%)"``; with none, the 95% upper bound (rule of three)."""
        if self.unsafe == 0:
            return f"0 in {self.steps:,} steps (below {300 / self.steps:.3f}% at 95% confidence)"
        return f"{self.unsafe:,} in {self.steps:,} steps ({100 * self.rate:.3f}%)"


@dataclass(frozen=True)
class ExampleResult:
    """What the example measured (``run``'s return value)."""

    unshielded: Rate
    """Random agents without a shield (the collection of step 1)."""

    learned: Rate
    """Random agents choosing within the learned shield's ``action_mask``."""

    repaired: Rate
    """Random agents choosing within the repaired, certified shield's ``action_mask``."""

    learned_verify_code: int
    """``shieldkit verify`` exit code on the learned shield (0 certified, 1 not)."""

    repair_code: int
    """``shieldkit repair`` exit code (0: the repaired shield is certified)."""

    learned_path: Path
    """The learned shield file."""

    repaired_path: Path
    """The repaired shield file (its certificate beside it)."""


def random_actions(env: Any, obs: dict[str, Any], rng: np.random.Generator) -> dict[str, int]:
    """One uniformly random action per agent, within ``action_mask`` when there is one."""
    actions = {}
    for agent in env.agents:
        o = obs[agent]
        if isinstance(o, dict) and "action_mask" in o:
            actions[agent] = int(rng.choice(np.flatnonzero(o["action_mask"])))
        else:
            actions[agent] = int(rng.integers(env.action_space(agent).n))
    return actions


def play(
    env: Any, steps: int, rng: np.random.Generator, buffer: ReplayBuffer | None = None
) -> Rate:
    """Random agents for ``steps`` steps (resetting after each episode), counting collisions.

    With ``buffer``, every transition goes into it for the shield's training, with the global
    state fed to D (``env.state()``; envs without one: every agent's observation, concatenated,
    as ``shield_meta_for_env`` assumes)."""
    agents = env.possible_agents
    start = time.perf_counter()
    obs, _ = env.reset(seed=int(rng.integers(1 << 31)))
    unsafe = 0
    for _ in range(steps):
        actions = random_actions(env, obs, rng)
        if buffer is not None:
            stacked = np.stack([obs[a] for a in agents])[None]
            try:
                state = np.asarray(env.state()).reshape(1, -1)
            except NotImplementedError:
                state = stacked.reshape(1, -1)
        next_obs, _, terms, truncs, infos = env.step(actions)
        collided = bool(infos[agents[0]]["unsafe"])
        unsafe += collided
        done = any(terms.values()) or any(truncs.values())
        if buffer is not None:
            buffer.add(
                stacked,
                state,
                np.array([[actions[a] for a in agents]]),
                np.array([collided]),
                np.array([done]),
            )
        obs = env.reset()[0] if done else next_obs
    return Rate(unsafe, steps, time.perf_counter() - start)


def train_shield(meta: ShieldMeta, buffer: ReplayBuffer, updates: int, seed: int) -> LearnedShield:
    """``updates`` Adam steps of the paper's shield loss on ``buffer``'s transitions."""
    torch.manual_seed(seed)
    shield = LearnedShield(meta, SHIELD)
    optimizer = make_shield_optimizer(shield, SHIELD)
    rng = np.random.default_rng(seed)
    for _ in range(math.ceil(updates / SHIELD.updates_per_round)):
        shield_update(shield, optimizer, buffer, SHIELD, rng)
    shield.eval()
    return shield


def ratio(before: Rate, after: Rate) -> str:
    """How many times fewer collisions per step ``after`` has."""
    if after.unsafe == 0:
        return f"at least {before.rate / (3 / after.steps):.0f}x fewer (95% bound)"
    return f"{before.rate / after.rate:.1f}x fewer"


def run(out: Path, steps: int, updates: int, eval_steps: int, seed: int = 0) -> ExampleResult:
    """The five stages of the module docstring, printing as it goes."""
    torch.set_num_threads(1)  # small networks: one thread is fastest on a shared machine
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    learned_path, repaired_path = out / "shield.safetensors", out / "repaired.safetensors"
    total = time.perf_counter()

    def stage(n: int, text: str) -> None:
        print(f"[{n}/5] {text}  ({time.perf_counter() - total:.0f} s so far)", flush=True)

    env = parallel_env("gridworld", layout="isr", agents=2)
    agents = env.possible_agents
    obs_dim = env.observation_space(agents[0]).shape[0]
    stage(1, f"playing {steps:,} random steps through the PettingZoo API")
    # What the shield file records about the env (for shieldkit's envs: layout and config too).
    meta = shield_meta_for_env(env, shield_architecture(SHIELD), SHIELD.threshold)
    buffer = ReplayBuffer(steps, 1, len(agents), obs_dim, meta.state_dim)
    unshielded = play(env, steps, rng, buffer)
    print(f"      collisions without a shield: {unshielded.describe()}, {unshielded.seconds:.1f} s")

    stage(2, f"training the shield ({updates:,} updates) -> {learned_path}")
    start = time.perf_counter()
    save_shield(train_shield(meta, buffer, updates, seed), learned_path)
    print(f"      trained in {time.perf_counter() - start:.1f} s")

    stage(3, f"shieldkit verify {learned_path}")
    verify_code = shieldkit(["verify", str(learned_path)])

    stage(4, f"shieldkit repair {learned_path} --out {repaired_path}")
    repair_code = shieldkit(["repair", str(learned_path), "--out", str(repaired_path)])

    stage(5, f"random agents within the shields' action masks, {eval_steps:,} steps each")
    rates: dict[str, Rate] = {}
    for name, path in (("learned", learned_path), ("repaired", repaired_path)):
        if not path.exists():  # repair found no certified shield (it says why above)
            rates[name] = Rate(0, 1, 0.0)
            continue
        shield: Shield = load_shield(path)
        masked = ShieldedParallelEnv(parallel_env("gridworld", layout="isr", agents=2), shield)
        rates[name] = play(masked, eval_steps, rng)
    print("\ncollisions of random agents per step")
    print(f"  {'without a shield':<30} {unshielded.describe()}")
    for name, label in (("learned", "learned shield"), ("repaired", "certified shield")):
        print(f"  {'within the ' + label:<30} {rates[name].describe()}")
        print(f"  {'':<30} {ratio(unshielded, rates[name])} than without a shield")
    masked_speed = rates["repaired"].steps / max(rates["repaired"].seconds, 1e-9)
    print(
        f"\nshielded steps run at {masked_speed:,.0f} per second (one shield evaluation per "
        f"step); the whole example took {time.perf_counter() - total:.0f} s"
    )
    print(f"use the certified shield: load_shield({str(repaired_path)!r})")
    return ExampleResult(
        unshielded=unshielded,
        learned=rates["learned"],
        repaired=rates["repaired"],
        learned_verify_code=verify_code,
        repair_code=repair_code,
        learned_path=learned_path,
        repaired_path=repaired_path,
    )


def main() -> None:
    """Parse the flags and run the example."""
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=300_000, help="random steps to learn from")
    parser.add_argument("--updates", type=int, default=4_000, help="shield training steps")
    parser.add_argument(
        "--eval-steps", type=int, default=50_000, help="steps per measured collision rate"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/pettingzoo_example"))
    args = parser.parse_args()
    result = run(args.out, args.steps, args.updates, args.eval_steps, args.seed)
    raise SystemExit(result.repair_code)


if __name__ == "__main__":
    main()
