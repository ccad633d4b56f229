"""Cost of the counterexample search of the ``cegis`` method against the shield's update time.

Issue 14 asks that a counterexample search round cost at most 10% of the shield's update time
at the ``quick`` preset. This benchmark trains a ``cegis`` run at the quick preset (one torch
thread) for ``--steps`` environment steps with a search before *every* shield round
(``counterexamples.every=1``, so that every round gives one sample of each), then prints:

- the median time of one search and of one shield update round (50 Adam steps at quick);
- the share of one search in one round, and the amortised share at the preset's
  ``counterexamples.every`` (one search per ``every`` rounds): search / (every x round).

Gridworld (ISR) searches all 1,806 states with the verifier's exhaustive pass (and the
liveness check when ``shieldkit.verify.liveness`` is there); Overcooked searches the distinct
states of the replay buffer's newest ``counterexamples.window`` transitions.

With ``--preset-schedule`` the run searches on the preset's own schedule instead (every
``every`` rounds, then up to ``certify_rounds`` extra update + search rounds until clean), and
the last column is the run's total search time over its total shield update time, the extra
rounds included.

Run: ``.venv/bin/python benchmarks/bench_cegis.py [--steps 20000] [--domains isr,cramped_room]
[--json FILE] [--set KEY=VALUE ...] [--preset-schedule]``
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shieldkit.cegis.schedule import CegisSchedule
from shieldkit.config import apply_overrides, preset_config
from shieldkit.shield_losses import BatchSampler
from shieldkit.train import Trainer
from shieldkit.train_command import make_trainer

DOMAINS = {
    "isr": ("gridworld", "isr"),
    "cramped_room": ("overcooked", "cramped_room"),
    "coordination_ring": ("overcooked", "coordination_ring"),
}


def measure(
    domain: str, steps: int, seed: int = 0, extra: Sequence[str] = (), preset_schedule: bool = False
) -> dict[str, Any]:
    """Median search and shield-round seconds of a quick ``cegis`` run of ``steps`` steps; with
    ``preset_schedule`` the preset's own search schedule (``every``, ``certify_rounds``) instead
    of a search before every round, so that the totals are those of a real run."""
    env, layout = DOMAINS[domain]
    base = preset_config("quick", env, "cegis")
    every = base.counterexamples.every
    schedule = [] if preset_schedule else ["counterexamples.every=1"]
    cfg = apply_overrides(
        base,
        [
            "method=cegis",
            f"layout={layout}",
            f"seed={seed}",
            f"total_steps={steps}",
            f"checkpoint_every={10 * steps}",
            "progress=false",
            *schedule,
            "counterexamples.final_rounds=0",
            "counterexamples.final_repair=0",
            *extra,
        ],
    )
    searches: list[float] = []
    rounds: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        trainer = make_trainer(cfg, Path(tmp) / "run")
        cegis = trainer.schedule
        assert isinstance(cegis, CegisSchedule)
        search_fn = cegis.search
        update_fn = trainer.update_shield

        def timed_search(trainer: Trainer, shield_round: int, phase: str = "train") -> Any:
            start = time.perf_counter()
            found = search_fn(trainer, shield_round, phase)
            searches.append(time.perf_counter() - start)
            return found

        def timed_update(sampler: BatchSampler | None = None) -> None:
            start = time.perf_counter()
            update_fn(sampler)
            rounds.append(time.perf_counter() - start)

        cegis.search = timed_search  # type: ignore[method-assign]
        trainer.update_shield = timed_update  # type: ignore[method-assign]
        trainer.run()
        store_rows = len(cegis.store)
    search_s, round_s = float(np.median(searches)), float(np.median(rounds))
    return {
        "domain": domain,
        "steps": steps,
        "rounds": len(rounds),
        "search_median_s": search_s,
        "search_max_s": float(np.max(searches)),
        "round_median_s": round_s,
        "share_per_round": search_s / round_s,
        "every": every,
        "share_amortised": search_s / (every * round_s),
        "searches": len(searches),
        "share_total": float(np.sum(searches) / np.sum(rounds)),
        "store_rows": store_rows,
    }


def main() -> None:
    """Parse flags, measure each domain, print a table (and write JSON with ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--domains", default="isr,cramped_room")
    parser.add_argument("--json", default=None)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--preset-schedule",
        action="store_true",
        help="search on the preset's schedule (every, certify_rounds) and report the totals",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = [
        measure(d.strip(), args.steps, extra=args.set, preset_schedule=args.preset_schedule)
        for d in args.domains.split(",")
        if d.strip()
    ]
    print(
        "| domain | shield rounds | searches | search (median) | shield round (median) "
        "| search / round | every | amortised share | searches / shield rounds, total time |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(
            f"| {r['domain']} | {r['rounds']} | {r['searches']} | "
            f"{r['search_median_s'] * 1e3:.1f} ms | {r['round_median_s'] * 1e3:.1f} ms | "
            f"{100 * r['share_per_round']:.1f}% | {r['every']} | "
            f"{100 * r['share_amortised']:.1f}% | {100 * r['share_total']:.1f}% |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
