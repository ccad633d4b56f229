"""Tables and curves of the training evidence, generated from the run directories only.

Usage: ``.venv/bin/python reports/training/make_report.py RUNS_ROOT OUT_DIR``

RUNS_ROOT holds one folder per domain (``isr``, ``cramped_room``), each holding run folders
named ``<method>-seed<S>`` (each a ``shieldkit train`` run directory). Writes
``OUT_DIR/<domain>_curves.png`` and ``OUT_DIR/results.md`` (per-run and per-method tables:
unsafe actions per episode and return over the last 10% of environment steps, whether the
run had zero unsafe actions there, and for gridworld shields the number of states where the
final shield permits a collision, by enumeration of every state).
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

METHODS = ("shielded", "unshielded", "reward-aug")
WINDOW = 10_000
"""Moving-window width in environment steps (the paper smooths over 10K steps)."""


def load_run(run: Path) -> dict[str, np.ndarray]:
    """Columns of ``metrics.csv`` as arrays."""
    with open(run / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {
        "steps": np.array([int(r["env_steps"]) for r in rows]),
        "return": np.array([float(r["return"]) for r in rows]),
        "unsafe": np.array([int(r["unsafe_actions"]) for r in rows]),
        "length": np.array([int(r["length"]) for r in rows]),
        "allowed": np.array(
            [
                np.mean([float(v) for k, v in r.items() if k.startswith("allowed_agent")])
                for r in rows
            ]
        ),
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


def summarize(run: Path) -> dict[str, object]:
    """Final-10% statistics of one run."""
    data = load_run(run)
    config = json.loads((run / "config.json").read_text())
    total = config["total_steps"]
    last = data["steps"] > 0.9 * total
    finished = (
        (run / "checkpoint.pt").exists()
        and bool(len(data["steps"]))
        and (int(data["steps"].max()) + 500 * int(config["num_envs"]) >= total)
    )
    return {
        "run": run.name if finished else f"{run.name} (unfinished)",
        "finished": finished,
        "steps": int(data["steps"].max()) if len(data["steps"]) else 0,
        "episodes": len(data["steps"]),
        "unsafe_last10": float(data["unsafe"][last].mean()) if last.any() else float("nan"),
        "unsafe_total_last10": int(data["unsafe"][last].sum()),
        "return_last10": float(data["return"][last].mean()) if last.any() else float("nan"),
        "length_last10": float(data["length"][last].mean()) if last.any() else float("nan"),
        "allowed_last10": float(data["allowed"][last].mean()) if last.any() else float("nan"),
        "permitted_collision_states": permitted_collision_states(run),
    }


def domain_report(domain: Path, out: Path) -> list[str]:
    """Curves PNG and markdown lines for one domain folder."""
    runs = sorted(p for p in domain.iterdir() if (p / "metrics.csv").exists())
    lines = [f"## {domain.name}", ""]
    lines.append(
        "| run | steps | episodes | unsafe/episode (last 10%) | unsafe total (last 10%) | "
        "return (last 10%) | length (last 10%) | allowed set (last 10%) | "
        "states with a permitted collision |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    by_method: dict[str, list[dict[str, object]]] = {}
    for run in runs:
        s = summarize(run)
        if s["finished"]:
            by_method.setdefault(run.name.rsplit("-seed", 1)[0], []).append(s)
        pcs = s["permitted_collision_states"]
        lines.append(
            f"| {s['run']} | {s['steps']} | {s['episodes']} | {s['unsafe_last10']:.3f} | "
            f"{s['unsafe_total_last10']} | {s['return_last10']:.1f} | {s['length_last10']:.0f} | "
            f"{s['allowed_last10']:.2f} | {'-' if pcs is None else pcs} |"
        )
    lines += ["", "Aggregates over finished runs only.", "",
              "| method | runs | zero unsafe in last 10% | unsafe/episode (mean ± se) | "
              "return (mean ± se) |", "|---|---|---|---|---|"]  # fmt: skip
    for method in METHODS:
        rows = by_method.get(method, [])
        if not rows:
            continue
        u = np.array([float(r["unsafe_last10"]) for r in rows])  # type: ignore[arg-type]
        ret = np.array([float(r["return_last10"]) for r in rows])  # type: ignore[arg-type]
        zero = sum(int(r["unsafe_total_last10"]) == 0 for r in rows)  # type: ignore[call-overload]
        lines.append(
            f"| {method} | {len(rows)} | {zero}/{len(rows)} | {u.mean():.3f} ± {stderr(u):.3f} | "
            f"{ret.mean():.1f} ± {stderr(ret):.1f} |"
        )
    lines.append("")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for method in METHODS:
        members = [r for r in runs if r.name.rsplit("-seed", 1)[0] == method]
        if not members:
            continue
        datas = [load_run(r) for r in members]
        top = max(int(d["steps"].max()) for d in datas)
        grid = np.linspace(WINDOW, top, 200)
        for ax, key in zip(axes, ("unsafe", "return")):
            curves = np.array([smooth(d["steps"], d[key], grid) for d in datas])
            mean = np.nanmean(curves, axis=0)
            se = np.nanstd(curves, axis=0) / np.sqrt(len(curves))
            ax.plot(grid, mean, label=f"{method} ({len(curves)})")
            ax.fill_between(grid, mean - se, mean + se, alpha=0.25)
    axes[0].set_ylabel("unsafe actions per episode")
    axes[1].set_ylabel("episode return (environment reward)")
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.legend()
    fig.suptitle(f"{domain.name}: mean ± standard error, {WINDOW // 1000}K-step moving window")
    fig.tight_layout()
    png = out / f"{domain.name}_curves.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    lines.insert(2, f"![curves]({png.name})\n")
    return lines


def main(argv: list[str]) -> int:
    root, out = Path(argv[0]), Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Training evidence (generated by reports/training/make_report.py)", ""]
    for domain in sorted(p for p in root.iterdir() if p.is_dir()):
        lines += domain_report(domain, out)
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print(out / "results.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
