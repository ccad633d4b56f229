"""The fleet report (reports/fleet/): shielded MAPPO at K = 32 on the warehouse, deployed.

Two steps, each a subcommand:

- ``evaluate --seed S``: for seed S's shielded and unshielded runs under ``RUNS``, checks
  the final shield on the training map and on an unseen map (``verify_compositional``; on a
  map where it fails, a copy repaired there with ``repair_exceptions`` is what is deployed as
  "shielded"), deploys at K = 32, 100, 300 on both maps (lifelong goals, collisions blocked):
  the shielded policy inside its certified shield and inside the same shield with every free
  move added (``free_moves``, re-checked; ``--check-steps`` agent-steps each: the collision
  count is a simulation check of the certificate), and for ``--compare-steps``
  each: the same policy with the shield removed, the unshielded run's policy, the shielded
  policy inside the hand-written rule ``examples/local_rules/yield_contested_cells.json``;
  then the statistical liveness audit (``verify.fleet_audit``) of the final shield, once with
  uniformly random allowed actions and once with the trained policy inside the shield. Writes
  ``RUNS/eval-sS.json`` after every deployment, so a cut-short evaluation leaves its part.
- ``random-walk``: the uniform random policy's throughput at K = 32 on both maps
  (``random_walk``), ``RUNS/random_walk.json``.
- ``moves``: what the deployed policies' moves are (follow, contested, free) at each K on the
  training map (``move_kinds``), ``RUNS/move_kinds.json``.
- ``share``: the share of matmul peak of one MAPPO and one shield update step at the runs'
  shapes, the peak measured around them in the same process (``update_share``); writes
  ``RUNS/update_share.json``.
- ``report``: reads the runs' ``summary.json`` and ``metrics.csv`` and the eval files, writes
  ``reports/fleet/summary.json`` (``summarize``) and the figures, and prints the README's
  tables (``tables``); anything missing is listed in ``not_measured``. ``--arm NAME=RUNS``
  (repeatable) adds another folder of runs evaluated the same way, e.g. the policies
  fine-tuned inside their certified shields, under ``arms``.

    .venv/bin/python -m experiments.fleet_report evaluate --seed 0
    .venv/bin/python -m experiments.fleet_report report
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

RUNS = Path("runs/fleet")
"""Where the training runs and the evaluation files live."""
OUT = Path("reports/fleet")
"""The report folder."""
TRAIN_MAP = "warehouse-10-20-10-2-1"
"""The training map (61 x 129, 3,869 free cells)."""
UNSEEN_MAP = "warehouse-8-16-8-2-1"
"""A generated warehouse the runs never saw (49 x 91, 2,411 free cells)."""
FLEET_SIZES = (32, 100, 300)
"""K at deployment."""
SEEDS = (0, 1, 2)
"""Training seeds."""
RULE = Path("examples/local_rules/yield_contested_cells.json")
"""The hand-written certified local rule."""
VARIANTS = ("shielded", "free_moves", "shield_removed", "unshielded", "rule")
"""What is deployed: the shielded run's policy in its shield, the same in its shield with
every free move added (``LearnedLocalShield.free_moves``, re-certified), the same policy with
no shield, the unshielded run's policy, the shielded run's policy in the hand-written rule."""
SHIELDED = ("shielded", "free_moves")
"""The variants deployed for ``check_steps`` (the certified ones of the shielded run)."""


def _write(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)


def certify_here(shield: Any, layout: Any) -> tuple[Any, float, bool | None]:
    """The compositional check of ``shield`` on ``layout`` (freeze on goal), and where it
    fails, the shield repaired there in place (``repair_exceptions``) and checked again:
    (the first check's result, its seconds, the verdict after repair or None)."""
    from shieldkit.local_learning import repair_exceptions
    from shieldkit.verify.compositional import verify_compositional

    t0 = time.perf_counter()
    check = verify_compositional(shield, layout, freeze_on_goal=True, max_listed=0)
    seconds = time.perf_counter() - t0
    if check.certified:
        return check, seconds, None
    repair_exceptions(shield, [layout], True)
    again = verify_compositional(shield, layout, freeze_on_goal=True, max_listed=0)
    return check, seconds, bool(again.certified)


def evaluate(
    seed: int,
    runs: Path = RUNS,
    check_steps: int = 1_000_000,
    compare_steps: int = 200_000,
    audit_episodes: int = 20,
    audit_steps: int = 1000,
    sizes: tuple[int, ...] = FLEET_SIZES,
    maps: tuple[str, ...] = (TRAIN_MAP, UNSEEN_MAP),
) -> dict[str, Any]:
    """The ``evaluate`` step of seed ``seed`` (module docstring); returns what it wrote."""
    import torch

    from shieldkit.envs.maps import load_map
    from shieldkit.fleet_train import deploy, load_policy, masked_sampler
    from shieldkit.local_shield import load_local_table
    from shieldkit.shield_io import load_shield
    from shieldkit.verify.compositional import map_layout
    from shieldkit.verify.fleet_audit import audit_fleet

    torch.set_num_threads(1)
    shielded_dir, unshielded_dir = runs / f"shielded-s{seed}", runs / f"unshielded-s{seed}"
    policy, radius = load_policy(shielded_dir / "policy.safetensors")
    plain, _ = load_policy(unshielded_dir / "policy.safetensors")
    rule = load_local_table(RULE)
    out: dict[str, Any] = {"seed": seed, "maps": {}, "deploy": [], "audit": None}
    path = runs / f"eval-s{seed}.json"
    for map_name in maps:
        layout = map_layout(map_name)
        shield: Any = load_shield(shielded_dir / "shield.safetensors")
        check, seconds, after = certify_here(shield, layout)
        entry: dict[str, Any] = {
            "certified": check.certified,
            "violations": len(check.patterns),
            "check_seconds": seconds,
            "repaired_here": after is not None,
        }
        if after is not None:
            entry["certified_after_repair"] = after
        relaxed: Any = load_shield(shielded_dir / "shield.safetensors")
        relaxed.free_moves = True
        widened, _, relaxed_after = certify_here(relaxed, layout)
        entry["free_moves_certified"] = widened.certified
        if relaxed_after is not None:
            entry["free_moves_certified_after_repair"] = relaxed_after
        out["maps"][map_name] = entry
        for k in sizes:
            runs_of = (
                ("shielded", policy, shield, check_steps),
                ("free_moves", policy, relaxed, check_steps),
                ("shield_removed", policy, None, compare_steps),
                ("unshielded", plain, None, compare_steps),
                ("rule", policy, rule, compare_steps),
            )
            for variant, pol, sh, steps in runs_of:
                d = deploy(pol, sh, map_name, k, steps, seed=1000 + seed, obs_radius=radius)
                out["deploy"].append(
                    {
                        "map": map_name,
                        "agents": k,
                        "variant": variant,
                        "agent_steps": d.agent_steps,
                        "collisions": d.collisions,
                        "goals": d.goals,
                        "throughput": d.throughput,
                        "stay_only_share": d.stay_only_share,
                        "seconds": d.seconds,
                    }
                )
                _write(path, out)
    final: Any = load_shield(shielded_dir / "shield.safetensors")
    audit = audit_fleet(final, load_map(TRAIN_MAP), 32, audit_episodes, audit_steps, seed)
    out["audit"] = audit.to_json()
    trained = audit_fleet(
        final,
        load_map(TRAIN_MAP),
        32,
        audit_episodes,
        audit_steps,
        seed,
        policy=masked_sampler(policy, seed),
        policy_name=f"the shielded run's policy (seed {seed}), sampled inside each allowed set",
    )
    out["audit_policy"] = trained.to_json()
    _write(path, out)
    return out


class MoveKinds:
    """Counts the kinds of a deployment's moves, step by step (``fleet_train.deploy``'s
    ``observe``; the kinds are ``move_kinds``'s)."""

    def __init__(self, target: Any, size: int) -> None:
        self.target = target
        """Wall-blocked next cell of every (cell, action), ``[H*W, A]``."""
        self.size = size
        """H * W."""
        self.counts = dict.fromkeys(("moves", "follow", "contested", "follow_safe"), 0)
        """Agent-steps of each kind so far."""

    def __call__(self, cells: Any, acts: Any, allowed: Any, info: dict[str, Any]) -> None:
        """Count one step: cells before it and actions int [B, K], the step's info."""
        import numpy as np

        target, size = self.target, self.size
        base = (np.arange(cells.shape[0]) * size)[:, None]
        tgt = target[cells, acts]
        moving = tgt != cells
        occ = np.zeros(cells.shape[0] * size, dtype=bool)
        occ[(cells + base).ravel()] = True
        follow = moving & occ[tgt + base]
        near = occ[target[tgt, 1:] + base[..., None]].sum(-1)
        # The mover itself is next to its target: another agent makes it contested.
        contested = moving & ~follow & (near > 1)
        self.counts["moves"] += int(moving.sum())
        self.counts["follow"] += int(follow.sum())
        self.counts["contested"] += int(contested.sum())
        self.counts["follow_safe"] += int((follow & ~info["colliding"]).sum())


def move_kinds(
    seed: int,
    runs: Path = RUNS,
    agent_steps: int = 200_000,
    sizes: tuple[int, ...] = FLEET_SIZES,
    map_name: str = TRAIN_MAP,
) -> list[dict[str, Any]]:
    """What the moves of the deployed policies are, per K on ``map_name``: the unshielded
    run's policy with no mask, and the shielded run's policy inside its shield, without and
    with the free moves added. A move is an
    action that leaves the cell (not stay, not into a wall); its target cell either holds an
    agent now (*follow*: safe only if that agent leaves, which no decentralized shield here
    can know, since every allowed set keeps "stay"), is empty but next to another agent
    (*contested*), or neither (*free*). Also the share of follow moves that turned out safe
    (the mover was not in a colliding pair). Shares are of all agent-steps."""

    from shieldkit.envs.fleet import transition_tables
    from shieldkit.envs.maps import load_map
    from shieldkit.fleet_train import deploy, load_policy
    from shieldkit.shield_io import load_shield

    grid = load_map(map_name)
    target, _ = transition_tables(grid.walls)
    size = grid.walls.size
    out = []
    variants = (
        ("unshielded", runs / f"unshielded-s{seed}", False),
        ("shielded", runs / f"shielded-s{seed}", True),
        ("free_moves", runs / f"shielded-s{seed}", True),
    )
    for variant, run_dir, shielded in variants:
        policy, radius = load_policy(run_dir / "policy.safetensors")
        shield: Any = load_shield(run_dir / "shield.safetensors") if shielded else None
        if shield is not None:
            shield.free_moves = variant == "free_moves"
        for k in sizes:
            counter = MoveKinds(target, size)
            run = deploy(
                policy, shield, map_name, k, agent_steps, seed=1000 + seed, obs_radius=radius,
                observe=counter,
            )  # fmt: skip
            counts = {**counter.counts, "stay_only": run.stay_only_steps}
            total = run.agent_steps
            out.append(
                {
                    "seed": seed,
                    "variant": variant,
                    "agents": k,
                    "agent_steps": total,
                    **{f"{name}_share": n / total for name, n in counts.items()},
                    "follow_safe_of_follow": (
                        counts["follow_safe"] / counts["follow"] if counts["follow"] else None
                    ),
                }
            )
    return out


def update_share(reps: int = 5) -> dict[str, float]:
    """The share of float32 matmul peak that one MAPPO update step and one shield update step
    reach, at the report's shapes (2,560 agent rows of the 367-value window through 128-128
    actor and critic; 4,096 pair rows through the 128-128 shield), each timed between two
    peak measurements in this process, so both sides of the ratio see the same load."""
    import numpy as np
    import torch

    from shieldkit.envs.local_view import ViewSpec
    from shieldkit.fleet_mappo import AgentBatch, FleetMappoConfig, FleetPolicy, policy_loss
    from shieldkit.fleet_train import PairReplay, _mlp_flops, matmul_peak, shield_step
    from shieldkit.local_shield import LearnedLocalShield
    from shieldkit.nets import adam

    torch.set_num_threads(1)
    cfg = FleetMappoConfig()
    rows = 8 * 10 * 32
    policy = FleetPolicy(367, 5, (128, 128))
    opt = adam(policy.parameters(), 1e-4)
    mask = torch.ones(rows, 5, dtype=torch.bool)
    batch = AgentBatch(
        torch.randint(0, 2, (rows, 367), dtype=torch.uint8),
        torch.randint(0, 5, (rows,)),
        mask,
        torch.full((rows,), -1.6),
        torch.randn(rows),
        torch.randn(rows),
    )
    shield = LearnedLocalShield(ViewSpec(()), (128, 128), seed=0)
    s_opt = adam(shield.net.parameters(), 1e-4)
    rng = np.random.default_rng(0)
    replay = PairReplay(100_000)
    codes = rng.integers(0, 3**12, 100_000)
    partner = np.where(rng.random(100_000) < 0.3, rng.integers(0, 3**12, 100_000), -1)
    replay.add(
        codes,
        rng.integers(0, 5, 100_000),
        partner,
        rng.integers(0, 5, 100_000),
        rng.random(100_000) < 0.05,
    )
    peaks = [matmul_peak(1024, 1.0)]

    def timed(fn: Any) -> float:
        fn()
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        return best

    def mappo() -> None:
        loss, _ = policy_loss(policy, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()

    views = [0]

    def shield_once() -> None:
        views[0] = shield_step(shield, s_opt, replay, replay.sample(rng, 4096), cfg)[2]

    t_mappo = timed(mappo)
    peaks.append(matmul_peak(1024, 1.0))
    t_shield = timed(shield_once)
    peaks.append(matmul_peak(1024, 1.0))
    peak = max(peaks)
    f_mappo = policy.matmul_flops(rows)[1]
    f_shield = 3 * _mlp_flops(shield.net, views[0])
    return {
        "matmul_peak_flops": peak,
        "mappo_step_seconds": t_mappo,
        "mappo_step_flops": f_mappo,
        "mappo_share": f_mappo / t_mappo / peak,
        "shield_step_seconds": t_shield,
        "shield_step_flops": f_shield,
        "shield_share": f_shield / t_shield / peak,
    }


def random_walk(agent_steps: int = 600_000, agents: int = 32, seed: int = 7) -> dict[str, Any]:
    """Goals per agent per 1,000 steps of the uniform random policy (a policy whose logits are
    all 0), no shield, on both maps: the level an untrained fleet reaches."""
    import torch

    from shieldkit.fleet_mappo import FleetPolicy
    from shieldkit.fleet_train import deploy

    torch.set_num_threads(1)
    policy = FleetPolicy(367, 5, (8,))
    with torch.no_grad():
        for param in policy.actor[-1].parameters():
            param.zero_()
    out = {}
    for m in (TRAIN_MAP, UNSEEN_MAP):
        d = deploy(policy, None, m, agents, agent_steps, seed=seed)
        out[m] = {"agents": agents, "agent_steps": d.agent_steps, "goals": d.goals,
                  "throughput": d.throughput}  # fmt: skip
    return out


def _read_metrics(path: Path) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with path.open() as fh:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(fh)]


def summarize(runs: Path = RUNS) -> dict[str, Any]:
    """The report's numbers from the run and eval files under ``runs`` (missing ones are
    left out and listed in ``not_measured``)."""
    summary: dict[str, Any] = {"training": {}, "deploy": [], "maps": {}, "audit": {}}
    missing: list[str] = []
    for seed in SEEDS:
        for mode in ("shielded", "unshielded"):
            name = f"{mode}-s{seed}"
            f = runs / name / "summary.json"
            if not f.is_file():
                missing.append(f"training run {name}")
                continue
            s = json.loads(f.read_text())
            summary["training"][name] = {
                "agent_steps": s["agent_steps"],
                "train_seconds": s["train_seconds"],
                "agent_steps_per_second": s["agent_steps_per_second"],
                "phases": s["phases"],
                "peak_share": s.get("peak_share"),
                "matmul_peak_flops": s.get("matmul_peak_flops"),
                "final_goals_per_agent_1000": s["final"].get("goals_per_agent_1000"),
                "certification": s.get("certification") or None,
            }
        ev = runs / f"eval-s{seed}.json"
        if not ev.is_file():
            missing.append(f"evaluation of seed {seed}")
            continue
        e = json.loads(ev.read_text())
        for row in e["deploy"]:
            summary["deploy"].append({"seed": seed, **row})
        summary["maps"][str(seed)] = e["maps"]
        for key, label in (("audit", "random policy"), ("audit_policy", "trained policy")):
            a = e.get(key)
            if not a:
                missing.append(f"liveness audit ({label}) of seed {seed}")
                continue
            summary.setdefault(key, {})[str(seed)] = {
                **{
                    k: a[k]
                    for k in ("agents", "episodes", "steps", "success", "unsafe_steps", "policy")
                    if k in a
                },
                "deadlocks": {"episodes": a["deadlocks"]["episodes"]},
            }
    walk = runs / "random_walk.json"
    if walk.is_file():
        summary["random_walk"] = json.loads(walk.read_text())
    else:
        missing.append("the uniform random policy's throughput")
    share = runs / "update_share.json"
    if share.is_file():
        summary["update_share"] = json.loads(share.read_text())
        first = runs / "shielded-s0" / "summary.json"
        if first.is_file():
            cfg = json.loads(first.read_text())["config"]
            steps = max(1, cfg["rollout_steps"] * cfg["num_envs"] // 1000) * cfg["shield_updates"]
            summary["update_share"]["round"] = {
                "mappo_steps": cfg["updates"],
                "shield_steps": steps,
                "share": update_phase_share(summary["update_share"], cfg["updates"], steps),
            }
    else:
        missing.append("share of matmul peak in the update steps")
    kinds = runs / "move_kinds.json"
    if kinds.is_file():
        summary["move_kinds"] = mean_move_kinds(json.loads(kinds.read_text()))
    else:
        missing.append("the kinds of the deployed policies' moves")
    summary["not_measured"] = missing
    summary["targets"] = targets(summary)
    return summary


MOVE_SHARES = ("moves_share", "follow_share", "contested_share", "stay_only_share")
"""The shares of agent-steps that ``move_kinds`` measures (means over the seeds)."""


def mean_move_kinds(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``move_kinds`` rows averaged over the seeds per (variant, K), with the range of the
    share of follow moves that were safe."""
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["variant"], int(row["agents"])), []).append(row)
    out = []
    for (variant, k), rs in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        safe = [r["follow_safe_of_follow"] for r in rs if r["follow_safe_of_follow"] is not None]
        out.append(
            {
                "variant": variant,
                "agents": k,
                "seeds": len(rs),
                **{name: sum(r[name] for r in rs) / len(rs) for name in MOVE_SHARES},
                "follow_safe_of_follow": [min(safe), max(safe)] if safe else None,
            }
        )
    return out


def update_phase_share(share: dict[str, Any], updates: int, shield_steps: int) -> float:
    """The share of matmul peak of one round's update phases together: ``updates`` MAPPO steps
    and ``shield_steps`` shield steps at the step times and FLOPs ``update_share`` measured."""
    flops = updates * share["mappo_step_flops"] + shield_steps * share["shield_step_flops"]
    seconds = updates * share["mappo_step_seconds"] + shield_steps * share["shield_step_seconds"]
    return float(flops / seconds / share["matmul_peak_flops"])


def aggregate(deploy: list[dict[str, Any]]) -> dict[tuple[str, int, str], dict[str, float]]:
    """Per (map, K, variant): seeds, summed agent-steps and collisions, mean throughput and
    stay-only share over the seeds."""
    groups: dict[tuple[str, int, str], list[dict[str, Any]]] = {}
    for row in deploy:
        groups.setdefault((row["map"], int(row["agents"]), row["variant"]), []).append(row)
    out = {}
    for key, rows in groups.items():
        n = len(rows)
        out[key] = {
            "seeds": n,
            "agent_steps": sum(r["agent_steps"] for r in rows),
            "min_agent_steps": min(r["agent_steps"] for r in rows),
            "collisions": sum(r["collisions"] for r in rows),
            "throughput": sum(r["throughput"] for r in rows) / n,
            "stay_only_share": sum(r["stay_only_share"] for r in rows) / n,
        }
    return out


def targets(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 34's throughput targets per (map, K), from the seed means of ``aggregate``:
    the shielded fleet's throughput over unshielded MAPPO's (target: at least 0.9, within
    10%) and over the hand-written rule's (target: above 1), with the per-seed ratios."""
    agg = aggregate(summary["deploy"])
    per_seed: dict[tuple[str, int, str, int], float] = {
        (r["map"], int(r["agents"]), r["variant"], int(r["seed"])): r["throughput"]
        for r in summary["deploy"]
    }
    out = []
    for m, k, variant in sorted({(m, k, v) for m, k, v in agg if v in SHIELDED}):
        if not all((m, k, v) in agg for v in ("unshielded", "rule")):
            continue
        shielded = agg[m, k, variant]["throughput"]
        seeds = sorted({sd for mm, kk, v, sd in per_seed if (mm, kk, v) == (m, k, variant)})
        ratios = [
            per_seed[m, k, variant, sd] / per_seed[m, k, "unshielded", sd]
            for sd in seeds
            if per_seed.get((m, k, "unshielded", sd))
        ]
        vs_plain = (
            shielded / agg[m, k, "unshielded"]["throughput"]
            if agg[m, k, "unshielded"]["throughput"]
            else None
        )
        vs_rule = (
            shielded / agg[m, k, "rule"]["throughput"] if agg[m, k, "rule"]["throughput"] else None
        )
        out.append(
            {
                "map": m,
                "agents": k,
                "variant": variant,
                "shielded_over_unshielded": vs_plain,
                "per_seed_over_unshielded": ratios,
                "within_10_percent": vs_plain is not None and vs_plain >= 0.9,
                "shielded_over_rule": vs_rule,
                "above_rule": vs_rule is not None and vs_rule > 1.0,
            }
        )
    return out


def tables(summary: dict[str, Any]) -> str:
    """The README's markdown tables of ``summary``."""
    lines = [
        "| map | K | variant | seeds | agent-steps (per seed) | collisions (all seeds) | "
        "goals / agent / 1,000 steps | stay-only share |",
        "|---|---|---|---|---|---|---|---|",
    ]
    agg = aggregate(summary["deploy"])
    for (m, k, v), a in sorted(
        agg.items(), key=lambda kv: (kv[0][0], kv[0][1], VARIANTS.index(kv[0][2]))
    ):
        lines.append(
            f"| {m} | {k} | {v} | {a['seeds']} | {a['min_agent_steps']:,} | {a['collisions']:,} "
            f"| {a['throughput']:.3f} | {a['stay_only_share']:.4f} |"
        )
    rows = targets(summary)
    if rows:
        lines += [
            "",
            "| map | K | variant | / unshielded MAPPO (seed mean) | per seed | within 10% | "
            "/ rule | above the rule |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for t in rows:
            seeds = ", ".join(f"{r:.2f}" for r in t["per_seed_over_unshielded"])
            plain = t["shielded_over_unshielded"]
            rule = t["shielded_over_rule"]
            lines.append(
                f"| {t['map']} | {t['agents']} | {t['variant']} | "
                f"{'n/a' if plain is None else f'{plain:.3f}'} | {seeds} | "
                f"{'yes' if t['within_10_percent'] else 'no'} | "
                f"{'n/a' if rule is None else f'{rule:.2f}'} | "
                f"{'yes' if t['above_rule'] else 'no'} |"
            )
    kinds = summary.get("move_kinds") or []
    if kinds:
        lines += [
            "",
            "| K | policy | moves | follow | contested | stay-only | safe follows |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in kinds:
            safe = r["follow_safe_of_follow"]
            lines.append(
                f"| {r['agents']} | {r['variant']} | {r['moves_share']:.3f} | "
                f"{r['follow_share']:.4f} | {r['contested_share']:.4f} | "
                f"{r['stay_only_share']:.4f} | "
                f"{'n/a' if safe is None else f'{safe[0]:.2f}-{safe[1]:.2f}'} |"
            )
    lines += [
        "",
        "| run | agent-steps | train s | agent-steps/s | rollout s | shield s | MAPPO s | "
        "certify s | shield % of peak | MAPPO % of peak | certified | exceptions |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, t in sorted(summary["training"].items()):
        p, share = t["phases"], t.get("peak_share") or {}
        cert = t.get("certification") or {}

        def pct(x: float | None) -> str:
            return "n/a" if x is None else f"{100 * x:.1f}"

        lines.append(
            f"| {name} | {t['agent_steps']:,} | {t['train_seconds']:.0f} | "
            f"{t['agent_steps_per_second']:,.0f} | {p['rollout']:.0f} | {p['shield_update']:.0f} | "
            f"{p['mappo_update']:.0f} | {p['certify']:.0f} | {pct(share.get('shield_update'))} | "
            f"{pct(share.get('mappo_update'))} | {cert.get('certified', 'n/a')} | "
            f"{cert.get('exceptions', 'n/a')} |"
        )
    return "\n".join(lines) + "\n"


def figures(summary: dict[str, Any], runs: Path, out: Path) -> list[Path]:
    """``throughput.png`` (goals per agent per 1,000 steps by variant and K, training map)
    and ``training.png`` (the runs' curves); matplotlib imported here."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    agg = aggregate(summary["deploy"])
    if agg:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
        for ax, m in zip(axes, (TRAIN_MAP, UNSEEN_MAP), strict=True):
            for n, v in enumerate(VARIANTS):
                xs = [i + 0.2 * n for i, k in enumerate(FLEET_SIZES) if (m, k, v) in agg]
                ys = [agg[m, k, v]["throughput"] for k in FLEET_SIZES if (m, k, v) in agg]
                ax.bar(xs, ys, width=0.2, label=v)
            ax.set_xticks(
                [i + 0.3 for i in range(len(FLEET_SIZES))], [f"K={k}" for k in FLEET_SIZES]
            )
            ax.set_title(m)
        axes[0].set_ylabel("goals / agent / 1,000 steps")
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "throughput.png", dpi=110)
        plt.close(fig)
        written.append(out / "throughput.png")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for seed in SEEDS:
        for mode, style in (("shielded", "-"), ("unshielded", "--")):
            rows = _read_metrics(runs / f"{mode}-s{seed}" / "metrics.csv")
            if not rows:
                continue
            x = [r["agent_steps"] for r in rows]
            axes[0].plot(
                x, [r["goals_per_agent_1000"] for r in rows], style, label=f"{mode} s{seed}"
            )
            axes[1].plot(x, [r["collisions_per_agent_1000"] for r in rows], style)
    axes[0].set_ylabel("goals / agent / 1,000 steps")
    axes[1].set_ylabel("collisions / agent / 1,000 steps")
    for ax in axes:
        ax.set_xlabel("agent-steps")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "training.png", dpi=110)
    plt.close(fig)
    written.append(out / "training.png")
    return written


def parse_arm(text: str) -> tuple[str, Path]:
    """``NAME=RUNS`` of ``report --arm``; ValueError naming the text otherwise."""
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise ValueError(f"--arm takes NAME=RUNS, got {text!r}")
    return name, Path(path)


def report(
    runs: Path = RUNS, out: Path = OUT, arms: tuple[tuple[str, Path], ...] = ()
) -> dict[str, Any]:
    """The ``report`` step: ``summary.json`` and the figures in ``out``; prints ``tables``
    (the README's measured tables). Each arm (name, runs folder laid out like ``runs``: the
    same evaluation of other training runs) adds ``summary["arms"][name]`` and its tables."""
    summary = summarize(runs)
    for name, folder in arms:
        if not folder.is_dir():
            raise ValueError(f"arm {name}: no runs folder {folder}")
        summary.setdefault("arms", {})[name] = summarize(folder)
    figures(summary, runs, out)
    _write(out / "summary.json", summary)
    print(tables(summary), end="")
    for name, arm in summary.get("arms", {}).items():
        print(f"\n## arm {name}\n")
        print(tables(arm), end="")
    return summary


def main(argv: list[str] | None = None) -> int:
    """``evaluate`` or ``report`` (module docstring)."""
    p = argparse.ArgumentParser(description="the fleet report")
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("evaluate")
    e.add_argument("--seed", type=int, required=True)
    e.add_argument("--runs", type=Path, default=RUNS)
    e.add_argument("--check-steps", type=int, default=1_000_000)
    e.add_argument("--compare-steps", type=int, default=200_000)
    e.add_argument("--audit-episodes", type=int, default=20)
    w = sub.add_parser("random-walk")
    w.add_argument("--runs", type=Path, default=RUNS)
    mk = sub.add_parser("moves")
    mk.add_argument("--runs", type=Path, default=RUNS)
    sh = sub.add_parser("share")
    sh.add_argument("--runs", type=Path, default=RUNS)
    r = sub.add_parser("report")
    r.add_argument("--runs", type=Path, default=RUNS)
    r.add_argument("--out", type=Path, default=OUT)
    r.add_argument(
        "--arm",
        action="append",
        default=[],
        metavar="NAME=RUNS",
        help="another runs folder evaluated the same way (repeatable)",
    )
    args = p.parse_args(argv)
    try:
        if args.cmd == "evaluate":
            evaluate(
                args.seed, args.runs, args.check_steps, args.compare_steps, args.audit_episodes
            )
        elif args.cmd == "random-walk":
            _write(args.runs / "random_walk.json", random_walk())
        elif args.cmd == "moves":
            rows = [row for seed in SEEDS for row in move_kinds(seed, args.runs)]
            _write(args.runs / "move_kinds.json", rows)
        elif args.cmd == "share":
            _write(args.runs / "update_share.json", {**update_share(), "load": os.getloadavg()[0]})
        else:
            report(args.runs, args.out, tuple(parse_arm(a) for a in args.arm))
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
