"""One exit-code rule for every command that ran a verification: it exits with the verdict.

0: every checked property holds (certified), 1: a verification found a violation, 2: bad input.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shieldkit.cli import main
from shieldkit.envs.gridworld import load_layout
from shieldkit.verify.permissive import most_permissive_table


@pytest.fixture
def certified(tmp_path: Path) -> Path:
    return most_permissive_table(load_layout("isr"), 2).save(tmp_path / "certified.json")


@pytest.fixture
def allows_everything(tmp_path: Path) -> Path:
    path = tmp_path / "all.json"
    table = {"format": "shieldkit.table/1", "env": "gridworld", "layout": "isr", "agents": 2,
             "default": "all", "states": []}  # fmt: skip
    path.write_text(json.dumps(table))
    return path


def test_verify_exits_0_on_a_certified_shield(
    certified: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(certified)]) == 0
    assert "CERTIFIED" in capsys.readouterr().out


def test_verify_exits_1_on_a_shield_that_allows_a_collision(
    allows_everything: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(allows_everything)]) == 1
    assert "VIOLATION FOUND" in capsys.readouterr().out


def test_verify_exits_2_on_a_missing_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(tmp_path / "nothing.safetensors")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_repair_exits_0_when_its_output_is_certified(
    allows_everything: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "repaired.json"
    assert main(["repair", str(allows_everything), "--out", str(out)]) == 0
    assert out.is_file()
    capsys.readouterr()
    assert main(["verify", str(out)]) == 0


def test_repair_exits_2_when_told_to_overwrite_its_input(
    allows_everything: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["repair", str(allows_everything), "--out", str(allows_everything)]) == 2
    assert "is the input shield" in capsys.readouterr().err
