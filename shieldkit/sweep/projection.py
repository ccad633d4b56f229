"""The measured throughput of an experiment's trials and the projected time of the paper's
full grid, on this machine and on Ray clusters."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from shieldkit.sweep.aggregate import read_metrics
from shieldkit.sweep.grid import DOMAINS, PAPER_METHODS, TrialResult, TrialSpec

PAPER_TRIALS = 10
"""Trials per method and domain in the paper."""
PAPER_STEPS = 2_000_000
"""Environment steps per trial in the paper."""


def projection(
    specs: Sequence[TrialSpec],
    results: Sequence[TrialResult],
    cluster_cpus: Sequence[int] = (16, 96),
) -> list[str]:
    """Markdown lines: the measured throughput and the projected time of the paper's grid.

    Throughput is env steps per second of training of the trials that ran from scratch in
    this invocation (resumed trials ran only part of their steps here). The full grid is
    3 domains x the paper's 3 methods x 10 trials of 2e6 steps (``cegis`` is not part of it):
    on this machine with one trial per core, and
    on a Ray cluster with one single-CPU task per trial and the given numbers of CPUs.
    """
    by_name = {r.name: r for r in results}
    rates: dict[tuple[str, str], list[float]] = {}
    for s in specs:
        r = by_name.get(s.name)
        if r is None or r.extra.get("resumed", True) or not r.extra.get("train_seconds"):
            continue
        metrics = read_metrics(Path(s.run_dir))
        if metrics["env_steps"].size:
            rate = float(metrics["env_steps"].max()) / float(r.extra["train_seconds"])
            rates.setdefault((s.domain.name, s.method), []).append(rate)
    if not rates:
        return [
            "No trial ran from scratch in this invocation, so there is no throughput to "
            "project from."
        ]
    cores = os.cpu_count() or 1
    presets = sorted({s.preset for s in specs})
    lines = [
        f"Measured at this run's preset ({', '.join(presets)}) and network sizes"
        + (
            "."
            if presets == ["paper"]
            else "; for the `paper` preset's own throughput see "
            "`benchmarks/bench_train.py` or run the grid with `--preset paper`."
        ),
        "",
        "| domain | method | measured env steps/s per trial | one 2e6-step trial |",
        "|---|---|---|---|",
    ]
    trial_hours = {}
    for (dom, method), rs in sorted(rates.items()):
        rate = float(np.median(rs))
        trial_hours[(dom, method)] = PAPER_STEPS / rate / 3600
        lines.append(
            f"| {dom} | {method} | {rate:,.0f} | {_duration(trial_hours[(dom, method)])} |"
        )
    # The paper's grid has its three methods only; a cegis trial's rate stands in for the
    # mean of the unmeasured pairs only when no paper method ran.
    paper_hours = {key: h for key, h in trial_hours.items() if key[1] in PAPER_METHODS}
    missing = len(DOMAINS) * len(PAPER_METHODS) - len(paper_hours)
    mean_h = float(np.mean(list((paper_hours or trial_hours).values())))
    total_h = sum(paper_hours.values()) * PAPER_TRIALS + missing * PAPER_TRIALS * mean_h
    lines += [
        "",
        f"Full paper grid (90 trials of 2e6 steps){' — unmeasured pairs at the mean' if missing else ''}:",
        "",
        "| where | trials at once | projected wall time |",
        "|---|---|---|",
        f"| this machine ({cores} cores, local pool) | {cores} | {_duration(total_h / cores)} "
        f"({total_h / cores / 24:.1f} days) |",
    ]
    longest = max((paper_hours or trial_hours).values())
    for cpus in cluster_cpus:
        waves = math.ceil(len(DOMAINS) * len(PAPER_METHODS) * PAPER_TRIALS / cpus)
        wall = max(total_h / cpus, longest) if waves > 1 else longest
        lines.append(
            f"| Ray cluster, {cpus} CPUs (`--backend ray --address ...`) | {min(cpus, 90)} "
            f"| {_duration(wall)} |"
        )
    lines += [
        "",
        "Per-trial throughput is measured here, with one torch thread per trial; a "
        "cluster's per-core speed may differ.",
    ]
    return lines


def _duration(hours: float) -> str:
    """``42 min`` below two hours, ``3.4 h`` above."""
    return f"{hours * 60:.0f} min" if hours < 2 else f"{hours:.1f} h"
