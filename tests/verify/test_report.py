"""Reports: Markdown, self-contained HTML, JSON and PNGs; ``shieldkit report`` on run dirs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from shieldkit.cli import main
from shieldkit.envs.gridworld import load_layout
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.exhaustive import verify_exhaustive
from shieldkit.verify.permissive import most_permissive_table
from shieldkit.verify.report import MAX_DRAWN, write_report

ISR = load_layout("isr")


def allow_everything() -> TableShield:
    return TableShield(ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool))


def test_a_report_lists_every_violation_and_draws_the_first_fifty(tmp_path: Path) -> None:
    result = verify_exhaustive(allow_everything())
    assert len(result.violations) > MAX_DRAWN
    index = write_report(result, tmp_path / "rep")
    folder = index.parent
    for name in (
        "report.md",
        "verification.json",
        "violations.png",
        "allowed_heatmap.png",
    ):
        assert (folder / name).is_file(), name
    md = (folder / "report.md").read_text()
    rows = [line for line in md.splitlines() if re.match(r"^\| \d+ \| \[\[", line)]
    # One row per violating state, each naming every allowed unsafe joint action there.
    assert len(rows) == result.violating_states == 217
    assert sum(row.count("agent 0 ") for row in rows) == len(result.violations) == 662
    assert "0 stay, 1 up, 2 down, 3 left, 4 right" in md
    assert json.loads((folder / "verification.json").read_text()) == json.loads(
        json.dumps(result.to_json())
    )
    page = index.read_text()
    assert page.count('src="data:image/png;base64,') == 2
    assert not re.search(r'src="(?!data:)', page)  # self-contained: no external files
    assert "662 allowed unsafe joint actions in 217 states" in page


def test_a_clean_report_has_no_violation_picture(tmp_path: Path) -> None:
    index = write_report(verify_exhaustive(most_permissive_table(ISR, 2)), tmp_path)
    assert not (tmp_path / "violations.png").exists()
    assert not (tmp_path / "deadlocks.png").exists()
    assert "CERTIFIED" in index.read_text()


def test_a_stay_only_report_lists_and_draws_the_deadlocked_states(tmp_path: Path) -> None:
    index = write_report(verify_exhaustive(stay_only(ISR, 2)), tmp_path)
    assert (tmp_path / "deadlocks.png").is_file()
    md = (tmp_path / "report.md").read_text()
    assert "### Property (3): 1805 deadlocked states" in md
    assert "NOT CERTIFIED" in index.read_text()


def test_verify_report_flag_writes_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = most_permissive_table(ISR, 2).save(tmp_path / "best.json")
    assert main(["verify", str(path), "--report", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "index.html").is_file()
    capsys.readouterr()


def test_report_command_adds_learning_curves_for_run_directories(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = []
    for name, shield in (("clean", most_permissive_table(ISR, 2)), ("leaky", allow_everything())):
        run = tmp_path / name
        run.mkdir()
        # A table shield stands in for the run's shield file: load_shield reads either.
        (run / "shield.safetensors").write_text(json.dumps(shield.to_json()))
        rows = ["env_steps,episode,return,length,unsafe_actions"]
        rows += [f"{100 * i},{i},{-50 + i},{20},{int(i < 5)}" for i in range(1, 40)]
        (run / "metrics.csv").write_text("\n".join(rows) + "\n")
        runs.append(str(run))
    out = tmp_path / "report"
    assert main(["report", *runs, "--out", str(out)]) == 1  # the leaky shield violates
    assert (out / "learning_curves.png").is_file()
    page = (out / "index.html").read_text()
    assert "Learning curves" in page and "clean" in page and "leaky" in page
    assert len(list(out.glob("*/verification.json"))) == 2
    capsys.readouterr()


def test_report_command_rejects_a_path_that_is_not_a_run_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_report_command_lists_the_first_max_violations_and_keeps_the_counts_exact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "leaky"
    run.mkdir()
    (run / "shield.safetensors").write_text(json.dumps(allow_everything().to_json()))
    full = tmp_path / "full.json"
    assert main(["verify", str(run), "--max-violations", "-1", "--json", str(full)]) == 1
    every = json.loads(full.read_text())["constraint1"]["violations"]
    out = tmp_path / "report"
    assert main(["report", str(run), "--out", str(out), "--max-violations", "2"]) == 1
    (found,) = out.glob("**/verification.json")
    listed = json.loads(found.read_text())["constraint1"]
    assert listed["violations"] == every[:2]
    assert (listed["listed"], listed["count"]) == (2, len(every))
    capsys.readouterr()
