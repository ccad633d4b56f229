"""What ``reports/`` commits: results only, small, indexed, and regenerable without raw runs."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from shieldkit.sweep import run_experiment

ROOT = Path(__file__).resolve().parents[2]
REPORTS = ROOT / "reports"
PAPER_METHODS = ("shielded", "unshielded", "reward-aug")
"""The methods of the paper's grid, which the committed reproduction ran."""
RUN_DATA = (".safetensors", ".tar.gz", ".tgz", ".tar", ".npz", ".pt")


def tracked_report_files() -> list[Path]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "reports"], cwd=ROOT, capture_output=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("needs a git checkout")
    files = [ROOT / name for name in out.decode().split("\0") if name]
    return [f for f in files if f.exists()]


def current_reports() -> list[Path]:
    return sorted(p for p in REPORTS.iterdir() if p.is_dir() and p.name != "archive")


def test_reports_hold_no_weights_archives_or_checkpoints() -> None:
    run_data = [f for f in tracked_report_files() if f.name.endswith(RUN_DATA)]
    assert run_data == []


def test_no_report_file_is_over_2_mb_and_all_together_are_under_25_mb() -> None:
    sizes = {f: f.stat().st_size for f in tracked_report_files()}
    assert [f for f, size in sizes.items() if size > 2_000_000] == []
    assert sum(sizes.values()) < 25_000_000


def test_the_index_names_every_current_report_and_no_other() -> None:
    index = (REPORTS / "README.md").read_text()
    listed = {line.split("](")[1].split("/")[0] for line in index.splitlines() if "](" in line}
    assert {p.name for p in current_reports()} <= listed
    assert listed <= {p.name for p in current_reports()} | {"archive"}


def test_every_current_report_has_a_readme_and_a_summary() -> None:
    for report in current_reports():
        assert (report / "README.md").exists(), report
        assert (report / "summary.json").exists(), report


def test_every_archived_report_opens_by_naming_what_replaced_it() -> None:
    archived = sorted(p for p in (REPORTS / "archive").iterdir() if p.is_dir())
    assert archived
    for report in archived:
        first = (report / "README.md").read_text().splitlines()[0]
        assert first.startswith("> Archived: superseded by "), report


def test_the_reproduction_report_regenerates_from_its_committed_trials(tmp_path: Path) -> None:
    """``--report-only`` on the trial records committed in reports/paper_v6/runs gives the
    committed summary.json and the committed README, but for the wall time (which only the
    run that trained measured)."""
    committed = REPORTS / "paper_v6"
    shutil.copytree(committed / "runs", tmp_path / "runs")
    argv = "experiment paper --trials 3 --preset quick --backend local --out reports/paper_v6"
    report, _ = run_experiment(
        tmp_path, 3, "quick", 500_000, "local", methods=PAPER_METHODS,
        argv=[*argv.split(), "--steps", "500000"], progress=False, report_only=True,
    )  # fmt: skip
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == json.loads((committed / "summary.json").read_text())
    wall_time = ", 53 min wall time"
    assert report.read_text() == (committed / "README.md").read_text().replace(wall_time, "")
