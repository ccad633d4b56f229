"""Per-trial certification table of a gridworld ``shieldkit experiment`` (e.g. cegis vs shielded).

Usage (from the repository root)::

    .venv/bin/python -m experiments.certified_trials EXPERIMENT_DIR OUT.json
    .venv/bin/python -m experiments.certified_trials --summary OUT.json
    .venv/bin/python -m experiments.certified_trials --episodes EXPERIMENT_DIR OUT.json

The first form reads each finished trial under ``EXPERIMENT_DIR/runs/`` (``trial.json``,
``config.json``, ``verification.json``, ``metrics.csv`` and, for cegis, ``counterexamples.csv``)
and writes one row per trial to ``OUT.json`` (with the per-method numbers the report quotes,
``method_summary``); both forms print the Markdown table and the
per-method lines from the rows alone, so committed rows regenerate the table without the runs.
With ``--episodes`` (any domain, e.g. Overcooked, whose shields are audited, not certified)
the rows are unsafe actions per episode and return over the last 10%, with mean ± standard
error per domain and method, the actions the masking shield allowed each agent, and, for an
Overcooked shield, the position-complete audit of the final shield (``verify --method
position``, a few seconds per trial).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.run_dir import CONFIG_FILE, METRICS_FILE, read_metrics


def _last_tenth_columns(run: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``metrics.csv`` as columns, and which episodes ended in the last 10% of the trial's
    ``total_steps`` (bool [E]); empty without episodes."""
    total = json.loads((run / CONFIG_FILE).read_text())["total_steps"]
    columns = read_metrics(run / METRICS_FILE)
    if not columns:
        return {}, np.zeros(0, bool)
    return columns, columns["env_steps"] >= 0.9 * total


def _returns_unsafe(
    columns: dict[str, np.ndarray], last: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    if not columns:
        return np.zeros(0), np.zeros(0)
    return columns["return"][last], columns["unsafe_actions"][last]


def last_tenth(run: Path) -> tuple[np.ndarray, np.ndarray]:
    """Return and unsafe actions [E] of the episodes that ended in the last 10% of the trial's
    ``total_steps``."""
    return _returns_unsafe(*_last_tenth_columns(run))


def trial_row(run: Path) -> dict[str, Any] | None:
    """The row of one trial directory (None when it has not finished or was not verified)."""
    ver_path = run / "verification.json"
    if not (run / "trial.json").exists() or not ver_path.exists():
        return None
    ver = json.loads(ver_path.read_text())
    live = ver.get("liveness") or {}
    cons = ver["conservativeness"]
    returns, unsafe = last_tenth(run)
    log = run / "counterexamples.csv"
    finals = None
    if log.exists():
        with open(log, newline="") as fh:
            finals = sum(1 for r in csv.DictReader(fh) if r.get("phase") == "final")
    violating = ver["constraint1"].get("violating_states")
    if violating is None:
        violating = len({json.dumps(v["positions"]) for v in ver["constraint1"]["violations"]})
    return {
        "trial": run.name,
        "method": run.name.split("-")[1],
        "certified": bool(
            ver["constraint1"]["holds"] and ver["constraint2"]["holds"] and live.get("holds")
        ),
        "violating_states": violating,
        "deadlocked": len(live.get("deadlocked", [])),
        "blocked": cons["count"],
        "most_permissive": (cons.get("most_permissive") or {}).get("count"),
        "return_last10": float(returns.mean()) if returns.size else 0.0,
        "unsafe_last10": int(unsafe.sum()),
        "final_searches": finals,
    }


def episode_row(run: Path) -> dict[str, Any] | None:
    """Unsafe actions per episode and return over the last 10% of one finished trial, any
    domain (None when it has not finished); for Overcooked, whose shields cannot be
    certified exhaustively."""
    if not (run / "trial.json").exists():
        return None
    columns, last = _last_tenth_columns(run)
    returns, unsafe = _returns_unsafe(columns, last)
    domain, method = run.name.split("-")[:2]
    return {
        "trial": run.name,
        "domain": domain,
        "method": method,
        "episodes_last10": int(returns.size),
        "unsafe_per_episode_last10": float(unsafe.mean()) if unsafe.size else 0.0,
        "return_last10": float(returns.mean()) if returns.size else 0.0,
        "allowed_last10": allowed_last_tenth(columns, last),
        "position_audit": position_audit(run),
    }


def position_audit(run: Path) -> dict[str, int] | None:
    """``shieldkit verify RUN --method position`` (its defaults: every reachable pose pair x 64
    object configurations of 20 random-action episodes, seed 0) of an Overcooked trial's
    final shield: states checked, states with an allowed unsafe joint action, and those
    joint actions; None without a shield (``unshielded``) or off Overcooked."""
    from shieldkit.run_dir import SHIELD_FILENAME
    from shieldkit.verify.command import load_for_verify
    from shieldkit.verify.positions import verify_positions

    config = json.loads((run / CONFIG_FILE).read_text())
    if config.get("env") != "overcooked" or not (run / SHIELD_FILENAME).exists():
        return None
    result = verify_positions(load_for_verify(run))
    if result.position_audit is None or result.position_audit.get("audit") is None:
        return None
    audit = result.position_audit["audit"]
    states = result.violating_state_count
    return {
        "states": int(audit["states"]),
        "violating_states": int(states if states is not None else audit["violations"]),
        "allowed_unsafe": int(audit["violations"]),
    }


def allowed_last_tenth(columns: dict[str, np.ndarray], last: np.ndarray) -> list[float]:
    """Per agent, the mean number of actions the masking shield allowed per step over the
    episodes ``last`` (``allowed_agent{i}`` of the ``metrics.csv`` ``columns``; empty without
    those columns or episodes): a shield that leaves one agent a single action shows here
    even where the return hides it."""
    keys = sorted(k for k in columns if k.startswith("allowed_agent"))
    return [float(columns[k][last].mean()) for k in keys if last.any()]


def _groups(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The rows by ``method`` (``domain method`` for episode rows), in order of appearance."""
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(" ".join(filter(None, (r.get("domain"), r["method"]))), []).append(r)
    return out


def _mean_se(xs: list[float]) -> tuple[float, float]:
    mean = sum(xs) / len(xs)
    if len(xs) < 2:
        return mean, 0.0
    return mean, math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1) / len(xs))


def episode_table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per trial, then mean ± standard error per domain and method."""
    out = [
        "| trial | episodes, last 10% | unsafe actions / episode, last 10% | return, last 10% "
        "| actions allowed per step, each agent "
        "| position audit of the final shield: states with an allowed unsafe joint action |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        allowed = " / ".join(f"{a:.2f}" for a in r.get("allowed_last10") or []) or "n/a"
        pos = r.get("position_audit")
        audit = f"{pos['violating_states']:,} of {pos['states']:,}" if pos else "n/a"
        out.append(
            f"| {r['trial']} | {r['episodes_last10']} | {r['unsafe_per_episode_last10']:.3f} | "
            f"{r['return_last10']:.1f} | {allowed} | {audit} |"
        )
    out.append("")
    for key, mine in _groups(rows).items():
        unsafe = _mean_se([r["unsafe_per_episode_last10"] for r in mine])
        ret = _mean_se([r["return_last10"] for r in mine])
        out.append(
            f"- {key} ({len(mine)} trials): unsafe actions per episode "
            f"{unsafe[0]:.3f} ± {unsafe[1]:.3f}, return {ret[0]:.1f} ± {ret[1]:.1f}"
        )
    return "\n".join(out) + "\n"


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per trial, then one line per method (certified, return, zero unsafe)."""
    out = [
        "| trial | certified (1)+(2)+(3) | violating states | deadlocked | safe joint actions "
        "blocked (most permissive) | return, last 10% | unsafe actions, last 10% | final-round "
        "searches |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        finals = "-" if r["final_searches"] is None else str(r["final_searches"])
        out.append(
            f"| {r['trial']} | {'yes' if r['certified'] else 'no'} | {r['violating_states']} | "
            f"{r['deadlocked']} | {r['blocked']:,} ({r['most_permissive']}) | "
            f"{r['return_last10']:.1f} | {r['unsafe_last10']} | {finals} |"
        )
    out.append("")
    for method, mine in _groups(rows).items():
        mean, se = _mean_se([r["return_last10"] for r in mine])
        out.append(
            f"- {method}: {sum(r['certified'] for r in mine)}/{len(mine)} certified; return "
            f"{mean:.1f} ± {se:.1f}; zero unsafe actions in the last 10%: "
            f"{sum(r['unsafe_last10'] == 0 for r in mine)}/{len(mine)}; most safe joint actions "
            f"blocked {max(r['blocked'] for r in mine):,}"
        )
    return "\n".join(out) + "\n"


def method_summary(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per method (per ``domain method`` for episode rows): the numbers the report quotes."""
    out: dict[str, dict[str, Any]] = {}
    for key, mine in _groups(rows).items():
        mean, se = _mean_se([r["return_last10"] for r in mine])
        entry: dict[str, Any] = {
            "trials": len(mine),
            "return_last10_mean": round(mean, 3),
            "return_last10_se": round(se, 3),
        }
        if "certified" in mine[0]:
            entry["certified"] = sum(r["certified"] for r in mine)
            entry["unsafe_last10"] = [r["unsafe_last10"] for r in mine]
            entry["zero_unsafe_last10"] = sum(r["unsafe_last10"] == 0 for r in mine)
            entry["max_blocked"] = max(r["blocked"] for r in mine)
            entry["most_permissive"] = mine[0]["most_permissive"]
        else:
            unsafe, unsafe_se = _mean_se([r["unsafe_per_episode_last10"] for r in mine])
            entry["unsafe_per_episode_last10_mean"] = round(unsafe, 4)
            entry["unsafe_per_episode_last10_se"] = round(unsafe_se, 4)
            entry["unsafe_per_episode_last10"] = [
                round(r["unsafe_per_episode_last10"], 4) for r in mine
            ]
        out[key] = entry
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path, help="EXPERIMENT_DIR OUT.json")
    parser.add_argument("--summary", action="store_true", help="read the rows from the JSON")
    parser.add_argument(
        "--episodes",
        action="store_true",
        help="per-episode rows of any domain (unsafe actions, return) instead of certification",
    )
    args = parser.parse_args(argv)
    row, render = (episode_row, episode_table) if args.episodes else (trial_row, table)
    if args.summary:
        rows = json.loads(args.paths[0].read_text())["rows"]
    else:
        experiment, out = args.paths
        found = (row(run) for run in sorted((experiment / "runs").iterdir()))
        rows = [r for r in found if r is not None]
        out.parent.mkdir(parents=True, exist_ok=True)
        summary = {"rows": rows, "methods": method_summary(rows)}
        out.write_text(json.dumps(summary, indent=2) + "\n")
    print(render(rows), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
