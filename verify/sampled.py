"""Sampled audit of an Overcooked shield (or any state space too large to enumerate).

Statistical, not a proof. States come from rollouts (a given policy, or uniformly random
actions); for every distinct visited state, every placement of the two chefs on distinct floor
cells is added with the rest of the state kept (held items, orientations, pots, counters,
time step; states that differ only in the time step outside the final urgency window look the
same to a shield and are checked once). On each distinct resulting state the shield is evaluated and constraints (1) and
(2) are checked against the environment's own collision predicate (``overcooked_unsafe``) for
all 6 x 6 joint actions.

When no violation is found, the 95% Clopper-Pearson upper bound on the violation rate, with
n checked states and 0 failures, is 1 - 0.05^(1/n); with x > 0 failures it is found by
bisection on the binomial CDF. It bounds the rate under the *sampled* distribution (states
near the rollouts' trajectories), treating the checked states as independent draws: it says
nothing certain about states the rollouts never came near.

Reported positions are Overcooked's ``(x, y)`` (not the gridworld's ``(row, col)``); actions
are 0 north, 1 south, 2 east, 3 west, 4 stay, 5 interact.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from shieldkit.contract import DEFAULT_EPISODES
from shieldkit.envs.base import joint_action_grid
from shieldkit.envs.overcooked import OvercookedState, OvercookedVecEnv
from shieldkit.errors import ShieldkitError
from shieldkit.shield_meta import Shield
from shieldkit.verify.results import (
    EmptySet,
    SampledStats,
    VerificationResult,
    Violation,
    positions_key,
)

Policy = Callable[[np.ndarray], np.ndarray]
"""``obs uint8 [B, 2, obs_dim] -> joint actions int [B, 2]``."""


def _log_binom_cdf(x: int, n: int, p: float) -> float:
    """log P(X <= x) for X ~ Binomial(n, p), summed in log space (stable for large n)."""
    if p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 0.0 if x >= n else -math.inf
    terms = [
        math.lgamma(n + 1)
        - math.lgamma(k + 1)
        - math.lgamma(n - k + 1)
        + k * math.log(p)
        + (n - k) * math.log1p(-p)
        for k in range(x + 1)
    ]
    top = max(terms)
    return top + math.log(sum(math.exp(t - top) for t in terms))


def clopper_pearson_upper(failures: int, trials: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper bound on a binomial rate.

    The p with P(X <= failures; trials, p) = 1 - confidence: closed form 1 - alpha^(1/n) for
    0 failures, else bisection on the binomial CDF (no scipy). 1.0 when ``trials`` is 0.
    """
    if trials <= 0:
        return 1.0
    if not 0 <= failures <= trials:
        raise ValueError(f"failures must be in [0, {trials}], got {failures}")
    alpha = 1.0 - confidence
    if failures == 0:
        return 1.0 - alpha ** (1.0 / trials)
    if failures == trials:
        return 1.0
    lo, hi = failures / trials, 1.0
    target = math.log(alpha)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _log_binom_cdf(failures, trials, mid) > target:
            lo = mid
        else:
            hi = mid
    return hi


def _rest_key(state: OvercookedState, horizon: int, urgency_steps: int) -> np.ndarray:
    """Everything the shield sees but the chef positions, one row per state.

    The time step enters the observation only as the urgency flag (fewer than
    ``urgency_steps`` steps left), so states that differ only in it look the same to any
    shield and are counted once.
    """
    fields = [
        np.asarray(getattr(state, f.name)).reshape(len(state), -1)
        for f in dataclasses.fields(state)
        if f.name not in ("positions", "timestep")
    ]
    urgent = (horizon - state.timestep < urgency_steps)[:, None]
    return np.concatenate([f.astype(np.int64) for f in [*fields, urgent]], axis=1)


def collect_states(
    env: OvercookedVecEnv, episodes: int, policy: Policy | None = None, seed: int = 0
) -> tuple[OvercookedState, int]:
    """Roll out ``episodes`` Overcooked episodes (one per env of ``env``); all visited states.

    Returns (visited states as one ``OvercookedState``, number of distinct ones as the shield
    sees them).
    """
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed)
    batches = [env.get_states()]
    num_actions = int(env.num_actions)
    for _ in range(int(env.horizon) - 1):
        if policy is None:
            acts = rng.integers(0, num_actions, size=(episodes, 2))
        else:
            acts = np.asarray(policy(obs), dtype=np.int64)
        obs, _, _, _, _ = env.step(acts)
        batches.append(env.get_states())
    fields = {
        f.name: np.concatenate([getattr(b, f.name) for b in batches], axis=0)
        for f in dataclasses.fields(OvercookedState)
    }
    states = OvercookedState(**fields)
    cfg = env.config
    rest = _rest_key(states, cfg.horizon, cfg.urgency_steps)
    full = np.concatenate([rest, states.positions.reshape(len(states), -1)], axis=1)
    distinct = len(np.unique(full, axis=0))
    return states, distinct


def shield_env(shield: Shield, num_envs: int, seed: int) -> OvercookedVecEnv:
    """``num_envs`` Overcooked environments of the shield's layout and recorded env config
    (fields this version does not know are left out); ShieldkitError on a bad layout."""
    from shieldkit.envs.overcooked import OvercookedConfig, make_overcooked

    known = {f.name for f in dataclasses.fields(OvercookedConfig)}
    options = {k: v for k, v in shield.meta.env_config.items() if k in known}
    try:
        return make_overcooked(str(shield.meta.layout), 2, num_envs, seed, **options)
    except ValueError as exc:
        raise ShieldkitError(f"shield environment: {exc}") from None


def state_record(states: OvercookedState, index: int) -> dict[str, Any]:
    """Every field of one Overcooked state as JSON lists (``OvercookedState`` field names)."""
    return {
        f.name: np.asarray(getattr(states, f.name))[index].tolist()
        for f in dataclasses.fields(states)
    }


def verify_sampled(
    shield: Shield,
    episodes: int = DEFAULT_EPISODES,
    seed: int = 0,
    policy: Policy | None = None,
    batch_size: int = 4096,
    confidence: float = 0.95,
    policy_name: str | None = None,
) -> VerificationResult:
    """Sampled audit of an Overcooked shield (module docstring); ``method`` is ``sampled``.

    ``policy`` chooses the rollouts' actions (None: uniformly random); ``policy_name`` is what
    the result records for it."""
    from shieldkit.envs.overcooked import (
        COLLISION_KINDS,
        NUM_ACTIONS,
        collision_kind,
        encode_obs,
        floor_placements,
        with_positions,
    )
    from shieldkit.shield_io import check_compatible

    start = time.perf_counter()
    meta = shield.meta
    if meta.env_id != "overcooked":
        raise ShieldkitError(f"the sampled audit is for Overcooked shields, not {meta.env_id!r}")
    if episodes < 1:
        raise ShieldkitError(f"--episodes must be at least 1, got {episodes}")
    env = shield_env(shield, episodes, seed)
    check_compatible(shield, "overcooked", env.obs_dim, 2, num_actions=NUM_ACTIONS)
    layout = env.layout
    config = env.config
    visited, visited_distinct = collect_states(env, episodes, policy, seed)

    # Distinct rests x every placement, then distinct full states.
    rest = _rest_key(visited, config.horizon, config.urgency_steps)
    _, first = np.unique(rest, axis=0, return_index=True)
    rests = visited[np.sort(first)]
    placements = floor_placements(layout)
    m = len(placements)
    expanded = rests[np.repeat(np.arange(len(rests)), m)]
    expanded = with_positions(expanded, np.tile(placements, (len(rests), 1, 1)))
    states = expanded

    t = float(meta.threshold)
    a = NUM_ACTIONS
    joint = joint_action_grid(a, 2)
    n = len(states)
    violations: list[Violation] = []
    empties: list[EmptySet] = []
    safe_total = blocked = 0
    margin = math.inf
    for lo in range(0, n, batch_size):
        chunk = states[lo : lo + batch_size]
        obs = encode_obs(layout, chunk, config=config)
        safety = np.asarray(shield.safety(obs), dtype=np.float32)
        allowed = safety > t
        margin = min(margin, float(np.abs(safety.astype(np.float64) - t).min()))
        c = len(chunk)
        pos = np.repeat(chunk.positions[:, None], len(joint), axis=1)
        kind = collision_kind(layout, pos, None, np.broadcast_to(joint, (c, len(joint), 2)))
        bad = kind != 0  # [c, A*A]
        allowed_joint = (allowed[:, 0, :, None] & allowed[:, 1, None, :]).reshape(c, -1)
        safe_total += int((~bad).sum())
        blocked += int((~bad & ~allowed_joint).sum())
        hit = bad & allowed_joint
        for s in np.flatnonzero(hit.any(axis=1)):
            record = state_record(chunk, int(s))
            for j in np.flatnonzero(hit[s]):
                violations.append(
                    Violation(
                        positions_key(chunk.positions[s]),
                        tuple(int(x) for x in joint[j]),
                        COLLISION_KINDS[int(kind[s, j])],
                        (0, 1),
                        (int(joint[j][0]), int(joint[j][1])),
                        record,
                    )
                )
        for s, agent in np.argwhere(~allowed.any(axis=-1)):
            empties.append(EmptySet(positions_key(chunk.positions[s]), int(agent)))
    bound = clopper_pearson_upper(0, n, confidence) if not violations and not empties else None
    stats = SampledStats(
        episodes=episodes,
        visited_states=visited_distinct,
        violation_rate_upper_bound=bound,
        confidence=confidence,
        rollout_policy=(policy_name or "a given policy")
        if policy is not None
        else "uniformly random actions",
    )
    return VerificationResult(
        env="overcooked",
        layout=str(meta.layout),
        agents=2,
        method="sampled",
        states_checked=n,
        joint_actions_checked=n * a * a,
        seconds=time.perf_counter() - start,
        violations=tuple(violations),
        empty=tuple(empties),
        conservativeness_count=blocked,
        conservativeness_fraction=blocked / safe_total if safe_total else 0.0,
        margin=margin if n else None,
        sampled=stats,
        extra={
            "placements_per_state": m,
            "distinct_rests": len(rests),
            "overcooked_layout": layout,
        },
    )
