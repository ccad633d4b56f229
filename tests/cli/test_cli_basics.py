"""The CLI contract: exit codes and one-line errors for usage mistakes and bad input."""

from __future__ import annotations

import subprocess
import sys

import pytest

from shieldkit.cli import main


def test_envs_lists_every_environment_layout_and_agent_count(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    for word in ("gridworld", "isr", "1-4", "overcooked", "cramped_room", "coordination_ring"):
        assert word in out


def test_an_unknown_subcommand_exits_2_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["frobnicate"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("shieldkit: error:") and err.count("\n") == 1


def test_an_unknown_layout_exits_2_naming_the_known_ones(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code = main(["train", "gridworld", "--layout", "atlantis", "--preset", "ci"])
    assert code == 2
    err = capsys.readouterr().err
    assert "known layouts are isr" in err and err.count("\n") == 1


def test_a_bad_layout_file_exits_2_naming_line_and_column(
    tmp_path: object, capsys: pytest.CaptureFixture[str]
) -> None:
    from pathlib import Path

    bad = Path(str(tmp_path)) / "bad.txt"
    bad.write_text("0..\n.x1\n")
    code = main(["train", "gridworld", "--layout", str(bad), "--preset", "ci"])
    assert code == 2
    assert "line 2, column 2" in capsys.readouterr().err


def test_too_many_agents_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["train", "gridworld", "--layout", "isr", "--agents", "9", "--preset", "ci"])
    assert code == 2
    assert "supports 1 to 4 agents, got 9" in capsys.readouterr().err


def test_the_installed_script_runs_without_a_traceback() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "shieldkit.cli", "train", "nowhere"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "gridworld, overcooked" in proc.stderr


def test_a_non_finite_value_from_any_command_is_one_line_and_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import shieldkit.envs
    from shieldkit.errors import NonFiniteError

    def boom() -> str:
        raise NonFiniteError("policy logits went NaN at env step 1200")

    monkeypatch.setattr(shieldkit.envs, "describe_envs", boom)
    assert main(["envs"]) == 2
    err = capsys.readouterr().err
    assert err == "shieldkit: error: policy logits went NaN at env step 1200\n"
