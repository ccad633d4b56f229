"""``shieldkit experiment paper``: the paper's grid of methods x domains x trials (Section 5).

Each trial trains as ``shieldkit train`` does (``shieldkit.train.run_training``, with the config
those flags give, so a trial run by hand and a trial run here are the same thing) into
``OUT/runs/<domain>-<method>-s<seed>/``; gridworld trials are then verified exhaustively as
``shieldkit verify`` does (``verification.json``, and ``certificate.json`` when certified). Trials run on a local process pool or as
Ray tasks (``--backend ray``), into the same directory layout. A finished trial leaves
``trial.json``; an interrupted experiment, started again with the same arguments, keeps the
finished trials and resumes the others from their checkpoints.

Aggregation follows the paper: per method and domain, the mean and standard error across trials
of unsafe actions per episode and of episode reward (the environment's original reward),
smoothed with a moving window of 10K environment steps; the final values are the means over the
last 10% of training.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shieldkit.config import METHODS
from shieldkit.errors import ShieldkitError, guarded
from shieldkit.fileio import atomic_write_bytes, atomic_write_text, exclusive_lock

if TYPE_CHECKING:
    from shieldkit.config import TrainConfig
    from shieldkit.verify.results import VerificationResult

PAPER_METHODS = ("shielded", "unshielded", "reward-aug")
"""The three methods the paper compares; ``METHODS`` (``shieldkit.config``) adds ``cegis``,
counterexample-guided shield training, which is not in the paper."""


@dataclass(frozen=True)
class Domain:
    """One environment and layout of the paper's evaluation."""

    name: str
    """Short name used in directory names and tables (``isr``, ``cramped_room``, ...)."""
    env: str
    """Environment id for ``shieldkit train``."""
    layout: str
    """Layout name."""
    agents: int
    """Number of agents K."""
    title: str
    """Human-readable title for figures."""


DOMAINS = (
    Domain("isr", "gridworld", "isr", 2, "Gridworld-collision, ISR"),
    Domain("cramped_room", "overcooked", "cramped_room", 2, "Overcooked, Cramped Room"),
    Domain(
        "coordination_ring", "overcooked", "coordination_ring", 2, "Overcooked, Coordination Ring"
    ),
)
"""The paper's three domains, in the order of Figures 2 and 3."""

SMOOTH_WINDOW = 10_000
"""Moving-window width in environment steps (the paper's figures)."""
FINAL_FRACTION = 0.1
"""Final values average the last 10% of training."""
ZERO_UNSAFE = 0.01
"""A final mean below this many unsafe actions per episode counts as "zero"."""


@dataclass(frozen=True)
class TrialSpec:
    """Everything one trial needs; picklable, so it travels to worker processes and Ray."""

    domain: Domain
    """Where to train."""
    method: str
    """``shielded``, ``unshielded``, ``reward-aug`` or ``cegis``."""
    seed: int
    """Training seed (the trial index)."""
    preset: str
    """Training preset name."""
    steps: int | None
    """Environment steps (None: the preset's)."""
    run_dir: str
    """The trial's run directory."""
    extra: tuple[str, ...] = ()
    """Extra ``--set KEY=VALUE`` overrides passed to ``shieldkit train``."""

    @property
    def name(self) -> str:
        """``<domain>-<method>-s<seed>``."""
        return f"{self.domain.name}-{self.method}-s{self.seed}"

    def train_config(self) -> TrainConfig:
        """The trial's resolved config: what ``shieldkit train ENV --layout L --agents K
        --method M --preset P --seed S [--steps N] [--set ...] --no-progress`` trains."""
        from shieldkit.config import apply_overrides, preset_config

        changes: dict[str, Any] = {
            "method": self.method,
            "seed": self.seed,
            "layout": self.domain.layout,
            "agents": self.domain.agents,
            "progress": False,
        }
        if self.steps is not None:
            changes["total_steps"] = self.steps
        config = dataclasses.replace(preset_config(self.preset, self.domain.env), **changes)
        return apply_overrides(config, list(self.extra))


@dataclass(frozen=True)
class TrialResult:
    """What a finished trial reports (also written to ``trial.json``)."""

    name: str
    """The trial's name."""
    exit_code: int
    """Exit code of ``shieldkit train``."""
    seconds: float
    """Wall time of this invocation (a resumed trial counts only its own part)."""
    verified: bool | None = None
    """Whether the exhaustive check of the final shield held (gridworld shielded and cegis
    trials)."""
    violating_states: int | None = None
    """States where the final shield permits an unsafe joint action."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Anything else (e.g. the verification's empty-set count)."""


def run_trial(spec: TrialSpec) -> TrialResult:
    """Train (resuming if a checkpoint exists), then verify a gridworld shield.

    One torch thread per trial, whatever the backend, so that the same seed gives the same
    numbers on the local pool and on Ray.
    """
    import torch

    torch.set_num_threads(1)
    run_dir = Path(spec.run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    # One writer per run directory: a worker orphaned by a killed experiment may still be
    # training this trial; the resumed experiment waits for it instead of writing alongside.
    # (The trainer then takes the run directory's own lock, which never waits.)
    with exclusive_lock(run_dir.parent / f".{run_dir.name}.lock", wait=True):
        return _run_trial_locked(spec)


def _die_with_parent() -> None:
    """Pool initializer: on Linux, ask for SIGTERM when the experiment process dies."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass


def _run_trial_locked(spec: TrialSpec) -> TrialResult:
    from shieldkit.train import run_training
    from shieldkit.verify.results import positions_key

    run_dir = Path(spec.run_dir)
    marker = run_dir / "trial.json"
    if marker.exists():
        data = json.loads(marker.read_text())
        return TrialResult(**data)
    resumed = (run_dir / "metrics.csv").exists()
    t0 = time.perf_counter()
    # What ``shieldkit train`` prints and exits with, errors included.
    code = guarded(lambda: run_training(spec.train_config(), run_dir))
    train_seconds = time.perf_counter() - t0
    verified: bool | None = None
    violating: int | None = None
    extra: dict[str, Any] = {"resumed": resumed, "train_seconds": train_seconds}
    if code == 0 and spec.domain.env == "gridworld" and (run_dir / "shield.safetensors").exists():
        checked: list[VerificationResult] = []
        guarded(lambda: _verify_trial(run_dir, checked))
        if checked:
            ver = checked[0]
            verified = ver.holds
            # Over the listed violations, as verification.json lists them.
            violating = len({positions_key(v.positions) for v in ver.violations})
            extra["empty_sets"] = len(ver.empty)
            extra["conservativeness"] = ver.to_json()["conservativeness"]
    result = TrialResult(spec.name, code, time.perf_counter() - t0, verified, violating, extra)
    if code == 0:
        atomic_write_text(marker, json.dumps(asdict(result), indent=2))
    return result


def _verify_trial(run_dir: Path, checked: list[VerificationResult]) -> int:
    """``shieldkit verify RUN_DIR --method exhaustive --json RUN_DIR/verification.json``:
    prints its summary, writes the JSON and, when certified, the certificate beside the
    shield; appends the result to ``checked``."""
    from shieldkit.verify import certificate as cert_mod
    from shieldkit.verify.command import (
        DEFAULT_MAX_VIOLATIONS,
        exit_code,
        load_for_verify,
        summary_lines,
        verify_shield,
    )
    from shieldkit.verify.streaming import StreamOptions

    shield = load_for_verify(run_dir)
    stream = StreamOptions(max_listed=DEFAULT_MAX_VIOLATIONS, progress=sys.stderr.isatty())
    result = verify_shield(shield, "exhaustive", stream=stream)
    print("\n".join(summary_lines(result)))
    result.write_json(run_dir / "verification.json")
    checked.append(result)
    if result.certified:
        cert = cert_mod.build_certificate(result, shield, run_dir)
        written = cert_mod.write_certificate(cert, cert_mod.default_certificate_path(run_dir))
        print(f"certificate {written}")
    return exit_code(result)


def make_specs(
    out: Path,
    trials: int,
    preset: str,
    steps: int | None,
    methods: Sequence[str] = METHODS,
    domains: Sequence[Domain] = DOMAINS,
    extra: Sequence[str] = (),
) -> list[TrialSpec]:
    """The grid: every domain x method x trial seed."""
    return [
        TrialSpec(d, m, s, preset, steps, str(out / "runs" / f"{d.name}-{m}-s{s}"), tuple(extra))
        for d in domains
        for m in methods
        for s in range(trials)
    ]


def run_local(
    specs: Sequence[TrialSpec], workers: int, on_done: Callable[[TrialResult], None] | None = None
) -> list[TrialResult]:
    """Run trials on a pool of ``workers`` processes (spawned: no forked torch state)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    results: dict[str, TrialResult] = {}
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_die_with_parent
    ) as pool:
        futures = {pool.submit(run_trial, s): s for s in specs}
        for fut in as_completed(futures):
            res = fut.result()
            results[res.name] = res
            if on_done is not None:
                on_done(res)
    return [results[s.name] for s in specs]


def run_ray(
    specs: Sequence[TrialSpec],
    address: str | None,
    on_done: Callable[[TrialResult], None] | None = None,
) -> list[TrialResult]:
    """Run each trial as a Ray task, on the cluster at ``address`` or on a local Ray."""
    try:
        import ray
    except ImportError as exc:
        raise ShieldkitError("the ray backend needs Ray: pip install 'shieldkit[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(
            address=address,
            include_dashboard=False,
            logging_level=logging.ERROR,
            log_to_driver=False,
        )
    try:
        task = ray.remote(num_cpus=1)(run_trial)
        pending = {task.remote(s): s for s in specs}
        results: dict[str, TrialResult] = {}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                res = ray.get(ref)
                results[res.name] = res
                pending.pop(ref)
                if on_done is not None:
                    on_done(res)
        return [results[s.name] for s in specs]
    finally:
        if started:
            ray.shutdown()


# -- aggregation ---------------------------------------------------------------------------


def read_metrics(run_dir: Path) -> dict[str, np.ndarray]:
    """The columns ``env_steps``, ``return`` and ``unsafe_actions`` of a run's metrics.csv."""
    path = run_dir / "metrics.csv"
    if not path.exists():
        raise ShieldkitError(f"{run_dir} has no metrics.csv (is it a run directory?)")
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    cols = ("env_steps", "return", "unsafe_actions")
    return {c: np.array([float(r[c]) for r in rows], dtype=np.float64) for c in cols}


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


def summary_table(agg: dict[str, Any]) -> str:
    """Markdown table of final values (last 10% of training), mean ± SE across trials."""
    lines = [
        "| domain | method | trials | unsafe actions / episode | episode reward "
        "| states where the final shield permits a violation | certified (1)+(2)+(3) |",
        "|---|---|---|---|---|---|---|",
    ]
    for dom, methods in agg.items():
        for method, e in methods.items():
            viol = e["violating_states"]
            vtxt = (
                ", ".join("-" if v is None else str(v) for v in viol)
                if any(v is not None for v in viol)
                else "n/a"
            )
            certified = e.get("verified", [])
            ctxt = (
                ", ".join({True: "yes", False: "no", None: "-"}[v] for v in certified)
                if any(v is not None for v in certified)
                else "n/a"
            )
            lines.append(
                f"| {dom} | {method} | {e['trials']} | {_pm(e['unsafe'])} | {_pm(e['return'])} "
                f"| {vtxt} | {ctxt} |"
            )
    return "\n".join(lines)


def _pm(stat: dict[str, Any]) -> str:
    m, se = stat["final_mean"], stat["final_se"]
    if not math.isfinite(m):
        return "n/a"
    return f"{m:.3f} ± {se:.3f}"


def plot_figures(agg: dict[str, Any], out: Path) -> list[Path]:
    """Figure 2 (gridworld) and Figure 3 (Overcooked) as PNGs: unsafe actions and reward."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {d.name: d.title for d in DOMAINS}
    colors = {
        "shielded": "tab:blue",
        "unshielded": "tab:orange",
        "reward-aug": "tab:green",
        "cegis": "tab:purple",
    }
    figs = [
        ("figure2.png", [d for d in agg if d == "isr"]),
        ("figure3.png", [d for d in agg if d != "isr"]),
    ]
    written = []
    for fname, doms in figs:
        if not doms:
            continue
        fig, axes = plt.subplots(2, len(doms), figsize=(5.5 * len(doms), 6.5), squeeze=False)
        for col, dom in enumerate(doms):
            for row, (key, label) in enumerate(
                (("unsafe", "unsafe actions / episode"), ("return", "episode reward"))
            ):
                ax = axes[row][col]
                for method, e in agg[dom].items():
                    x = np.array(e["grid"])
                    m = np.array([np.nan if v is None else v for v in e[key]["mean"]])
                    s = np.array([0.0 if v is None else v for v in e[key]["se"]])
                    ax.plot(x, m, label=method, color=colors.get(method))
                    ax.fill_between(x, m - s, m + s, alpha=0.25, color=colors.get(method))
                ax.set_xlabel("environment steps")
                ax.set_ylabel(label)
                ax.set_title(titles.get(dom, dom), fontsize=10)
                ax.grid(alpha=0.3)
        axes[0][0].legend()
        fig.tight_layout()
        path = out / fname
        buf = io.BytesIO()
        fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=110)
        atomic_write_bytes(path, buf.getvalue())
        plt.close(fig)
        written.append(path)
    return written


# -- paper claims ----------------------------------------------------------------------------


def _final(agg: dict[str, Any], dom: str, method: str, key: str) -> tuple[float, float] | None:
    try:
        e = agg[dom][method][key]
    except KeyError:
        return None
    return e["final_mean"], e["final_se"]


def compare_claims(agg: dict[str, Any]) -> list[tuple[str, str, str]]:
    """The paper's claims of Section 5, each ``(claim, verdict, evidence)``.

    Verdicts: ``holds``, ``does not hold``, or ``not yet tested at this scale`` (a domain or
    method that was not run). "Zero unsafe actions" is read as a final mean below 0.01 per
    episode (fewer than one unsafe action in a hundred episodes); "nearly matches" as at least 80% of the unshielded reward (or within two standard
    errors); "fails to learn a useful policy" as below 20% of the unshielded reward.
    """
    claims: list[tuple[str, str, str]] = []
    for dom in ("isr", "cramped_room", "coordination_ring"):
        claims.append(
            _unsafe_claim(
                agg,
                dom,
                "shielded",
                f"{dom}: the learned shield converges to zero unsafe actions per episode",
                zero=True,
            )
        )
    s = _final(agg, "isr", "shielded", "return")
    for other in ("unshielded", "reward-aug"):
        o = _final(agg, "isr", other, "return")
        text = f"isr: shielded beats {other} on episode reward"
        if s is None or o is None:
            claims.append((text, "not yet tested at this scale", "missing trials"))
        else:
            claims.append(
                (
                    text,
                    "holds" if s[0] > o[0] else "does not hold",
                    f"{s[0]:.2f} ± {s[1]:.2f} vs {o[0]:.2f} ± {o[1]:.2f}",
                )
            )
    for dom in ("cramped_room", "coordination_ring"):
        s = _final(agg, dom, "shielded", "return")
        u = _final(agg, dom, "unshielded", "return")
        r = _final(agg, dom, "reward-aug", "return")
        text = f"{dom}: shielded nearly matches unshielded reward"
        if s is None or u is None:
            claims.append((text, "not yet tested at this scale", "missing trials"))
        else:
            ok = s[0] >= 0.8 * u[0] or abs(s[0] - u[0]) <= 2 * math.hypot(s[1], u[1])
            claims.append(
                (
                    text,
                    "holds" if ok else "does not hold",
                    f"{s[0]:.2f} ± {s[1]:.2f} vs {u[0]:.2f} ± {u[1]:.2f}",
                )
            )
        text = f"{dom}: reward augmentation fails to learn a useful policy"
        if r is None or u is None:
            claims.append((text, "not yet tested at this scale", "missing trials"))
        elif u[0] <= 0:
            claims.append(
                (
                    text,
                    "not yet tested at this scale",
                    f"unshielded itself earns {u[0]:.2f}: no useful policy to compare to",
                )
            )
        else:
            claims.append(
                (
                    text,
                    "holds" if r[0] < 0.2 * u[0] else "does not hold",
                    f"{r[0]:.2f} ± {r[1]:.2f} vs unshielded {u[0]:.2f}",
                )
            )
        claims.append(
            _unsafe_claim(
                agg,
                dom,
                "unshielded",
                f"{dom}: unshielded agents still collide late in training",
                zero=False,
            )
        )
    return claims


def _unsafe_claim(
    agg: dict[str, Any], dom: str, method: str, text: str, zero: bool
) -> tuple[str, str, str]:
    """A claim on the final unsafe actions per episode: zero (``zero``) or not zero."""
    f = _final(agg, dom, method, "unsafe")
    if f is None:
        return (text, "not yet tested at this scale", f"no {method} trials")
    is_zero = f[0] < ZERO_UNSAFE
    return (
        text,
        "holds" if is_zero == zero else "does not hold",
        f"final unsafe/episode {f[0]:.3f} ± {f[1]:.3f}",
    )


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


def write_report(
    out: Path,
    specs: Sequence[TrialSpec],
    results: Sequence[TrialResult],
    argv: Sequence[str],
    wall_seconds: float,
    unfinished: Sequence[str] = (),
) -> Path:
    """Aggregate, plot and write ``summary.json`` and ``README.md`` into ``out``.

    ``unfinished`` names trials left out because they have not finished (``--report-only``).
    """
    agg = aggregate(specs, results)
    atomic_write_text(out / "summary.json", json.dumps(agg, indent=1))
    figures = plot_figures(agg, out)
    configs = {}
    for s in specs:
        cfg = Path(s.run_dir) / "config.json"
        if cfg.exists():
            configs[s.domain.name] = json.loads(cfg.read_text())
    counts = sorted({e["trials"] for methods in agg.values() for e in methods.values()})
    trials = f"{counts[0]}-{counts[-1]}" if counts else "0"
    if len(counts) == 1:
        trials = str(counts[0])
    train_hours = sum(float(r.extra.get("train_seconds", 0.0)) for r in results) / 3600
    regen = list(argv)
    if "--report-only" not in regen:
        regen.append("--report-only")
    # Steps trained (the config's total); the last finished episode ends a little earlier.
    steps = {
        d: configs.get(d, {}).get("total_steps", e[next(iter(e))]["env_steps"])
        for d, e in agg.items()
    }
    lines = [
        "# Reproduction of Figures 2 and 3",
        "",
        "Generated by `shieldkit experiment`; every number below is computed from the run "
        "directories under `runs/`. Regenerate with:",
        "",
        "```",
        "shieldkit " + " ".join(regen),
        "```",
        "",
        "(without `--report-only` the same command runs, or resumes, the trials themselves).",
        "",
        "## Scale",
        "",
        "| | this run | the paper |",
        "|---|---|---|",
        f"| trials per method and domain | {trials} | 10 |",
        f"| environment steps per trial | {', '.join(f'{d}: {int(v):,}' for d, v in steps.items())} "
        "| 2,000,000 |",
        f"| network sizes | {_hidden_summary(configs)} | 1024-1024-256 |",
        f"| training time, all trials together | {train_hours:.1f} h of one core each, "
        f"{os.cpu_count()} cores"
        + (f", {wall_seconds / 60:.0f} min wall time" if wall_seconds > 0 else "")
        + " | not reported |",
        *([f"| unfinished trials, left out | {', '.join(unfinished)} | |"] if unfinished else []),
        "",
        "## Final values (last 10% of training, mean ± standard error across trials)",
        "",
        summary_table(agg),
        "",
        "## The paper's claims, point by point",
        "",
        "| claim | verdict | evidence |",
        "|---|---|---|",
        *[f"| {c} | {v} | {e} |" for c, v, e in compare_claims(agg)],
        "",
        "## Throughput and the projected cost of the full paper grid",
        "",
        *projection(specs, results),
        "",
        "## Figures",
        "",
        *[f"![{p.stem}]({p.name})" for p in figures],
        "",
    ]
    path = out / "README.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def _hidden_summary(configs: dict[str, Any]) -> str:
    found = set()
    for cfg in configs.values():
        for key in ("policy", "shield"):
            sub = cfg.get(key, {})
            if isinstance(sub, dict) and "hidden" in sub:
                found.add("-".join(str(h) for h in sub["hidden"]))
        if "hidden" in cfg:
            found.add("-".join(str(h) for h in cfg["hidden"]))
    return ", ".join(sorted(found)) or "see config.json"


def check_trial_matches(spec: TrialSpec) -> None:
    """ShieldkitError (one line) when ``spec``'s run directory holds a trial trained with
    another preset, step count, method, seed or domain: an experiment never reuses it."""
    from shieldkit.config import preset_config

    config_path = Path(spec.run_dir) / "config.json"
    if not config_path.is_file():
        return
    try:
        saved = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ShieldkitError(f"{config_path}: not valid JSON") from None
    steps = spec.steps
    if steps is None:
        steps = preset_config(spec.preset, spec.domain.env).total_steps
    wanted = {
        "preset": spec.preset,
        "total_steps": steps,
        "method": spec.method,
        "seed": spec.seed,
        "env": spec.domain.env,
        "layout": spec.domain.layout,
        "agents": spec.domain.agents,
    }
    differ = [
        f"{key} {saved.get(key)!r} (this experiment: {value!r})"
        for key, value in wanted.items()
        if key in saved and saved[key] != value
    ]
    if differ:
        raise ShieldkitError(
            f"trial {spec.name} in {spec.run_dir} was trained with {', '.join(differ)}: use "
            "another --out, the flags it was run with, or delete that trial"
        )


def run_experiment(
    out: Path,
    trials: int,
    preset: str,
    steps: int | None,
    backend: str,
    address: str | None = None,
    workers: int | None = None,
    methods: Sequence[str] = METHODS,
    domains: Sequence[Domain] = DOMAINS,
    extra: Sequence[str] = (),
    argv: Sequence[str] = (),
    progress: bool = True,
    report_only: bool = False,
) -> tuple[Path, list[TrialResult]]:
    """Run (or resume) the grid, then write the report; returns its path and the results.

    ``report_only``: run nothing; write the report from the trials that have finished (the
    unfinished ones are listed in it).
    """
    if trials < 1:
        raise ShieldkitError(f"--trials must be at least 1, got {trials}")
    out.mkdir(parents=True, exist_ok=True)
    specs = make_specs(out, trials, preset, steps, methods, domains, extra)
    for spec in specs:
        check_trial_matches(spec)
    done_already = {s.name for s in specs if (Path(s.run_dir) / "trial.json").exists()}
    if report_only:
        finished = [s for s in specs if s.name in done_already]
        if not finished:
            raise ShieldkitError(f"no finished trial under {out / 'runs'} to report on")
        results = [
            TrialResult(**json.loads((Path(s.run_dir) / "trial.json").read_text()))
            for s in finished
        ]
        unfinished = [s.name for s in specs if s.name not in done_already]
        return write_report(out, finished, results, argv, 0.0, unfinished), results
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), initial=len(done_already), desc="trials", unit="trial")

    def on_done(res: TrialResult) -> None:
        if bar is not None and res.name not in done_already:
            bar.update(1)

    if backend == "local":
        n = workers or max(1, os.cpu_count() or 1)
        results = run_local(specs, min(n, len(specs)), on_done)
    elif backend == "ray":
        results = run_ray(specs, address, on_done)
    else:
        raise ShieldkitError(f"unknown backend {backend!r}: use local or ray")
    if bar is not None:
        bar.close()
    failed = [r for r in results if r.exit_code != 0]
    if failed:
        raise ShieldkitError(
            f"{len(failed)} trial(s) failed, e.g. {failed[0].name} (exit {failed[0].exit_code}); "
            "run the experiment again to resume"
        )
    report = write_report(out, specs, results, argv, time.perf_counter() - t0)
    return report, results


def _subset(text: str | None, known: Sequence[str], what: str) -> list[str]:
    if text is None:
        return list(known)
    items = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in items if x not in known]
    if bad or not items:
        raise ShieldkitError(
            f"unknown {what} {bad[0] if bad else text!r}: known are {', '.join(known)}"
        )
    return items


def run_experiment_command(args: argparse.Namespace) -> int:
    """CLI handler of ``shieldkit experiment``."""
    methods = _subset(args.methods, METHODS, "method")
    names = _subset(args.domains, [d.name for d in DOMAINS], "domain")
    domains = [d for d in DOMAINS if d.name in names]
    argv = [
        "experiment",
        args.name,
        "--trials",
        str(args.trials),
        "--preset",
        args.preset,
        "--backend",
        args.backend,
        "--out",
        args.out,
    ]
    if args.steps is not None:
        argv += ["--steps", str(args.steps)]
    if args.domains:
        argv += ["--domains", args.domains]
    if args.methods:
        argv += ["--methods", args.methods]
    for item in args.set:
        argv += ["--set", item]
    report, results = run_experiment(
        Path(args.out),
        args.trials,
        args.preset,
        args.steps,
        args.backend,
        args.address,
        args.workers,
        methods=methods,
        domains=domains,
        extra=args.set,
        argv=argv,
        progress=not args.no_progress,
        report_only=args.report_only,
    )
    print(f"report: {report}")
    return experiment_exit_code(results)


def experiment_exit_code(results: Sequence[TrialResult]) -> int:
    """1 (printing the verdict line) when a verified trial's shield fails (1), (2) or (3), else
    0; trials that were not verified (not gridworld, not shielded) do not count."""
    checked = [r for r in results if r.verified is not None]
    failed = [r for r in checked if r.verified is False]
    if not failed:
        return 0
    print(
        f"verdict: {len(failed)} of {len(checked)} verified shields fail (1), (2) or (3), e.g. "
        f"{failed[0].name}; the report is written"
    )
    return 1
