"""``verify --certificate``: every stated field is re-derived from a fresh verification and
compared; versions only add a note; a malformed certificate is bad input."""

from __future__ import annotations

import copy
import json
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from shieldkit.cli import main
from shieldkit.envs.gridworld import load_layout
from shieldkit.verify.permissive import most_permissive_table

SMALL = "#.#\n0.1\n...\n"
"""A 3x3 map with 42 states for K = 2: both methods verify it in about 0.1 s."""

UNCHECKED = ("created", "versions", "format")
"""Paths left out of the field-by-field test: ``created`` and ``versions`` are not compared
(versions give a note), and another ``format`` is not a certificate at all (exit 2, below)."""


def _certify(folder: Path) -> tuple[Path, Path]:
    """A certified table shield on SMALL in ``folder`` and its certificate (both methods)."""
    (folder / "small.txt").write_text(SMALL)
    table = most_permissive_table(load_layout(str(folder / "small.txt")), 2)
    shield = table.save(folder / "small.json")
    assert main(["verify", str(shield), "--method", "both"]) == 0
    return shield, folder / "small.certificate.json"


def _paths(value: Any, prefix: str = "") -> Iterator[str]:
    """Dotted paths of every leaf (``a.b``, lists as ``a[0]``)."""
    if isinstance(value, dict) and value:
        for key, item in value.items():
            yield from _paths(item, f"{prefix}.{key}" if prefix else key)
    elif isinstance(value, list) and value:
        for i, item in enumerate(value):
            yield from _paths(item, f"{prefix}[{i}]")
    else:
        yield prefix


def _certificate_paths() -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        _, cert = _certify(Path(tmp))
        paths = list(_paths(json.loads(cert.read_text())))
    return [p for p in paths if p.split(".")[0].split("[")[0] not in UNCHECKED]


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "changed_field" in metafunc.fixturenames:
        metafunc.parametrize("changed_field", _certificate_paths())


@pytest.fixture(scope="module")
def certified(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    shield, cert = _certify(tmp_path_factory.mktemp("certified"))
    return shield, json.loads(cert.read_text())


def _steps(path: str) -> list[str | int]:
    steps: list[str | int] = []
    for part in path.split("."):
        name, *indices = part.replace("]", "").split("[")
        steps.append(name)
        steps += [int(i) for i in indices]
    return steps


def _set(cert: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(cert)
    *parents, last = _steps(path)
    node: Any = out
    for step in parents:
        node = node[step]
    node[last] = value
    return out


def _get(cert: dict[str, Any], path: str) -> Any:
    node: Any = cert
    for step in _steps(path):
        node = node[step]
    return node


def _other(path: str, value: Any) -> Any:
    """Another value of the same JSON type (another method name for a method)."""
    if path.startswith("methods["):
        return "z3" if value == "exhaustive" else "exhaustive"
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value + 0.25
    if isinstance(value, str):
        return value + "-changed"
    if isinstance(value, dict):
        return {"added": 1}
    if isinstance(value, list):
        return [0]
    return 0


def recheck(
    cert: dict[str, Any], shield: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of ``verify SHIELD --certificate CERT``."""
    capsys.readouterr()
    path = tmp_path / "certificate.json"
    path.write_text(json.dumps(cert))
    code = main(["verify", str(shield), "--certificate", str(path)])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line(err: str) -> str:
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_the_certificate_as_written_re_checks(
    certified: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, cert = certified
    code, out, err = recheck(cert, shield, tmp_path, capsys)
    assert code == 0, err
    assert "re-checked" in out and "versions" not in out


def test_every_changed_field_is_exit_one_naming_that_field(
    changed_field: str,
    certified: tuple[Path, dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    shield, cert = certified
    field = changed_field
    changed = _set(cert, field, _other(field, _get(cert, field)))
    code, _, err = recheck(changed, shield, tmp_path, capsys)
    line = _one_line(err)
    # A changed list element that changes the list's length is named by the list's path.
    assert code == 1 and (f"{field}:" in line or f"{field.split('[')[0]}:" in line), line


@pytest.mark.parametrize(
    ("field", "value"),
    [("verdict", "NOT certified"), ("properties.liveness", False), ("agreement", None)],
)
def test_a_stated_outcome_the_re_check_does_not_give_is_exit_one(
    field: str,
    value: Any,
    certified: tuple[Path, dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    shield, cert = certified
    code, _, err = recheck(_set(cert, field, value), shield, tmp_path, capsys)
    assert code == 1 and _one_line(err).count(f"{field}:") == 1


def test_another_env_config_is_verified_as_stated_and_is_exit_one(
    certified: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, cert = certified
    code, out, err = recheck(
        _set(cert, "env_config.freeze_on_goal", False), shield, tmp_path, capsys
    )
    line = _one_line(err)
    assert code == 1 and "env_config.freeze_on_goal: the certificate says false" in line
    assert "the re-derivation gives true" in line and "verdict" in line
    # The shield was verified without goal freezing, as the certificate states.
    assert "(1) no allowed unsafe joint action:      VIOLATED" in out


def test_an_empty_env_config_is_exit_one(
    certified: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, cert = certified
    code, _, err = recheck(_set(cert, "env_config", {}), shield, tmp_path, capsys)
    assert code == 1 and "env_config.freeze_on_goal: the certificate lacks it" in _one_line(err)


def test_a_field_only_one_side_has_is_exit_one(
    certified: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, cert = certified
    extra = {**cert, "margin_error_bound": 0.0}
    code, _, err = recheck(extra, shield, tmp_path, capsys)
    assert code == 1 and "margin_error_bound: the certificate has it" in _one_line(err)
    lacking = {k: v for k, v in cert.items() if k != "margin"}
    code, _, err = recheck(lacking, shield, tmp_path, capsys)
    assert code == 1 and "margin: the certificate lacks it" in _one_line(err)


def test_a_margin_within_the_float_tolerance_re_checks(
    certified: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, cert = certified
    code, _, err = recheck(
        _set(cert, "margin", cert["margin"] * (1 + 1e-9)), shield, tmp_path, capsys
    )
    assert code == 0, err
    code, _, err = recheck(
        _set(cert, "margin", cert["margin"] * (1 + 1e-4)), shield, tmp_path, capsys
    )
    assert code == 1 and "margin:" in err


def test_other_versions_re_check_with_a_note(
    certified: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, cert = certified
    older = _set(cert, "versions.torch", "0.0.1")
    del older["versions"]["numpy"]
    code, out, err = recheck(older, shield, tmp_path, capsys)
    assert code == 0, err
    notes = [line for line in out.splitlines() if line.startswith("versions")]
    assert len(notes) == 1 and "torch" in notes[0] and "0.0.1" in notes[0]
    assert "numpy" in notes[0]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("methods", [["z3"]]),
        ("methods", "both"),
        ("env_config", ["freeze_on_goal"]),
        ("properties", False),
        ("threshold", "0.5"),
        ("agents", True),
        ("shield", ["small.json"]),
        ("versions", "any"),
        ("conservativeness.count", "110"),
    ],
)
def test_a_malformed_field_is_exit_two_naming_the_file_and_the_field(
    field: str,
    value: Any,
    certified: tuple[Path, dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    shield, cert = certified
    code, _, err = recheck(_set(cert, field, value), shield, tmp_path, capsys)
    line = _one_line(err)
    assert code == 2 and line.startswith("shieldkit: error: ")
    assert str(tmp_path / "certificate.json") in line and field in line


def test_another_format_is_not_a_certificate(
    certified: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, cert = certified
    code, _, err = recheck(
        _set(cert, "format", "shieldkit.certificate/2"), shield, tmp_path, capsys
    )
    assert code == 2 and "not a certificate" in _one_line(err)
