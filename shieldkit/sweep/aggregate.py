"""Aggregation as in the paper: per method and domain, the mean and standard error across trials
of unsafe actions per episode and of episode reward (the environment's original reward),
smoothed with a moving window of 10K environment steps; the final values are the means over the
last 10% of training."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.errors import ShieldkitError
from shieldkit.run_dir import METRICS_FILE
from shieldkit.run_dir import read_metrics as run_dir_metrics
from shieldkit.sweep.grid import TrialResult, TrialSpec

SMOOTH_WINDOW = 10_000
"""Moving-window width in environment steps (the paper's figures)."""
FINAL_FRACTION = 0.1
"""Final values average the last 10% of training."""


def read_metrics(run_dir: Path) -> dict[str, np.ndarray]:
    """The columns ``env_steps``, ``return`` and ``unsafe_actions`` of a run's metrics.csv."""
    path = run_dir / METRICS_FILE
    if not path.exists():
        raise ShieldkitError(f"{run_dir} has no {METRICS_FILE} (is it a run directory?)")
    columns = run_dir_metrics(path)
    cols = ("env_steps", "return", "unsafe_actions")
    return {c: columns.get(c, np.zeros(0)).astype(np.float64) for c in cols}


def smoothed_curve(
    env_steps: np.ndarray, values: np.ndarray, grid: np.ndarray, window: int = SMOOTH_WINDOW
) -> np.ndarray:
    """Mean of ``values`` over episodes that ended in ``(x - window, x]``, for each grid point x.

    NaN where no episode ended in the window.
    """
    order = np.argsort(env_steps, kind="stable")
    steps, vals = env_steps[order], values[order]
    csum = np.concatenate([[0.0], np.cumsum(vals)])
    hi = np.searchsorted(steps, grid, side="right")
    lo = np.searchsorted(steps, grid - window, side="right")
    count = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (csum[hi] - csum[lo]) / np.maximum(count, 1), np.nan)


def final_value(env_steps: np.ndarray, values: np.ndarray, total: float) -> float:
    """Mean over the episodes that ended in the last 10% of training."""
    mask = env_steps > (1.0 - FINAL_FRACTION) * total
    return float(values[mask].mean()) if mask.any() else float("nan")


def mean_se(xs: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(n)) of finite values."""
    arr = np.array([x for x in xs if math.isfinite(x)], dtype=np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    se = float(arr.std(ddof=1) / math.sqrt(arr.size)) if arr.size > 1 else 0.0
    return float(arr.mean()), se


def across_trials(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over trials of smoothed curves ``[trials, points]``.

    NaN points (no episode in the window) are left out; the mean is NaN where every trial is
    NaN, the standard error 0 where fewer than two trials have a value.
    """
    finite = np.isfinite(curves)
    n = finite.sum(axis=0)
    mean = np.where(n > 0, np.where(finite, curves, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)
    dev = np.where(finite, curves - mean, 0.0)
    var = np.where(n > 1, (dev**2).sum(axis=0) / np.maximum(n - 1, 1), 0.0)
    return mean, np.sqrt(var / np.maximum(n, 1))


def aggregate(specs: Sequence[TrialSpec], results: Sequence[TrialResult]) -> dict[str, Any]:
    """Per domain and method: smoothed curves (mean, SE) and final values across trials."""
    by_name = {r.name: r for r in results}
    out: dict[str, Any] = {}
    for dom in dict.fromkeys(s.domain for s in specs):
        for method in dict.fromkeys(s.method for s in specs):
            group = [s for s in specs if s.domain == dom and s.method == method]
            if not group:
                continue
            runs = [read_metrics(Path(s.run_dir)) for s in group]
            total = max(float(r["env_steps"].max()) if r["env_steps"].size else 0.0 for r in runs)
            grid = np.linspace(total / 100, total, 100) if total > 0 else np.zeros(1)
            entry: dict[str, Any] = {
                "trials": len(group),
                "env_steps": total,
                "grid": grid.tolist(),
            }
            for key, col in (("unsafe", "unsafe_actions"), ("return", "return")):
                curves = np.array([smoothed_curve(r["env_steps"], r[col], grid) for r in runs])
                mean, se = across_trials(curves)
                finals = [final_value(r["env_steps"], r[col], total) for r in runs]
                fm, fse = mean_se(finals)
                entry[key] = {
                    "mean": _clean(mean),
                    "se": _clean(se),
                    "final_mean": fm,
                    "final_se": fse,
                    "final_per_trial": finals,
                }
            ver = [by_name[s.name] for s in group if s.name in by_name]
            entry["violating_states"] = [r.violating_states for r in ver]
            entry["verified"] = [r.verified for r in ver]
            out.setdefault(dom.name, {})[method] = entry
    return out


def _clean(arr: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(float(x)) else round(float(x), 6) for x in arr]
