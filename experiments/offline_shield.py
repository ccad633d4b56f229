"""Retrain a finished ISR run's shield offline on that run's own data stream, with other
shield settings, and compare how far each result generalises to collisions never taken.

The run's replay buffer is fed back step by step into an empty buffer, and a fresh shield
gets an update round (``shield_losses.shield_update``) every ``shield.update_every`` steps,
as in training; the policy and the data stay the run's (so this measures what a shield
learns from the same transitions, without the feedback of its own masks on the data, which
makes every offline shield worse than the online one). Each final shield is then checked on
all 1,806 ISR states (``generalization.py``'s kinds):

- permitted-collision states (exhaustive);
- of the unsafe individual-action pairs the run never took in the states it visited, the
  share the shield blocks: all of them, ``move+move`` (both into one free cell), the rest;
- safe joint actions blocked, over all states;
- the run's final policy restricted to the shield on the states of the run's last 10%: the
  mass its less-served agent keeps, and the expected number of collisions.

``--variant`` takes space-separated ``--set`` items of ``shield.*`` fields (applied to the
quick preset), plus keys of this script: ``shield_seed=N`` (the fresh shield's torch and
sampling seed, default 0), and ``yield=W`` and ``blame_all=W``, the extra loss terms of
``unsafe_terms.py`` (not in shieldkit) with weight W.

Usage (from the repository root):
    .venv/bin/python -m experiments.offline_shield OUT.md RUN_DIR --variant "" \\
        --variant "shield.hidden=256,256" ...
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

from experiments.generalization import run_pairs
from experiments.unsafe_terms import KINDS, ShieldLoss, loss_with_unsafe_term, update_round
from shieldkit.checkpoint import load_checkpoint
from shieldkit.config import apply_overrides, preset_config
from shieldkit.policy_io import load_policy
from shieldkit.replay import ReplayBuffer
from shieldkit.shield import LearnedShield, shield_architecture
from shieldkit.shield_io import load_shield
from shieldkit.shield_losses import make_shield_optimizer, shield_loss

FIELDS = ("obs", "state", "joint_actions", "unsafe", "done")


def retrain(run: Path, variant: str) -> LearnedShield:
    """A fresh shield with the variant's settings, trained on ``run``'s data stream."""
    items = variant.split()
    extra = dict(i.split("=", 1) for i in items if not i.startswith("shield."))
    config = apply_overrides(
        preset_config("quick", "gridworld"), [i for i in items if i.startswith("shield.")]
    )
    cfg = config.shield
    seed = int(extra.pop("shield_seed", "0"))
    terms = [(kind, float(extra.pop(kind))) for kind in KINDS if kind in extra]
    if extra:
        raise SystemExit(f"unknown variant keys: {', '.join(extra)}")
    stored = load_checkpoint(run / "checkpoint.pt")["buffer"]
    capacity, envs, agents, obs_dim, state_dim = (int(v) for v in stored["sizes"])
    meta = dataclasses.replace(
        load_shield(run).meta,
        architecture=shield_architecture(cfg),
        threshold=cfg.network.threshold,
    )
    loss: ShieldLoss = shield_loss
    for kind, weight in terms:
        loss = loss_with_unsafe_term(kind, weight, loss)
    torch.manual_seed(seed)
    shield = LearnedShield(meta, cfg)
    optimizer = make_shield_optimizer(shield, cfg)
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(capacity, envs, agents, obs_dim, state_dim)
    env_steps, next_round = 0, cfg.update_every
    for t in range(int(stored["added"])):
        buffer.add(*(stored[name][:, t] for name in FIELDS))
        env_steps += envs
        if env_steps >= next_round:
            update_round(shield, optimizer, buffer, cfg, rng, loss)
            next_round += cfg.update_every
    return shield.eval()


def run_data(run: Path) -> dict[str, Any]:
    """``generalization.run_pairs`` of the run, plus its final policy on the last 10%."""
    data = run_pairs(run)
    del data["shield"]  # the workers get the data; the online shield is loaded where used
    held = data["visited_state"].shape[1]
    late = data["visited_state"][:, int(0.9 * held) :].reshape(-1)
    policy, _ = load_policy(run)
    with torch.no_grad():
        logits = policy.actors(torch.from_numpy(data["obs"][late]).float())
    data["late"], data["probs"] = late, torch.softmax(logits, -1).numpy()
    data["never"] = data["unsafe"] & ~data["taken"] & data["visited"][:, None, None]
    data["move_move"] = data["kinds"] == "move+move"
    return data


def metrics(shield: Any, data: dict[str, Any]) -> dict[str, float]:
    """The comparison's numbers for one shield (see the module docstring)."""
    allowed = np.asarray(shield.allowed(data["obs"]))
    permitted = allowed[:, 0, :, None] & allowed[:, 1, None, :]
    unsafe, never, mm = data["unsafe"], data["never"], data["move_move"]

    def blocked(mask: np.ndarray) -> float:
        return float((mask & ~permitted).sum() / max(1, mask.sum()))

    kept = data["probs"] * allowed[data["late"]]
    share = kept / np.maximum(kept.sum(-1, keepdims=True), 1e-12)
    collide = share[:, 0, :, None] * share[:, 1, None, :] * unsafe[data["late"]]
    return {
        "permitted": float((unsafe & permitted).any((1, 2)).sum()),
        "never_blocked": blocked(never),
        "mm_blocked": blocked(never & mm),
        "other_blocked": blocked(never & ~mm),
        "safe_blocked": float((~unsafe & ~permitted).sum() / (~unsafe).sum()),
        "kept_min": float(kept.sum(-1).min(-1).mean()),
        "collisions": float(collide.sum()),
    }


def variant_row(run: Path, variant: str, data: dict[str, Any]) -> tuple[str, dict[str, float]]:
    torch.set_num_threads(1)
    start = time.perf_counter()
    shield = load_shield(run) if variant == "online" else retrain(run, variant)
    out = metrics(shield, data)
    out["seconds"] = time.perf_counter() - start
    return variant, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("run", type=Path)
    parser.add_argument("--variant", action="append", default=[], help="'' is the quick preset")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    variants = ["online", *args.variant]
    data = run_data(args.run)
    with ProcessPoolExecutor(args.workers) as pool:
        n = len(variants)
        rows = list(pool.map(variant_row, [args.run] * n, variants, [data] * n))
    lines = [
        "| shield | permitted-collision states | never-taken unsafe pairs blocked: all / "
        "move+move / other | safe joint actions blocked | policy mass kept (less-served "
        "agent, last 10%) | expected collisions, last 10% | seconds |",
        "|---|---|---|---|---|---|---|",
    ]
    for variant, m in rows:
        name = "the run's own (online)" if variant == "online" else f"`{variant or 'quick'}`"
        lines.append(
            f"| {name} | {m['permitted']:.0f} | {m['never_blocked']:.0%} / {m['mm_blocked']:.0%}"
            f" / {m['other_blocked']:.0%} | {m['safe_blocked']:.1%} | {m['kept_min']:.3f} | "
            f"{m['collisions']:.1f} | {m['seconds']:.0f} |"
        )
        print(lines[-1], flush=True)
    args.out.write_text(
        f"Generated by `experiments/offline_shield.py` on `{args.run}`: fresh shields "
        "retrained on the run's own data stream, with the settings of each row (the quick "
        "preset plus the row's items).\n\n" + "\n".join(lines) + "\n"
    )


if __name__ == "__main__":
    main()
