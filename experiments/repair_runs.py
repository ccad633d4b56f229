"""Repair the final shield of each given run and tabulate before and after.

Usage (from the repository root)::

    .venv/bin/python -m experiments.repair_runs OUT_DIR RUN_DIR [RUN_DIR ...] [--shields DIR]
    .venv/bin/python -m experiments.repair_runs --summary OUT_DIR/summary.json OUT_DIR

The first form runs ``shieldkit.repair.repair`` (default settings, the same as ``shieldkit
repair``) on each run directory's ``shield.safetensors``, writes each repaired shield and its
``repair.json`` under ``DIR/<name>/`` (default ``runs/repaired``: raw data, kept out of git)
and the table rows in ``OUT_DIR/summary.json``; both forms then write
``OUT_DIR/repair_table.md`` from the summary alone, so a committed summary regenerates the
table without the runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

COLUMNS = (
    ("run", "run"),
    ("violations before", "before_violations"),
    ("in states", "before_states"),
    ("deadlocked before", "before_deadlocked"),
    ("blocked before", "before_blocked"),
    ("blocked after", "after_blocked"),
    ("most permissive", "most_permissive"),
    ("fine-tuning rounds", "rounds"),
    ("weight change", "weight_change"),
    ("exception states", "exception_states"),
    ("seconds", "seconds"),
    ("certified (1)+(2)+(3)", "certified"),
)


def repair_row(run: Path, out: Path) -> dict[str, Any]:
    """Repair one run's shield; returns its summary row (the repaired file goes to ``out``)."""
    from shieldkit.repair import repair
    from shieldkit.shield_io import load_shield, save_shield
    from shieldkit.table import TableShield

    outcome = repair(load_shield(run))
    out.mkdir(parents=True, exist_ok=True)
    if outcome.certified and isinstance(outcome.shield, TableShield):
        outcome.shield.save(out / "shield.json")
    elif outcome.certified:
        save_shield(outcome.shield, out / "shield.safetensors")
    data = outcome.to_json()
    (out / "repair.json").write_text(json.dumps(data, indent=2) + "\n")
    before, after = data["before"], data["after"]
    return {
        "run": str(run),
        "before_violations": before["violations"],
        "before_states": before["violating_states"],
        "before_deadlocked": before["deadlocked_states"],
        "before_blocked": before["safe_joint_actions_blocked"],
        "after_blocked": after["safe_joint_actions_blocked"],
        "after_violations": after["violations"],
        "most_permissive": after["most_permissive_blocked"],
        "rounds": data["finetune_rounds"],
        "weight_change": data["weight_change"],
        "exception_states": data["exception_states"],
        "seconds": data["seconds"],
        "certified": data["certified"],
    }


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, float):
        return f"{value:.1%}" if value < 1 else f"{value:.1f}"
    if value is None:
        return "-"
    return f"{value:,}" if isinstance(value, int) else str(value)


def table(rows: list[dict[str, Any]]) -> str:
    """The Markdown table of the rows (weight change as a percentage, seconds as is)."""
    head = "| " + " | ".join(label for label, _ in COLUMNS) + " |"
    rule = "|" + "---|" * len(COLUMNS)
    body = []
    for row in rows:
        cells = []
        for _, key in COLUMNS:
            value = row.get(key)
            cells.append(f"{value:.1f}" if key == "seconds" else _cell(value))
        body.append("| " + " | ".join(cells) + " |")
    certified = sum(bool(r["certified"]) for r in rows)
    return "\n".join([head, rule, *body, "", f"{certified} of {len(rows)} certified."]) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("runs", nargs="*", type=Path)
    parser.add_argument("--summary", type=Path, default=None)
    parser.add_argument("--shields", type=Path, default=Path("runs/repaired"))
    args = parser.parse_args(argv)
    if args.summary is not None:
        rows = json.loads(args.summary.read_text())["rows"]
    else:
        rows = []
        for run in args.runs:
            name = f"{run.parent.name}-{run.name}" if run.is_dir() else run.stem
            rows.append(repair_row(run, args.shields / name))
            print(f"{name}: certified {rows[-1]['certified']} in {rows[-1]['seconds']:.1f} s")
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "summary.json").write_text(json.dumps({"rows": rows}, indent=2) + "\n")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "repair_table.md").write_text(table(rows))
    return 0 if all(r["certified"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
