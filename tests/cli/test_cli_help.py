"""The CLI explains itself: ``--version``, defaults in ``--help``, plain text at the top."""

from __future__ import annotations

import pytest

import shieldkit
from shieldkit.cli import build_parser, main


def help_text(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


def test_version_prints_the_package_version_and_exits_0(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"shieldkit {shieldkit.__version__}\n"


def test_the_top_level_help_is_plain_text_with_the_exit_codes(
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = " ".join(help_text(capsys).split())
    assert "``" not in out and "DESIGN.md" not in out
    assert "0 success" in out and "1 a verification found a violation" in out
    assert "2 bad input" in out and "docs/design.md" in out


def test_train_help_shows_that_the_preset_defaults_to_quick(
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = " ".join(help_text(capsys, "train").split())
    assert "(default: quick)" in out and "(default: shielded)" in out
    assert "total environment steps (default: the preset's)" in out


def test_experiment_help_shows_the_default_quick_preset_and_10_trials(
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = " ".join(help_text(capsys, "experiment").split())
    assert "(default: quick)" in out and "(default: 10)" in out
    assert "--preset paper for the paper's sizes" in out


@pytest.mark.parametrize(
    "command", ["train", "verify", "repair", "prove", "report", "experiment", "demo"]
)
def test_every_option_with_a_default_says_it_in_its_help(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for action in sub.choices[command]._actions:  # type: ignore[union-attr]
        if not action.option_strings or action.dest == "help":
            continue
        assert action.help, f"{command} {action.option_strings[0]} has no help"
        default = action.default
        if default is None or default is False or default == []:
            continue
        out = " ".join(help_text(capsys, command).split())
        assert f"(default: {default})" in out, f"{command} {action.option_strings[0]}"
