"""Overcooked beyond random rollouts: every chef placement, and sound bound propagation.

Collisions in Overcooked depend only on the chefs' positions and the joint action, but the
shield sees the whole kitchen (held objects, pots, counters, the urgency flag). Two checks:

**Position-complete audit** (``--method position``). Every reachable *pose pair*, i.e. the
(x, y) positions and orientations of both chefs, found by a breadth-first search over all 36
joint actions with the environment's own step from the layout's start state (movement does not
depend on objects), is combined with M object configurations drawn from the distinct states of
rollout episodes (held objects, pots, counters, time step). On each of those states the shield
is evaluated and constraints (1) and (2) are checked against ``overcooked_unsafe`` for all 36
joint actions. Reported: the violations per pose pair, and the pose pairs the rollouts never
visited (which a sampled audit, ``--method sampled``, checks only by moving chefs around).
Every placement of the chefs is covered; the object configurations are samples, so this is
not a proof.

**Bound propagation** (``--method ibp``, and alongside the position audit). Fix a pose pair
and relax every other feature of each chef's observation to its range (a box: 0 up to the
largest value any object code gives that plane on a counter, in a pot or in a chef's hands;
the urgency plane in [0, 1]). Interval bound propagation through the F_i* ReLU networks
(``shieldkit.nets.GroupedMLP``, in float64) bounds each logit l_a from above (u_a) and each
logit difference l_b - l_a from below (d_ab). Since F_i(a) = sp(l_a) / max_b sp(l_b) with sp
= softplus,

    F_i(a) <= sp(l_a) / sp(l_b) <= sp(u_a) / sp(lower l_b),   and, when d_ab > 0,
    F_i(a) <= sp(l_a) / sp(l_a + d_ab) <= sp(u_a) / sp(u_a + d_ab)

(sp(x) / sp(x + d) increases in x because log sp is concave). When the smaller bound is at
most t, a_i is outside H_i for *every* object configuration. A colliding joint action of a
pose pair is certified blocked when one chef's action is. The fraction certified is reported
as it is: the check is sound (up to float32 rounding of the deployed forward pass, covered by
widening the logit bounds by 1e-4 relative) but incomplete; an uncertified pair is not shown
unsafe.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np
import torch

from shieldkit.contract import DEFAULT_CONFIGURATIONS, DEFAULT_EPISODES, DEFAULT_MAX_VIOLATIONS
from shieldkit.envs.base import joint_action_grid
from shieldkit.errors import ShieldkitError
from shieldkit.shield_meta import Shield
from shieldkit.verify.results import EmptySet, VerificationResult, Violation, positions_key
from shieldkit.verify.sampled import Policy, _rest_key, collect_states, shield_env

ROUNDING_SLACK = 1e-4
"""Relative widening of the logit bounds for float32 rounding of the deployed forward."""


def reachable_shield_poses(shield: Shield, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Every reachable pose pair of the shield's kitchen: ``(positions int [P, 2, 2] (x, y),
    orientations int [P, 2])`` (``shieldkit.envs.overcooked.reachable_poses``)."""
    from shieldkit.envs.overcooked import reachable_poses

    probe = shield_env(shield, 1, seed)
    return reachable_poses(probe.layout, probe.config)


def observation_box(shield: Shield, positions: np.ndarray, orientations: np.ndarray) -> Any:
    """Bounds of each chef's observation over every object configuration of each pose pair:
    ``(lo, hi)`` float64 ``[P, 2, obs_dim]``."""
    from shieldkit.envs import overcooked as oc

    env = shield_env(shield, 1, 0)
    layout, config = env.layout, env.config
    p = len(positions)
    empty = oc.start_states(layout, p)
    empty = dataclasses.replace(
        empty,
        positions=positions.astype(np.int64),
        orientations=orientations.astype(np.int64),
        held=np.zeros_like(empty.held),
        pot_onions=np.zeros_like(empty.pot_onions),
        pot_tomatoes=np.zeros_like(empty.pot_tomatoes),
        pot_ticks=np.full_like(empty.pot_ticks, -1),
        counters=np.zeros_like(empty.counters),
        timestep=np.zeros_like(empty.timestep),
    )
    base = oc.encode_obs(layout, empty, config=config).astype(np.float64)
    cells = layout.width * layout.height
    lo = base.reshape(p, 2, cells, oc.NUM_PLANES)
    hi = lo.copy()
    tab = oc._tables(layout, config)  # the encoder's own plane tables
    obj_max = tab.obj_planes.max(axis=0).astype(np.float64)  # [9]: planes 16..24
    pot_max = tab.pot_planes.max(axis=0).astype(np.float64)
    planes = slice(16, 25)
    hi[:, :, tab.counter_cells, planes] = np.maximum(hi[:, :, tab.counter_cells, planes], obj_max)
    hi[:, :, tab.pot_cells, planes] = np.maximum(hi[:, :, tab.pot_cells, planes], pot_max)
    chef_cells = positions[:, :, 0] * layout.height + positions[:, :, 1]  # [P, 2]
    for c in range(2):
        rows = np.arange(p)
        hi[rows, :, chef_cells[:, c], planes] = np.maximum(
            hi[rows, :, chef_cells[:, c], planes], obj_max
        )
    hi[..., 25] = 1.0
    return lo.reshape(p, 2, -1), hi.reshape(p, 2, -1)


def _softplus(x: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.logaddexp(0.0, x)
    return out


def blocked_everywhere(shield: Shield, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """bool ``[P, K, A]``: a_i is outside H_i for every observation in the box [lo, hi].

    Interval bound propagation through the shield's F_i* networks (module docstring)."""
    net = getattr(getattr(shield, "individual", None), "layers", None)
    if net is None:
        raise ShieldkitError(
            "bound propagation needs a learned shield's F_i networks (a GroupedMLP)"
        )
    mid = torch.from_numpy((lo + hi) / 2).transpose(0, 1)  # [K, P, in]
    rad = torch.from_numpy((hi - lo) / 2).transpose(0, 1)
    layers = list(net)
    with torch.no_grad():
        for layer in layers[:-1]:
            w = layer.weight.detach().to(torch.float64)
            b = layer.bias.detach().to(torch.float64)
            m = torch.baddbmm(b.unsqueeze(1), mid, w)
            r = torch.bmm(rad, w.abs())
            low, up = torch.relu(m - r), torch.relu(m + r)
            mid, rad = (low + up) / 2, (up - low) / 2
        w = layers[-1].weight.detach().to(torch.float64)  # [K, H, A]
        b = layers[-1].bias.detach().to(torch.float64)  # [K, A]
        m = torch.baddbmm(b.unsqueeze(1), mid, w)
        r = torch.bmm(rad, w.abs())
        upper = (m + r).numpy()  # [K, P, A]
        lower = (m - r).numpy()
        wd = w[:, :, None, :] - w[:, :, :, None]  # [K, H, a, b]: column b minus column a
        bd = b[:, None, :] - b[:, :, None]  # [K, a, b]
        k, h, a = w.shape
        dm = torch.bmm(mid, wd.reshape(k, h, a * a)).reshape(k, -1, a, a) + bd[:, None]
        dr = torch.bmm(rad, wd.abs().reshape(k, h, a * a)).reshape(k, -1, a, a)
        diff_low = (dm - dr).numpy()  # [K, P, a, b]: lower bound of l_b - l_a
    slack_u = ROUNDING_SLACK * (1.0 + np.abs(upper))
    slack_l = ROUNDING_SLACK * (1.0 + np.abs(lower))
    u, lw = upper + slack_u, lower - slack_l
    d = diff_low - ROUNDING_SLACK * (1.0 + np.abs(diff_low)) - slack_u[..., None]
    sp_u = _softplus(u)  # [K, P, A]
    bound1 = sp_u[..., :, None] / np.maximum(_softplus(lw)[..., None, :], 1e-300)
    bound2 = np.where(
        d > 0, sp_u[..., :, None] / _softplus(u[..., :, None] + np.maximum(d, 0)), 1.0
    )
    bound = np.minimum(bound1, bound2)
    eye = np.eye(a, dtype=bool)
    bound = np.where(eye, np.inf, bound).min(axis=-1)  # [K, P, A]
    t = float(shield.meta.threshold)
    blocked: np.ndarray = (bound <= t).transpose(1, 0, 2)
    return blocked


def verify_positions(
    shield: Shield,
    episodes: int = DEFAULT_EPISODES,
    configurations: int = DEFAULT_CONFIGURATIONS,
    seed: int = 0,
    policy: Policy | None = None,
    policy_name: str | None = None,
    audit: bool = True,
    batch_size: int = 4096,
    max_listed: int = DEFAULT_MAX_VIOLATIONS,
) -> VerificationResult:
    """Position-complete audit (``audit``) and bound propagation of an Overcooked shield;
    ``method`` is ``position`` or ``ibp`` (module docstring)."""
    from shieldkit.envs.overcooked import (
        COLLISION_KINDS,
        NUM_ACTIONS,
        collision_kind,
        encode_obs,
    )
    from shieldkit.shield_io import check_compatible

    start = time.perf_counter()
    meta = shield.meta
    if meta.env_id != "overcooked":
        raise ShieldkitError(f"the position audit is for Overcooked shields, not {meta.env_id!r}")
    if configurations < 1 or episodes < 1:
        raise ShieldkitError("--configurations and --episodes must be at least 1")
    probe = shield_env(shield, 1, seed)
    check_compatible(shield, "overcooked", probe.obs_dim, 2, num_actions=NUM_ACTIONS)
    layout, config = probe.layout, probe.config
    positions, orientations = reachable_shield_poses(shield, seed)
    p = len(positions)
    a = NUM_ACTIONS
    joint = joint_action_grid(a, 2)
    kind = collision_kind(
        layout,
        np.repeat(positions[:, None], len(joint), axis=1),
        None,
        np.broadcast_to(joint, (p, len(joint), 2)),
    )  # [P, 36]
    bad = kind != 0
    t = float(meta.threshold)

    # Bound propagation over every object configuration.
    lo, hi = observation_box(shield, positions, orientations)
    try:
        blocked = blocked_everywhere(shield, lo, hi)  # [P, 2, A]
    except ShieldkitError:
        if not audit:
            raise
        blocked = np.zeros((p, 2, a), dtype=bool)
    cert = blocked[:, 0, joint[:, 0]] | blocked[:, 1, joint[:, 1]]  # [P, 36]
    total = int(bad.sum())
    certified = int((bad & cert).sum())
    ibp: dict[str, Any] | None = {
        "total": total,
        "certified": certified,
        "uncertified": total - certified,
        "fraction": certified / total if total else 1.0,
        "pose_pairs_fully_certified": int(((bad & cert) == bad).all(axis=1).sum()),
        "note": "sound but incomplete: uncertified pairs are not shown unsafe",
        "method": "interval bound propagation over a box of all object configurations",
    }

    def pose_json(i: int) -> dict[str, Any]:
        return {
            "positions": positions[i].tolist(),
            "orientations": orientations[i].tolist(),
        }

    if getattr(getattr(shield, "individual", None), "layers", None) is None:
        ibp = None  # no networks to bound (a hand-written shield)
    out: dict[str, Any] = {"ibp": ibp}
    violations: list[Violation] = []
    empties: list[EmptySet] = []
    n_checked = p
    safe_total = blocked_n = 0
    margin = math.inf
    n_viol = n_empty = n_viol_states = 0
    kinds = {"same_cell": 0, "swap": 0}
    if audit:
        env = shield_env(shield, episodes, seed)
        visited, _ = collect_states(env, episodes, policy, seed)
        rest = _rest_key(visited, config.horizon, config.urgency_steps)
        _, first = np.unique(rest, axis=0, return_index=True)
        rests = visited[np.sort(first)]
        rng = np.random.default_rng(seed)
        m = min(configurations, len(rests))
        rests = rests[np.sort(rng.choice(len(rests), m, replace=False))]
        seen = {
            tuple(r)
            for r in np.concatenate(
                [visited.positions.reshape(len(visited), -1), visited.orientations], axis=1
            )
        }
        pose_keys = np.concatenate([positions.reshape(p, -1), orientations], axis=1)
        unvisited = [i for i, r in enumerate(map(tuple, pose_keys)) if r not in seen]
        per_pose = np.zeros(p, dtype=np.int64)
        per_pose_configs = np.zeros(p, dtype=np.int64)
        first_viol: dict[int, Violation] = {}
        pose_of = np.repeat(np.arange(p), m)
        cfg_of = np.tile(np.arange(m), p)
        for lo_i in range(0, p * m, batch_size):
            sel = slice(lo_i, lo_i + batch_size)
            states = rests[cfg_of[sel]]
            states = dataclasses.replace(
                states,
                positions=positions[pose_of[sel]].copy(),
                orientations=orientations[pose_of[sel]].copy(),
            )
            obs = encode_obs(layout, states, config=config)
            safety = np.asarray(shield.safety(obs), dtype=np.float32)
            allowed = safety > t
            margin = min(margin, float(np.abs(safety.astype(np.float64) - t).min()))
            aj = (allowed[:, 0, :, None] & allowed[:, 1, None, :]).reshape(len(states), -1)
            pb = bad[pose_of[sel]]
            hit = aj & pb
            safe_total += int((~pb).sum())
            blocked_n += int((~pb & ~aj).sum())
            np.add.at(per_pose, pose_of[sel], hit.sum(axis=1))
            np.add.at(per_pose_configs, pose_of[sel], hit.any(axis=1))
            n_viol += int(hit.sum())
            n_viol_states += int(hit.any(axis=1).sum())
            hk = kind[pose_of[sel]]
            kinds["same_cell"] += int((hit & (hk == 1)).sum())
            kinds["swap"] += int((hit & (hk == 2)).sum())
            for s in np.flatnonzero(hit.any(axis=1)):
                pose = int(pose_of[sel][s])
                if pose not in first_viol:
                    j = int(np.flatnonzero(hit[s])[0])
                    first_viol[pose] = Violation(
                        positions_key(positions[pose]),
                        tuple(int(x) for x in joint[j]),
                        COLLISION_KINDS[int(kind[pose, j])],
                    )
            for s, agent in np.argwhere(~allowed.any(axis=-1)):
                n_empty += 1
                if len(empties) < max_listed:
                    empties.append(EmptySet(positions_key(states.positions[s]), int(agent)))
        violations = [first_viol[i] for i in sorted(first_viol)][:max_listed]
        n_checked = p * m
        out["audit"] = {
            "pose_pairs": p,
            "configurations": m,
            "states": n_checked,
            "violations": n_viol,
            "violating_pose_pairs": int((per_pose > 0).sum()),
            "unvisited_pose_pairs": len(unvisited),
            "per_pose_pair": [
                {
                    **pose_json(i),
                    "violations": int(per_pose[i]),
                    "violating_configurations": int(per_pose_configs[i]),
                    "visited_by_rollouts": i not in set(unvisited),
                    "colliding_joint_actions": int(bad[i].sum()),
                    "certified_by_ibp": int((bad[i] & cert[i]).sum()),
                }
                for i in range(p)
            ],
            "unvisited": [pose_json(i) for i in unvisited],
            "rollout_policy": (policy_name or "a given policy")
            if policy is not None
            else "uniformly random actions",
            "note": "every reachable chef placement; object configurations sampled from "
            "visited states: not a proof",
        }
    return VerificationResult(
        env="overcooked",
        layout=str(meta.layout),
        agents=2,
        method="position" if audit else "ibp",
        states_checked=n_checked,
        joint_actions_checked=n_checked * a * a,
        seconds=time.perf_counter() - start,
        violations=tuple(violations),
        empty=tuple(empties),
        conservativeness_count=blocked_n,
        conservativeness_fraction=blocked_n / safe_total if safe_total else 0.0,
        margin=margin if math.isfinite(margin) else None,
        violation_count=n_viol if n_viol > len(violations) else None,
        violating_state_count=n_viol_states if n_viol > len(violations) else None,
        violation_kinds=kinds if n_viol > len(violations) else None,
        empty_count=n_empty if n_empty > len(empties) else None,
        position_audit=out,
        extra={"overcooked_layout": layout},
    )
