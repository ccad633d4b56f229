"""``shieldkit.errors``: ``guarded`` turns what a command body raises into its exit code and one
stderr line (2 for bad input, an OS error or memory, 70 for a bug, the interrupt code for
Ctrl-C); the body's own code passes through."""

from __future__ import annotations

import errno

import pytest

from shieldkit.contract import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED
from shieldkit.errors import NonFiniteError, ShieldFileError, ShieldkitError, guarded


def raising(exc: BaseException) -> int:
    raise exc


def test_guarded_gives_exit_2_and_one_line_for_bad_input_and_memory(
    capsys: pytest.CaptureFixture[str],
) -> None:
    def bad() -> int:
        raise ShieldFileError("f.json: not a certificate (invalid JSON)")

    def huge() -> int:
        raise MemoryError("Unable to allocate 11.1 PiB")

    assert guarded(bad) == EXIT_BAD_INPUT
    assert capsys.readouterr().err == "shieldkit: error: f.json: not a certificate (invalid JSON)\n"
    assert guarded(huge) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "out of memory (Unable to allocate 11.1 PiB)" in err


def test_guarded_reports_a_bug_as_an_internal_error_not_a_verdict_or_bad_input(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def bug() -> int:
        return {"a": 1}["b"]

    monkeypatch.delenv("SHIELDKIT_TRACEBACK", raising=False)
    assert guarded(bug) == EXIT_INTERNAL
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error" in err and "KeyError: 'b'" in err
    monkeypatch.setenv("SHIELDKIT_TRACEBACK", "1")
    assert guarded(bug) == EXIT_INTERNAL
    assert "Traceback (most recent call last)" in capsys.readouterr().err


@pytest.mark.parametrize("code", [0, 1, 2, 3])
def test_the_bodys_own_exit_code_passes_through_silently(
    code: int, capsys: pytest.CaptureFixture[str]
) -> None:
    assert guarded(lambda: code) == code
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    ("exc", "line"),
    [
        (OSError(errno.ENOSPC, "No space left on device", "/out/metrics.csv"),
         "No space left on device: /out/metrics.csv"),
        (OSError(errno.EACCES, "Permission denied"), "Permission denied"),
        (IsADirectoryError(errno.EISDIR, "a directory, not a file", "/tmp"), "a directory, not a file: /tmp"),
        (ShieldkitError("first line\nsecond line"), "first line"),
        (ValueError(""), ""),
        (NonFiniteError("shield loss is nan at step 400"), "shield loss is nan at step 400"),
    ],
)  # fmt: skip
def test_bad_input_an_os_error_and_a_non_finite_value_are_exit_2_in_one_line(
    exc: BaseException, line: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert guarded(lambda: raising(exc)) == EXIT_BAD_INPUT
    assert capsys.readouterr().err == f"shieldkit: error: {line}\n"


def test_ctrl_c_is_the_interrupt_code() -> None:
    assert guarded(lambda: raising(KeyboardInterrupt())) == EXIT_INTERRUPTED


def test_a_bug_without_a_message_is_still_one_line_naming_the_exception(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("SHIELDKIT_TRACEBACK", raising=False)
    assert guarded(lambda: raising(RecursionError())) == EXIT_INTERNAL
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.rstrip().endswith("RecursionError:")


def test_a_file_error_is_bad_input_of_the_same_kind() -> None:
    assert issubclass(ShieldFileError, ShieldkitError) and issubclass(ShieldkitError, ValueError)
    assert not issubclass(NonFiniteError, ValueError)
