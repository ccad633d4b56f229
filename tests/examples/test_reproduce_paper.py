"""``examples/reproduce_paper.sh`` runs from any directory and writes under the ignored runs/."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "examples" / "reproduce_paper.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def run_script(cwd: Path, tmp_path: Path, **env: str) -> list[str]:
    """The script's output with a stand-in shieldkit that prints its directory and arguments."""
    stub = tmp_path / "shieldkit"
    stub.write_text('#!/usr/bin/env bash\npwd\necho "$@"\n')
    stub.chmod(0o755)
    result = subprocess.run(
        ["bash", str(SCRIPT)], cwd=cwd, capture_output=True, text=True, check=True,
        env={**os.environ, "SHIELDKIT": str(stub), **env},
    )  # fmt: skip
    return result.stdout.splitlines()


@pytest.mark.parametrize("where", ["root", "elsewhere"])
def test_the_script_runs_the_paper_grid_into_runs_paper_from_the_repository_root(
    where: str, tmp_path: Path
) -> None:
    cwd = ROOT if where == "root" else tmp_path
    directory, args = run_script(cwd, tmp_path)
    assert Path(directory) == ROOT
    assert args == "experiment paper --trials 10 --preset paper --backend local --out runs/paper"


def test_the_scripts_settings_come_from_the_environment(tmp_path: Path) -> None:
    _, args = run_script(
        ROOT, tmp_path, TRIALS="3", PRESET="quick", STEPS="500000", OUT="runs/paper_v6"
    )
    assert args == (
        "experiment paper --trials 3 --preset quick --backend local --out runs/paper_v6 "
        "--steps 500000"
    )


def test_without_a_shieldkit_command_the_script_says_so_and_exits_2(tmp_path: Path) -> None:
    result = subprocess.run(
        ["bash", str(SCRIPT)], cwd=ROOT, capture_output=True, text=True,
        env={**os.environ, "SHIELDKIT": str(tmp_path / "missing")},
    )  # fmt: skip
    assert result.returncode == 2
    assert (
        result.stderr.strip()
        == "reproduce_paper.sh: no shieldkit command found; run 'make setup' first"
    )
