"""Tables and curves of the training evidence: from the run directories, or from the
``summary.json`` a report commits.

Usage (from the repository root)::

    .venv/bin/python -m experiments.make_report RUNS_ROOT OUT_DIR
    .venv/bin/python -m experiments.make_report --summary OUT_DIR/summary.json OUT_DIR

RUNS_ROOT holds one folder per domain (``isr``, ``cramped_room``), each holding run folders
named ``<method>-seed<S>`` (each a ``shieldkit train`` run directory). The first form reads
only the run directories (``metrics.csv``, ``config.json``, ``shield.safetensors``) and writes
``OUT_DIR/summary.json``; both forms then write, from that summary alone,
``OUT_DIR/<domain>_curves.png`` and ``OUT_DIR/results.md`` (per-run and per-method tables:
unsafe actions per episode and return over the last 10% of environment steps, whether the
run had zero unsafe actions there, and for gridworld shields the number of states where the
final shield permits a collision, by enumeration of every state).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.run_dir import METRICS_FILE, read_metrics

METHODS = ("shielded", "unshielded", "reward-aug")
WINDOW = 10_000
"""Moving-window width in environment steps (the paper smooths over 10K steps)."""
CURVE_POINTS = 200
"""Points of each smoothed curve, from WINDOW to the method's last episode."""


def load_run(run: Path) -> dict[str, np.ndarray]:
    """Columns of ``metrics.csv`` as arrays (read by ``shieldkit.run_dir.read_metrics``)."""
    columns = read_metrics(run / METRICS_FILE)
    if not columns:
        empty = np.zeros(0)
        return {
            "steps": empty.astype(int),
            "return": empty,
            "unsafe": empty.astype(int),
            "length": empty.astype(int),
            "allowed": empty,
        }
    allowed = [v for k, v in columns.items() if k.startswith("allowed_agent")]
    return {
        "steps": columns["env_steps"].astype(int),
        "return": columns["return"],
        "unsafe": columns["unsafe_actions"].astype(int),
        "length": columns["length"].astype(int),
        "allowed": np.mean(allowed, axis=0),
    }


def permitted_collision_states(run: Path) -> int | None:
    """States of a gridworld run's final shield that permit an unsafe joint action."""
    if not (run / "shield.safetensors").exists():
        return None
    from shieldkit.envs.gridworld import (
        encode_obs,
        enumerate_states,
        load_layout,
        pair_unsafe_tables,
    )
    from shieldkit.shield_io import load_shield

    shield = load_shield(run)
    if shield.meta.env_id != "gridworld":
        return None
    layout = load_layout(shield.meta.layout or "isr")
    positions = enumerate_states(layout, shield.meta.agents)
    allowed = shield.allowed(encode_obs(layout, positions))
    same, swap = pair_unsafe_tables(layout, positions)
    bad = np.zeros(len(positions), bool)
    k = shield.meta.agents
    for i in range(k):
        for j in range(i + 1, k):
            pair = allowed[:, i, :, None] & allowed[:, j, None, :]
            bad |= (pair & (same | swap)[:, i, j]).any(axis=(1, 2))
    return int(bad.sum())


def smooth(steps: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Mean of the episodes that ended in (g - WINDOW, g] for every grid point g."""
    out = np.full(len(grid), np.nan)
    for n, g in enumerate(grid):
        m = (steps > g - WINDOW) & (steps <= g)
        if m.any():
            out[n] = values[m].mean()
    return out


def stderr(x: np.ndarray) -> float:
    """Standard error of the mean (0 for a single value)."""
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def method_of(run: Path) -> str:
    """``shielded`` of ``shielded-seed3``."""
    return run.name.rsplit("-seed", 1)[0]


def summarize(run: Path) -> dict[str, Any]:
    """Final-10% statistics of one run. It is finished when its last episode ended within one
    horizon of episodes (500 steps per environment) of the configured total."""
    data = load_run(run)
    config = json.loads((run / "config.json").read_text())
    total = config["total_steps"]
    last = data["steps"] > 0.9 * total
    finished = bool(len(data["steps"])) and (
        int(data["steps"].max()) + 500 * int(config["num_envs"]) >= total
    )
    return {
        "run": run.name,
        "method": method_of(run),
        "finished": finished,
        "steps": int(data["steps"].max()) if len(data["steps"]) else 0,
        "episodes": len(data["steps"]),
        "unsafe_last10": float(data["unsafe"][last].mean()) if last.any() else math.nan,
        "unsafe_total_last10": int(data["unsafe"][last].sum()),
        "return_last10": float(data["return"][last].mean()) if last.any() else math.nan,
        "length_last10": float(data["length"][last].mean()) if last.any() else math.nan,
        "allowed_last10": float(data["allowed"][last].mean()) if last.any() else math.nan,
        "permitted_collision_states": permitted_collision_states(run),
    }


def method_curves(members: list[Path]) -> dict[str, Any]:
    """Mean and standard error across the runs of one method of the smoothed unsafe actions
    and return, on a grid of CURVE_POINTS env-step values."""
    datas = [load_run(r) for r in members]
    top = max(int(d["steps"].max()) for d in datas)
    grid = np.linspace(WINDOW, top, CURVE_POINTS)
    out: dict[str, Any] = {"runs": len(datas), "grid": grid.tolist()}
    for key in ("unsafe", "return"):
        curves = np.array([smooth(d["steps"], d[key], grid) for d in datas])
        mean = np.nanmean(curves, axis=0)
        se = np.nanstd(curves, axis=0) / np.sqrt(len(curves))
        out[key] = {"mean": mean.tolist(), "se": se.tolist()}
    return out


def summarize_domain(domain: Path) -> dict[str, Any]:
    """``runs`` (``summarize`` of every run) and ``curves`` (``method_curves`` per method)."""
    runs = sorted(p for p in domain.iterdir() if (p / "metrics.csv").exists())
    curves = {}
    for method in METHODS:
        members = [r for r in runs if method_of(r) == method]
        if members:
            curves[method] = method_curves(members)
    return {"runs": [summarize(r) for r in runs], "curves": curves}


def summarize_root(root: Path) -> dict[str, Any]:
    """The summary a report commits: ``summarize_domain`` of every domain folder of ``root``."""
    domains = sorted(p for p in root.iterdir() if p.is_dir())
    return {"window": WINDOW, "domains": {d.name: summarize_domain(d) for d in domains}}


def to_json(summary: dict[str, Any]) -> str:
    """``summary`` as JSON, NaN written as null (``from_json`` reads them back)."""

    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(summary), indent=1) + "\n"


def read_summary(path: Path) -> dict[str, Any]:
    """A ``summary.json`` written by ``to_json``."""
    summary: dict[str, Any] = json.loads(path.read_text())
    return summary


def _number(x: float | None) -> float:
    return math.nan if x is None else float(x)


def _array(xs: list[float | None]) -> np.ndarray:
    return np.array([_number(x) for x in xs], dtype=np.float64)


def domain_lines(name: str, domain: dict[str, Any]) -> list[str]:
    """The Markdown of one domain: the curves' picture, the per-run and per-method tables."""
    lines = [f"## {name}", "", f"![curves]({name}_curves.png)\n"]
    lines.append(
        "| run | steps | episodes | unsafe/episode (last 10%) | unsafe total (last 10%) | "
        "return (last 10%) | length (last 10%) | allowed set (last 10%) | "
        "states with a permitted collision |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    by_method: dict[str, list[dict[str, Any]]] = {}
    for s in domain["runs"]:
        if s["finished"]:
            by_method.setdefault(s["method"], []).append(s)
        pcs = s["permitted_collision_states"]
        label = s["run"] if s["finished"] else f"{s['run']} (unfinished)"
        lines.append(
            f"| {label} | {s['steps']} | {s['episodes']} | {_number(s['unsafe_last10']):.3f} | "
            f"{s['unsafe_total_last10']} | {_number(s['return_last10']):.1f} | "
            f"{_number(s['length_last10']):.0f} | {_number(s['allowed_last10']):.2f} | "
            f"{'-' if pcs is None else pcs} |"
        )
    lines += ["", "Aggregates over finished runs only.", "",
              "| method | runs | zero unsafe in last 10% | unsafe/episode (mean ± se) | "
              "return (mean ± se) |", "|---|---|---|---|---|"]  # fmt: skip
    for method in METHODS:
        rows = by_method.get(method, [])
        if not rows:
            continue
        u = np.array([_number(r["unsafe_last10"]) for r in rows])
        ret = np.array([_number(r["return_last10"]) for r in rows])
        zero = sum(int(r["unsafe_total_last10"]) == 0 for r in rows)
        lines.append(
            f"| {method} | {len(rows)} | {zero}/{len(rows)} | {u.mean():.3f} ± {stderr(u):.3f} | "
            f"{ret.mean():.1f} ± {stderr(ret):.1f} |"
        )
    lines.append("")
    return lines


def plot_domain(name: str, domain: dict[str, Any], window: int, out: Path) -> Path:
    """``out/<name>_curves.png``: unsafe actions and return per method, mean ± SE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for method in METHODS:
        curve = domain["curves"].get(method)
        if curve is None:
            continue
        grid = np.array(curve["grid"])
        for ax, key in zip(axes, ("unsafe", "return")):
            mean, se = _array(curve[key]["mean"]), _array(curve[key]["se"])
            ax.plot(grid, mean, label=f"{method} ({curve['runs']})")
            ax.fill_between(grid, mean - se, mean + se, alpha=0.25)
    axes[0].set_ylabel("unsafe actions per episode")
    axes[1].set_ylabel("episode return (environment reward)")
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.legend()
    fig.suptitle(f"{name}: mean ± standard error, {window // 1000}K-step moving window")
    fig.tight_layout()
    png = out / f"{name}_curves.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def write_report(summary: dict[str, Any], out: Path) -> Path:
    """``results.md`` and the PNGs of ``summary`` into ``out``; returns the Markdown's path."""
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Training evidence (generated by experiments/make_report.py)", ""]
    for name, domain in summary["domains"].items():
        plot_domain(name, domain, int(summary["window"]), out)
        lines += domain_lines(name, domain)
    path = out / "results.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_root", type=Path, nargs="?", help="folder of domain folders")
    parser.add_argument("out", type=Path)
    parser.add_argument("--summary", type=Path, help="regenerate from this summary.json")
    args = parser.parse_args(argv)
    if (args.summary is None) == (args.runs_root is None):
        parser.error("give either RUNS_ROOT or --summary FILE")
    if args.summary is not None:
        summary = read_summary(args.summary)
    else:
        summary = read_summary_of(args.runs_root, args.out)
    print(write_report(summary, args.out))
    return 0


def read_summary_of(root: Path, out: Path) -> dict[str, Any]:
    """``summarize_root(root)``, written to ``out/summary.json`` and read back from it, so that
    the report drawn from runs is the one drawn from its summary."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(to_json(summarize_root(root)))
    return read_summary(out / "summary.json")


if __name__ == "__main__":
    raise SystemExit(main())
