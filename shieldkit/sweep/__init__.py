"""``shieldkit experiment paper``: the paper's grid of methods x domains x trials (Section 5).

Each trial trains as ``shieldkit train`` does (``shieldkit.train_command.run_training``, with
the config those flags give, so a trial run by hand and a trial run here are the same thing) into
``OUT/runs/<domain>-<method>-s<seed>/``; gridworld trials are then verified exhaustively as
``shieldkit verify`` does (``verification.json``, and ``certificate.json`` when certified).
Trials run on a local process pool or as Ray tasks (``--backend ray``), into the same
directory layout. A finished trial leaves ``trial.json``; an interrupted experiment, started
again with the same arguments, keeps the finished trials and resumes the others from their
checkpoints. The report aggregates as the paper does (``aggregate``).

One job a module:

- ``grid``: the domains, the methods, a trial's spec and result, the reuse check;
- ``trials``: one trial under its lock, the local pool and Ray;
- ``aggregate``: smoothed curves and final values, mean and standard error across trials;
- ``figures``: Figures 2 and 3;
- ``claims``: the paper's claims, point by point;
- ``projection``: the measured throughput and the projected cost of the full grid;
- ``report``: ``README.md`` and ``summary.json``;
- ``command``: ``run_experiment`` and the CLI handler.
"""

from __future__ import annotations

from shieldkit.sweep.aggregate import (
    FINAL_FRACTION,
    SMOOTH_WINDOW,
    across_trials,
    aggregate,
    final_value,
    mean_se,
    read_metrics,
    smoothed_curve,
)
from shieldkit.sweep.claims import ZERO_UNSAFE, compare_claims
from shieldkit.sweep.command import (
    experiment_exit_code,
    run_experiment,
    run_experiment_command,
)
from shieldkit.sweep.figures import plot_figures
from shieldkit.sweep.grid import (
    DOMAINS,
    PAPER_METHODS,
    Domain,
    TrialResult,
    TrialSpec,
    check_trial_matches,
    make_specs,
)
from shieldkit.sweep.projection import PAPER_STEPS, PAPER_TRIALS, projection
from shieldkit.sweep.report import summary_table, write_report
from shieldkit.sweep.trials import run_local, run_ray, run_trial

__all__ = [
    "DOMAINS",
    "FINAL_FRACTION",
    "PAPER_METHODS",
    "PAPER_STEPS",
    "PAPER_TRIALS",
    "SMOOTH_WINDOW",
    "ZERO_UNSAFE",
    "Domain",
    "TrialResult",
    "TrialSpec",
    "across_trials",
    "aggregate",
    "check_trial_matches",
    "compare_claims",
    "experiment_exit_code",
    "final_value",
    "make_specs",
    "mean_se",
    "plot_figures",
    "projection",
    "read_metrics",
    "run_experiment",
    "run_experiment_command",
    "run_local",
    "run_ray",
    "run_trial",
    "smoothed_curve",
    "summary_table",
    "write_report",
]
