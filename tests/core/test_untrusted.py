"""``shieldkit.untrusted``, the one reader of files a user hands in, and ``guarded``'s rule
for what escapes a command."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit import untrusted
from shieldkit.envs.gridworld import Layout, load_layout
from shieldkit.envs.overcooked_layout import load_overcooked_layout
from shieldkit.errors import ShieldFileError
from shieldkit.untrusted import (
    MAX_JSON_BYTES,
    MAX_JSON_DEPTH,
    MAX_LAYOUT_BYTES,
    MAX_LAYOUT_CELLS,
    MAX_TABLE_BYTES,
    MAX_TABLE_STATES,
    check_grid,
    json_depth,
    parse_json,
    read_bytes,
    read_json,
    read_text,
    resolve_path,
    small_int,
)

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.text(alphabet='[]{}"\\ab,:'),
    lambda children: (
        st.lists(children, max_size=3)
        | st.dictionaries(st.text(alphabet='[]{}"\\x', max_size=3), children, max_size=3)
    ),
    max_leaves=20,
)
"""JSON values whose strings are full of brackets, quotes and backslashes."""


def nesting(value: Any) -> int:
    """The nesting depth of a parsed JSON value (the reference for ``json_depth``)."""
    if isinstance(value, list):
        return 1 + max(map(nesting, value), default=0)
    if isinstance(value, dict):
        return 1 + max(map(nesting, value.values()), default=0)
    return 0


@given(JSON_VALUES, st.booleans())
def test_json_depth_counts_the_nesting_and_ignores_brackets_inside_strings(
    value: Any, indent: bool
) -> None:
    text = json.dumps(value, indent=1 if indent else None, ensure_ascii=False)
    assert json_depth(text.encode()) == nesting(value)


def test_json_nested_a_million_deep_is_refused_in_well_under_a_second() -> None:
    t0 = time.perf_counter()
    with pytest.raises(ShieldFileError, match=r"^x: not a table \(JSON nested 1,000,000 levels"):
        parse_json(b"[" * 10**6 + b"]" * 10**6, "x", "table")
    assert time.perf_counter() - t0 < 1


def test_json_nested_to_the_limit_is_read() -> None:
    text = "[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH
    assert nesting(parse_json(text, "x", "table")) == MAX_JSON_DEPTH
    with pytest.raises(ShieldFileError, match="nested 65 levels"):
        parse_json("[" + text + "]", "x", "table")


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinity_are_refused_unless_the_file_may_hold_them(literal: str) -> None:
    with pytest.raises(ShieldFileError, match=f"{literal} is not JSON"):
        parse_json(f'{{"margin": {literal}}}', "c.json", "certificate")
    value = parse_json(f'{{"margin": {literal}}}', "c.json", "run config", allow_nonfinite=True)
    assert value["margin"] != 0.0


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b'{"a": ' + b"7" * 5000 + b"}", "Exceeds the limit"),
        (b'{"a": "\xff"}', "not UTF-8"),
        (b'{"a": 1', "invalid JSON"),
        (b"", "invalid JSON"),
    ],
)
def test_every_malformed_json_text_is_one_line_naming_the_file(data: bytes, reason: str) -> None:
    with pytest.raises(ShieldFileError, match=f"^f.json: not a certificate .*{reason}") as info:
        parse_json(data, "f.json", "certificate")
    assert "\n" not in str(info.value)


def test_the_part_of_a_file_is_named_in_the_line() -> None:
    with pytest.raises(ShieldFileError, match=r"^s: not a shield file \(metadata: invalid JSON"):
        parse_json("{", "s", "shield file", part="metadata")


def test_a_file_over_the_limit_is_refused_before_it_is_opened(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "big.json"
    with open(path, "wb") as fh:
        fh.truncate(MAX_JSON_BYTES + 1)  # sparse: nothing is written

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("the file was opened")

    monkeypatch.setattr(untrusted, "open", never, raising=False)
    with pytest.raises(ShieldFileError, match="too large for a certificate file") as info:
        read_json(path, "certificate")
    assert str(path) in str(info.value) and f"{MAX_JSON_BYTES + 1:,} bytes" in str(info.value)


def test_a_device_without_end_is_cut_at_the_limit() -> None:
    with pytest.raises(ShieldFileError, match="more than 1,000 bytes"):
        read_bytes("/dev/zero", "layout", 1000)


def test_a_file_is_read_with_no_larger_buffer_than_itself(tmp_path: Path) -> None:
    import tracemalloc

    path = tmp_path / "small.json"
    path.write_text('{"a": 1}')
    tracemalloc.start()
    try:
        assert read_json(path, "certificate", max_bytes=2**30) == {"a": 1}
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20


def test_the_prefix_of_a_file_is_its_first_bytes(tmp_path: Path) -> None:
    path = tmp_path / "f.bin"
    path.write_bytes(b"0123456789")
    assert read_bytes(path, "shield", 100, prefix=4) == b"0123"
    assert read_bytes(path, "shield", 100) == b"0123456789"


def test_a_missing_or_unreadable_file_is_one_line_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ShieldFileError, match=f"^layout file not found: {tmp_path / 'no'}$"):
        read_text(tmp_path / "no", "layout", 100)
    with pytest.raises(ShieldFileError, match=f"cannot read layout file {tmp_path}"):
        read_text(tmp_path, "layout", 100)  # a directory
    bad = tmp_path / "bad.txt"
    bad.write_bytes(b"#\xff#")
    with pytest.raises(ShieldFileError, match="not a layout file \\(not UTF-8 text\\)"):
        read_text(bad, "layout", 100)


def test_a_grid_over_the_cell_limit_is_refused_and_one_at_it_is_not() -> None:
    check_grid(1000, MAX_LAYOUT_CELLS // 1000, "m")
    with pytest.raises(ShieldFileError, match="1,001 x 1,000 grid has more than"):
        check_grid(1001, 1000, "m")


def test_a_layout_over_the_cell_limit_is_refused_before_its_array_is_built() -> None:
    row = "." * 1001 + "\n"
    with pytest.raises(ShieldFileError, match="layout big: a 1,000 x 1,001 grid"):
        Layout.parse("0" + row[1:] + row * 998 + "1" + row[1:], "big")


def test_layout_files_over_the_byte_limit_are_refused_for_both_domains(tmp_path: Path) -> None:
    path = tmp_path / "big.layout"
    with open(path, "wb") as fh:
        fh.truncate(MAX_LAYOUT_BYTES + 1)
    for load in (load_layout, load_overcooked_layout):
        with pytest.raises(ShieldFileError, match=f"{path}: too large for a layout file"):
            load(str(path))


def test_small_int_takes_only_ints_in_range() -> None:
    assert small_int(0) and small_int(2**31 - 1) and small_int(-(2**31) + 1)
    assert not small_int(2**31) and not small_int(10**20)
    assert not small_int(True) and not small_int(1.0) and not small_int("1")


def test_a_symlink_loop_resolves_to_an_os_error_naming_it(tmp_path: Path) -> None:
    loop = tmp_path / "loop"
    os.symlink(loop, loop)
    with pytest.raises(OSError, match="symbolic links") as info:
        resolve_path(loop)
    assert info.value.filename == str(loop)
    assert resolve_path(tmp_path / "plain") == (tmp_path / "plain").resolve()


def test_the_limits_hold_the_projects_largest_files_with_room_to_spare(tmp_path: Path) -> None:
    from shieldkit.table import TableShield

    isr = load_layout("isr")
    full = TableShield.from_function(isr, 3, lambda s: [[0], [0], [0]])
    size = len(json.dumps(full.to_json()))
    assert len(full.states) == 74_046 and MAX_TABLE_STATES > 3 * len(full.states)
    assert MAX_TABLE_BYTES > 5 * size
    config = (FIXTURES / "runs" / "ci-isr-shielded-config.json").stat().st_size
    assert MAX_JSON_BYTES > 1000 * config and MAX_LAYOUT_BYTES > 1000 * len(isr.text)
    # Deepest project file: a table's states[n].positions[i].
    assert json_depth(json.dumps(full.to_json()).encode()) * 10 < MAX_JSON_DEPTH


@pytest.mark.parametrize("text", ['["not", "a", "record"]', '{"name": "t", "bogus": 1}', "{"])
def test_a_trial_record_that_is_not_one_is_refused_naming_it(tmp_path: Path, text: str) -> None:
    from shieldkit.sweep.trials import read_trial

    path = tmp_path / "trial.json"
    path.write_text(text)
    with pytest.raises(ShieldFileError, match=f"^{path}: not a trial record"):
        read_trial(path)
