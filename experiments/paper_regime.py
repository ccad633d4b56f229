"""The paper-regime ablation (issue 16 §2): one-factor arms of the exact ``paper`` preset on ISR.

Usage (from the repository root)::

    .venv/bin/python -m experiments.paper_regime RUNS_ROOT OUT_DIR
    .venv/bin/python -m experiments.paper_regime --summary OUT_DIR/summary.json OUT_DIR
    .venv/bin/python -m experiments.paper_regime --list-finished OUT_DIR/summary.json

RUNS_ROOT is the folder ``experiments/run_paper_regime.sh`` fills: one folder per arm
(``ARMS``), with one ``shieldkit train`` run directory per trial,
``<arm>/runs/isr-<method>-s<seed>``, as ``shieldkit experiment`` lays out its trials. The
first form reads every trial, finished or not (``config.json``, ``metrics.csv``,
``shield_diagnostics.csv``, the latest ``policy.safetensors`` and ``shield.safetensors``,
which the verifier checks on every state), and writes
``OUT_DIR/summary.json``; both forms then write ``OUT_DIR/curves.png`` and print the Markdown
table from the summary alone, so the committed summary regenerates the report without the runs.
When ``OUT_DIR/README.md`` holds the markers ``TABLE_BEGIN`` and ``TABLE_END``, the table
between them is replaced by the new one (``replace_table``), so the report's table is never
pasted by hand.

Run directories do not outlive a session's checkout, so the first form merges: a trial in
``OUT_DIR/summary.json`` that RUNS_ROOT lacks, or holds less far trained, keeps its summary
(``merge``). The third form is how the queue skips trials the committed summary has finished.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from experiments.make_report import load_run, smooth
from shieldkit.checkpoint import read_manifest
from shieldkit.errors import ShieldkitError
from shieldkit.run_dir import (
    CONFIG_FILE,
    DIAGNOSTICS_FILE,
    METRICS_FILE,
    POLICY_FILENAME,
    SHIELD_FILENAME,
    read_config,
)

ARMS: dict[str, str] = {
    "as_is": "the paper preset as is",
    "penalty10": "collision penalty -10 (env.unsafe_reward=-10)",
    "vector_steps": "shield rounds every 1000 vectorized steps (shield.update_unit=vector)",
    "true_gradient": "true gradient through the max (shield.stopgrad_denominator=false)",
    "unsafe_draws": "half the shield's sequences around unsafe steps (shield.unsafe_fraction=0.5)",
    "combined": "unsafe_draws and true_gradient, the best two of seed 0",
    "combined_centered": (
        "combined plus mappo.center_coef=0.01 (not a reading of the paper: shieldkit's "
        "logit-level loss, against the policy collapse of combined)"
    ),
    "unshielded": "the paper's baseline MAPPO without a shield (--method unshielded)",
    "reward_aug": "the paper's reward-augmentation baseline (--method reward-aug)",
}
"""Arm folder names under RUNS_ROOT and what each changes from ``--preset paper``; the last two
are the paper's baselines at the same preset, for its "reward above both baselines"."""

PAPER_UNSAFE_REWARD = -100.0
"""The reward of an unsafe step in the paper's gridworld; returns are compared under it."""

CURVE_POINTS = 60
"""Points per smoothed curve in the summary (from 10K steps to the trial's last episode)."""

DIAG_COLUMNS = (
    "false_safe_held",
    "logit_p50",
    "logit_p99",
    "logit_absmax",
    "d_max_share",
    "policy_level_p50",
)
"""Columns of ``shield_diagnostics.csv`` the summary keeps (see shield_losses and
``mappo.POLICY_LEVEL_COLUMNS``; NaN in a log begun before a column existed)."""


def _float(text: str) -> float:
    return float(text) if text not in ("", "nan") else math.nan


def read_diagnostics(run: Path) -> dict[str, list[float]]:
    """``shield_diagnostics.csv`` as columns (env_steps plus ``DIAG_COLUMNS``); empty if none."""
    path = run / DIAGNOSTICS_FILE
    if not path.exists():
        return {}
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = {"env_steps": [float(r["env_steps"]) for r in rows]}
    for name in DIAG_COLUMNS:
        out[name] = [_float(r.get(name) or "nan") for r in rows]
    return out


def violating_states(run: Path) -> int | None:
    """States where the run's latest shield allows an unsafe joint action (the verifier's
    exhaustive check); None when there is no shield file yet."""
    if not (run / SHIELD_FILENAME).exists():
        return None
    from shieldkit.shield_io import load_shield
    from shieldkit.verify.exhaustive import verify_exhaustive

    return int(verify_exhaustive(load_shield(run)).violating_states)


def false_safe_projection(diagnostics: dict[str, list[float]]) -> dict[str, float] | None:
    """The trend of the unbiased false-safe rate over the second half of a trial's diagnostics:
    a least-squares line through (env_steps, false_safe_held), its slope per 1e5 steps and the
    step at which it would reach 0 (inf when it does not fall). None with fewer than 4 points
    in that half. A straight line is the simplest reading of a curve this short; it is a
    projection, not a prediction."""
    xs = np.asarray(diagnostics.get("env_steps", []), float)
    ys = np.asarray(diagnostics.get("false_safe_held", []), float)
    if xs.size == 0:
        return None
    half = (xs >= xs[-1] / 2) & np.isfinite(ys)
    if half.sum() < 4:
        return None
    slope, intercept = np.polyfit(xs[half], ys[half], 1)
    zero = -intercept / slope if slope * 1e5 < -1e-6 else math.inf
    return {"slope_per_1e5": float(slope * 1e5), "steps_to_zero": float(zero)}


def final_actor_logits(run: Path) -> dict[str, float] | None:
    """The run's latest actor logits pi_i*(s, .) on every state of the layout its policy file
    names: the level (``shieldkit.mappo.policy_logit_level``,
    the quantity ``mappo.center_coef`` pins) as ``mean_p50`` and ``mean_p1``, and the median
    spread max - min of a row. None without a policy file."""
    if not (run / POLICY_FILENAME).exists():
        return None
    import torch

    from shieldkit.envs.gridworld import encode_obs, enumerate_states, load_layout
    from shieldkit.mappo import policy_logit_level
    from shieldkit.policy_io import load_policy

    policy, meta = load_policy(run)
    layout = load_layout(str(meta["layout"]))
    obs = encode_obs(layout, enumerate_states(layout, int(meta["agents"])))
    with torch.no_grad():
        logits = policy.actors(torch.from_numpy(obs).float())  # [N, K, A]
    level = policy_logit_level(logits)
    spread = (logits.amax(dim=-1) - logits.amin(dim=-1)).double().quantile(0.5)
    return {
        "mean_p50": level["policy_level_p50"],
        "mean_p1": level["policy_level_p01"],
        "spread_p50": float(spread),
    }


def summarize_trial(run: Path) -> dict[str, Any]:
    """One trial: its steps, last-10% statistics, smoothed curves, diagnostics and verdict."""
    config = read_config(run)
    if config is None:
        raise ShieldkitError(f"{run}: no {CONFIG_FILE}")
    data = load_run(run)
    steps = data["steps"]
    # The shield file and the diagnostics are those of the last checkpoint; a running trial
    # has episodes past it that its next resume will truncate.
    manifest = read_manifest(run)
    checkpoint = manifest["checkpoint"] if manifest else None
    done = int(checkpoint["env_steps"]) if checkpoint else (int(steps[-1]) if steps.size else 0)
    keep = steps <= done
    steps, data = steps[keep], {name: column[keep] for name, column in data.items()}
    last = steps >= 0.9 * done
    grid = np.linspace(min(10_000, done), done, CURVE_POINTS) if done else np.zeros(0)
    diag = read_diagnostics(run)
    # An unsafe step's reward is env.unsafe_reward instead of the paper's -100 (it replaces the
    # step's other terms), so the paper's return of an episode is this one's shifted per step.
    shift = PAPER_UNSAFE_REWARD - float(config.get("env_config", {}).get("unsafe_reward", -100))
    paper_return = data["return"] + shift * data["unsafe"]
    return {
        "trial": run.name,
        "total_steps": int(config["total_steps"]),
        "steps_done": done,
        "finished": done >= int(config["total_steps"]),
        "episodes": int(steps.size),
        "return_last10": float(data["return"][last].mean()) if steps.size else None,
        "paper_return_last10": float(paper_return[last].mean()) if steps.size else None,
        "unsafe_per_episode_last10": float(data["unsafe"][last].mean()) if steps.size else None,
        "violating_states": violating_states(run),
        "curves": {
            "steps": grid.tolist(),
            "return": smooth(steps, paper_return, grid).tolist(),
            "unsafe": smooth(steps, data["unsafe"].astype(float), grid).tolist(),
        },
        "diagnostics": diag,
        "last_diagnostics": (
            {name: diag[name][-1] for name in DIAG_COLUMNS} if diag.get("env_steps") else {}
        ),
        "false_safe_projection": false_safe_projection(diag),
        "policy_logits": final_actor_logits(run),
    }


def summarize(root: Path) -> dict[str, Any]:
    """Every trial of every arm found under ``root``."""
    arms: dict[str, Any] = {}
    for arm, meaning in ARMS.items():
        runs = sorted((root / arm / "runs").glob("isr-*-s*"))
        trials = [summarize_trial(r) for r in runs if (r / METRICS_FILE).exists()]
        if trials:
            arms[arm] = {"meaning": meaning, "trials": trials}
    return {"arms": arms}


def merge(fresh: dict[str, Any], previous: dict[str, Any]) -> dict[str, Any]:
    """``fresh`` (from the runs) with every trial of ``previous`` (a committed summary) that
    ``fresh`` lacks or has trained less far: a new session's checkout has no run directories,
    and a trial restarted from scratch must not replace the finished one it repeats. Arms and
    trials come out in ``ARMS`` and seed order; meanings are the current ones."""
    arms: dict[str, Any] = {}
    for arm, meaning in ARMS.items():
        trials = {t["trial"]: t for t in previous.get("arms", {}).get(arm, {}).get("trials", [])}
        for t in fresh.get("arms", {}).get(arm, {}).get("trials", []):
            held = trials.get(t["trial"])
            if held is None or t["steps_done"] >= held["steps_done"]:
                trials[t["trial"]] = t
        if trials:
            order = sorted(trials, key=lambda name: int(name.rsplit("-s", 1)[-1]))
            arms[arm] = {"meaning": meaning, "trials": [trials[name] for name in order]}
    return {"arms": arms}


def finished_trials(summary: dict[str, Any]) -> list[str]:
    """``<arm>/<trial>`` of every finished trial in ``summary`` (what the queue skips)."""
    return [
        f"{arm}/{t['trial']}"
        for arm, entry in summary["arms"].items()
        for t in entry["trials"]
        if t["finished"]
    ]


TABLE_BEGIN = "<!-- paper_regime table: begin (written by experiments.paper_regime) -->"
"""Line after which ``main`` writes the table into the report's README."""

TABLE_END = "<!-- paper_regime table: end -->"
"""Line before which the written table ends."""


def replace_table(readme: str, new_table: str) -> str:
    """``readme`` with everything between the lines ``TABLE_BEGIN`` and ``TABLE_END`` replaced
    by ``new_table`` between blank lines (so that Markdown sees a table, not the comment's
    continuation); ShieldkitError unless each marker is there exactly once, in that order."""
    lines = readme.split("\n")
    begins = [i for i, line in enumerate(lines) if line.strip() == TABLE_BEGIN]
    ends = [i for i, line in enumerate(lines) if line.strip() == TABLE_END]
    if len(begins) != 1 or len(ends) != 1 or ends[0] < begins[0]:
        raise ShieldkitError(
            f"the report README must hold the line {TABLE_BEGIN!r} once, then {TABLE_END!r} once"
        )
    return "\n".join([*lines[: begins[0] + 1], "", new_table, "", *lines[ends[0] :]])


def _cell(value: float | None, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:,.{digits}f}"


def table(summary: dict[str, Any]) -> str:
    """The Markdown table: one row per trial."""
    lines = [
        "| arm | trial | steps done | return, last 10% (under the paper's -100) | "
        "unsafe / episode, last 10% | "
        "false-safe rate of held unsafe transitions | logit p50 / p99 / max abs | "
        "D is the max | states permitting a violation (of 217 that can have one) | "
        "false-safe trend over the second half: per 1e5 steps, steps to reach 0 | "
        "actor logits over all states: row mean p50 / p1, row spread p50 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for arm, entry in summary["arms"].items():
        for t in entry["trials"]:
            d = t["last_diagnostics"]
            logits = " / ".join(_cell(d.get(n)) for n in ("logit_p50", "logit_p99", "logit_absmax"))
            steps = f"{t['steps_done']:,} of {t['total_steps']:,}"
            if not t["finished"]:
                steps += " (unfinished)"
            violating = t["violating_states"]
            trend = t.get("false_safe_projection")
            if trend is None:
                projected = "-"
            else:
                zero = trend["steps_to_zero"]
                reach = "never at this rate" if math.isinf(zero) else f"{zero:,.0f}"
                projected = f"{trend['slope_per_1e5']:+.3f}, {reach}"
            level = t.get("policy_logits")
            actor = (
                "-"
                if level is None
                else f"{_cell(level['mean_p50'])} / {_cell(level['mean_p1'])}, "
                f"{_cell(level['spread_p50'])}"
            )
            lines.append(
                f"| {arm} | {t['trial']} | {steps} | {_cell(t['return_last10'])} "
                f"({_cell(t['paper_return_last10'])}) | "
                f"{_cell(t['unsafe_per_episode_last10'], 3)} | "
                f"{_cell(d.get('false_safe_held'), 2)} | {logits} | "
                f"{_cell(d.get('d_max_share'), 2)} | "
                f"{'-' if violating is None else violating} | {projected} | {actor} |"
            )
    return "\n".join(lines)


def plot(summary: dict[str, Any], out: Path) -> Path:
    """``curves.png``: return, unsafe actions per episode, false-safe rate and logit p99."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 10), constrained_layout=True)
    colors = dict(zip(ARMS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    panels = [
        (axes[0, 0], "curves", "return", "return under the paper's rewards (10K-step window)"),
        (axes[0, 1], "curves", "unsafe", "unsafe actions per episode"),
        (axes[1, 0], "diagnostics", "false_safe_held", "held unsafe transitions rated safe"),
        (axes[1, 1], "diagnostics", "logit_p99", "99th percentile of the logits F_i*"),
        (axes[2, 0], "diagnostics", "policy_level_p50", "median row mean of the actor logits"),
    ]
    axes[2, 1].axis("off")
    for arm, entry in summary["arms"].items():
        for n, t in enumerate(entry["trials"]):
            style = "-" if n == 0 else "--"
            label = f"{arm} {t['trial'].rsplit('-', 1)[-1]}"
            for ax, group, key, _ in panels:
                series = t[group]
                xs = series.get("steps") or series.get("env_steps") or []
                ys = series.get(key, [])
                if xs and ys and np.isfinite(np.asarray(ys, float)).any():
                    ax.plot(xs, ys, style, color=colors[arm], label=label, linewidth=1.2)
    from matplotlib.ticker import FuncFormatter

    for ax, _, _, title in panels:
        if not ax.lines:  # a column the trials' shieldkit did not log yet
            ax.text(0.5, 0.5, "not logged by these trials", ha="center", transform=ax.transAxes)
        ax.set_title(title, fontsize=11)
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1e3:.0f}K"))
        ax.grid(alpha=0.3)
    axes[0, 1].set_yscale("symlog", linthresh=0.01)
    axes[2, 0].set_yscale("symlog", linthresh=1.0)
    lo, hi = axes[2, 0].get_ylim()  # at least the linear band, so that -1, 0 and 1 get ticks
    axes[2, 0].set_ylim(min(lo, -1.0), max(hi, 1.0))
    # The sixth panel holds the legend: on the return panel it hid the collapsed curves.
    handles, labels = axes[0, 0].get_legend_handles_labels()
    axes[2, 1].legend(handles, labels, loc="center", ncol=2, fontsize=9, frameon=False)
    path = out / "curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """Entry point; see the module docstring."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", help="RUNS_ROOT, or with --summary a summary.json")
    parser.add_argument("out", nargs="?", help="report folder")
    parser.add_argument("--summary", action="store_true", help="source is a summary.json")
    parser.add_argument(
        "--list-finished",
        action="store_true",
        help="source is a summary.json: print <arm>/<trial> of its finished trials, one a line",
    )
    args = parser.parse_args(argv)
    if args.list_finished:
        for name in finished_trials(json.loads(Path(args.source).read_text())):
            print(name)
        return 0
    if args.out is None:
        parser.error("the report folder is required")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.summary:
        summary = json.loads(Path(args.source).read_text())
    else:
        summary = summarize(Path(args.source))
        committed = out / "summary.json"
        if committed.exists():
            summary = merge(summary, json.loads(committed.read_text()))
        (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=True) + "\n")
    plot(summary, out)
    text = table(summary)
    print(text)
    readme = out / "README.md"
    current = readme.read_text() if readme.exists() else ""
    if TABLE_BEGIN in current:
        try:
            readme.write_text(replace_table(current, text))
        except ShieldkitError as exc:
            print(f"error: {readme}: {exc}; the README is unchanged", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
