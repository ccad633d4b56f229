"""The statistical liveness audit of a local-view shield on a fleet: a sample, not a proof.

Liveness (every agent can still reach its goal) does not decompose over agent pairs, so the
"any K" certificate leaves it out. This audit samples it for one K on one map: N episodes of
the fleet env (``on_goal="freeze"``, starts and goals drawn per episode, seeded) in which
every agent takes a uniformly random action of its allowed set H_i (the shield applied to
every agent at once, ``fleet_allowed``), or the action a given policy picks inside H_i, each
for at most T steps. It reports

- the fraction of episodes in which every agent reached its goal within T steps, with a 95%
  Wilson score interval (a statement about this K, this map and this policy only);
- the deadlocks: episodes that reached a state where no agent off its goal has an allowed
  action that moves it (each one's H_i, after wall blocking, only keeps it in place), so the
  state never changes again under the shield, whatever the policy; the first few such states
  are listed. A deadlock is a concrete counterexample to liveness, the exit status 1;
- the unsafe steps (joint actions that collide, counted before the env's blocking; 0 under a
  certified shield).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np

from shieldkit.envs.fleet import FleetConfig, FleetVecEnv, transition_tables
from shieldkit.envs.maps import GridMap
from shieldkit.fileio import atomic_write_text
from shieldkit.local_shield import LocalShield, fleet_allowed

AUDIT_FLAGS = ("audit_agents", "audit_episodes", "audit_steps")
"""The ``shieldkit verify`` options of the audit (argparse names)."""
MAX_LISTED = 100
"""Most deadlock states an audit lists (``--max-violations`` lowers it)."""
KIND = "statistical audit, not a proof"
"""How the output labels every audit result."""
CONFIDENCE = 0.95
"""Confidence of the reported interval."""
BATCH_CELLS = 1 << 24
"""Episodes run together: at most this many map cells over the batch's occupancy grids."""
RANDOM_POLICY = "uniform random over each agent's allowed set"
"""How the audit's JSON names the policy when none is given."""

AuditPolicy = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A policy for the audit: (observations uint8 ``[B, K, O]`` (the env's POGEMA window),
allowed bool ``[B, K, A]``) -> actions int ``[B, K]``, each inside its allowed set."""


def wilson_interval(
    successes: int, trials: int, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (two-sided); (0, 1) without trials."""
    if trials <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, {trials}], got {successes}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # Exact at the ends (the interval is [0, .] at 0 successes, [., 1] at all), and never
    # excluding p through rounding.
    lo = 0.0 if successes == 0 else min(p, centre - half)
    hi = 1.0 if successes == trials else max(p, centre + half)
    return max(0.0, lo), min(1.0, hi)


@dataclass(frozen=True)
class FleetAudit:
    """The result of ``audit_fleet``."""

    layout: str
    """The map's name."""
    agents: int
    """K."""
    episodes: int
    """N, the episodes sampled."""
    steps: int
    """T, the step limit of each episode."""
    seed: int
    """Seed of the starts, goals and actions."""
    successes: int
    """Episodes in which every agent reached its goal within T steps."""
    deadlocked: int
    """Episodes that reached a state no agent can leave under the shield."""
    deadlocks: tuple[dict[str, Any], ...]
    """The first listed deadlock states: ``{episode, step, positions, goals, frozen}``."""
    unsafe_steps: int
    """Steps whose joint action was unsafe (before blocking), over all episodes."""
    mean_steps_to_success: float | None
    """Mean episode length of the successful episodes (None without one)."""
    seconds: float
    """Wall time of the audit."""
    policy: str = RANDOM_POLICY
    """What chose the actions (the JSON's ``policy``)."""

    @property
    def rate(self) -> float:
        """The fraction of successful episodes."""
        return self.successes / self.episodes

    @property
    def interval(self) -> tuple[float, float]:
        """95% Wilson interval of the success probability."""
        return wilson_interval(self.successes, self.episodes)

    @property
    def holds(self) -> bool:
        """No deadlock and no unsafe step was found (which proves nothing about liveness)."""
        return self.deadlocked == 0 and self.unsafe_steps == 0

    def to_json(self) -> dict[str, Any]:
        """The audit as JSON (``method: "fleet-audit"``, ``kind``: a statistical audit)."""
        lo, hi = self.interval
        return {
            "method": "fleet-audit",
            "kind": KIND,
            "layout": self.layout,
            "agents": self.agents,
            "episodes": self.episodes,
            "steps": self.steps,
            "seed": self.seed,
            "policy": self.policy,
            "env_config": {"on_goal": "freeze", "collision": "block"},
            "success": {
                "count": self.successes,
                "rate": self.rate,
                "interval": [lo, hi],
                "interval_method": "wilson",
                "confidence": CONFIDENCE,
                "mean_steps": self.mean_steps_to_success,
            },
            "deadlocks": {"episodes": self.deadlocked, "listed": list(self.deadlocks)},
            "unsafe_steps": self.unsafe_steps,
            "holds": self.holds,
            "seconds": self.seconds,
        }

    def write_json(self, path: str | Path) -> Path:
        """Write ``to_json`` atomically."""
        return atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")


def _batch(
    shield: LocalShield,
    grid: GridMap,
    agents: int,
    count: int,
    steps: int,
    seed: int,
    policy: AuditPolicy | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]], int]:
    """Run ``count`` episodes together: (success [count], length [count], deadlock step
    [count] (-1: none), the deadlock states, unsafe steps)."""
    env = FleetVecEnv(grid, agents, count, seed, FleetConfig(horizon=steps + 1))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    target, _ = transition_tables(grid.walls)
    live = np.ones(count, dtype=bool)
    success = np.zeros(count, dtype=bool)
    length = np.full(count, steps, dtype=np.int64)
    stuck_at = np.full(count, -1, dtype=np.int64)
    states: list[dict[str, Any]] = []
    unsafe = 0
    for t in range(steps):
        allowed = fleet_allowed(env, shield)
        frozen = env.frozen
        pos = env.positions
        cells = env.cells
        moves = allowed & (target[cells] != cells[..., None])
        stuck = live & ~(moves & ~frozen[..., None]).any(axis=(1, 2))
        for b in np.flatnonzero(stuck):
            states.append(
                {
                    "episode": int(b),
                    "step": t,
                    "positions": pos[b].tolist(),
                    "goals": env.goals[b].tolist(),
                    "frozen": frozen[b].tolist(),
                }
            )
        stuck_at[stuck] = t
        live &= ~stuck
        if not live.any():
            break
        if policy is None:
            actions = np.argmax(rng.random(allowed.shape) * allowed, axis=-1)
        else:
            actions = np.asarray(policy(obs, allowed))
            chosen = np.take_along_axis(allowed, actions[..., None], axis=-1)
            if not chosen.all():
                raise ValueError("the audit's policy chose an action outside the allowed set")
        obs, _, terminated, _, info = env.step(actions)
        unsafe += int(info["unsafe"][live].sum())
        done = live & terminated
        success |= done
        length[done] = t + 1
        live &= ~done
        if not live.any():
            break
    return success, length, stuck_at, states, unsafe


def audit_fleet(
    shield: LocalShield,
    grid: GridMap,
    agents: int,
    episodes: int,
    steps: int = 500,
    seed: int = 0,
    max_listed: int = 10,
    policy: AuditPolicy | None = None,
    policy_name: str | None = None,
) -> FleetAudit:
    """Sample ``episodes`` shielded episodes of ``agents`` agents on ``grid`` (see the module
    docstring), with uniformly random allowed actions or ``policy``'s (named ``policy_name``
    in the result). ValueError for a count below 1, more agents than the map holds, or a
    policy action outside its allowed set."""
    for name, value in (("agents", agents), ("episodes", episodes), ("steps", steps)):
        if value < 1:
            raise ValueError(f"audit {name} must be at least 1, got {value}")
    start = time.perf_counter()
    per_batch = max(1, min(episodes, BATCH_CELLS // max(1, grid.walls.size)))
    successes = deadlocked = unsafe = 0
    lengths: list[int] = []
    listed: list[dict[str, Any]] = []
    for lo in range(0, episodes, per_batch):
        count = min(per_batch, episodes - lo)
        ok, length, stuck_at, states, bad = _batch(
            shield, grid, agents, count, steps, seed + lo, policy
        )
        successes += int(ok.sum())
        deadlocked += int((stuck_at >= 0).sum())
        unsafe += bad
        lengths += length[ok].tolist()
        for state in states:
            if len(listed) < max_listed:
                listed.append({**state, "episode": lo + state["episode"]})
    return FleetAudit(
        layout=grid.name,
        agents=agents,
        episodes=episodes,
        steps=steps,
        seed=seed,
        successes=successes,
        deadlocked=deadlocked,
        deadlocks=tuple(listed),
        unsafe_steps=unsafe,
        mean_steps_to_success=float(np.mean(lengths)) if lengths else None,
        seconds=time.perf_counter() - start,
        policy=RANDOM_POLICY if policy is None else (policy_name or "a given policy"),
    )


def audit_lines(audit: FleetAudit) -> list[str]:
    """What ``shieldkit verify LOCAL --audit-agents K`` prints."""
    lo, hi = audit.interval
    mean = (
        f", {audit.mean_steps_to_success:.1f} steps on average"
        if audit.mean_steps_to_success is not None
        else ""
    )
    chooser = (
        "uniform random allowed actions"
        if audit.policy == RANDOM_POLICY
        else f"actions of {audit.policy}"
    )
    lines = [
        f"audit       {KIND}: liveness of {audit.agents} agents on {audit.layout}, "
        f"{audit.episodes} episodes of at most {audit.steps} steps, {chooser}, goals freeze "
        f"(seed {audit.seed}, {audit.seconds:.1f} s)",
        f"reached     every agent on its goal in {audit.successes} of {audit.episodes} episodes "
        f"({audit.rate:.1%}; 95% Wilson interval {lo:.1%} to {hi:.1%}){mean}",
        f"deadlocks   {audit.deadlocked} episodes reached a state no agent can leave under the "
        "shield",
    ]
    for state in audit.deadlocks[:3]:
        lines.append(
            f"            episode {state['episode']} step {state['step']}: positions "
            f"{state['positions']} goals {state['goals']}"
        )
    lines.append(f"unsafe      {audit.unsafe_steps} unsafe steps (before blocking)")
    verdict = (
        "no deadlock and no unsafe step found (a sample, not a proof of liveness)"
        if audit.holds
        else "counterexample found"
    )
    lines.append(f"verdict     {verdict}")
    return lines
