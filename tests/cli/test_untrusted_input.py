"""Fuzzing every file the CLI reads: a mutated input gives exit 2 with one line naming the file,
or the verdict of the unmutated file, never a traceback, never exit 1 or 70 for bad input.

Each kind of file (a certificate, a table shield, a learned shield's safetensors header and
metadata, a run's config.json, a layout file, a work directory's manifest) starts from a valid
file and is mutated the ways a careless or hostile writer would: values replaced by deep
nesting, wrong types, huge numbers, NaN/Infinity literals or other dtypes and dimensions,
and bytes truncated, flipped or inserted. The CLI runs in-process (``shieldkit.cli.main``).
``SHIELDKIT_FUZZ_EXAMPLES`` (default 50) sets the examples per kind; the hypothesis deadline
bounds each example's time.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import struct
import tempfile
import time
import tracemalloc
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shieldkit.cli import main
from shieldkit.envs.gridworld import Layout, load_layout
from shieldkit.shield_io import save_shield
from shieldkit.untrusted import MAX_LAYOUT_CELLS, MAX_TABLE_BYTES
from shieldkit.verify.permissive import most_permissive_table
from tests.helpers import isr_learned_shield

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"

FUZZ = settings(
    settings.default,
    max_examples=int(os.environ.get("SHIELDKIT_FUZZ_EXAMPLES", "50")),
    deadline=timedelta(seconds=2),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
"""Examples per kind of file, and the time each may take."""

SMALL_LAYOUT = "#######\n#0....#\n#.##..#\n#....1#\n#######\n"
"""A 5x7 map with two goals, for the layout fuzz (its table verifies in milliseconds)."""


# -- running the CLI ----------------------------------------------------------------------


@dataclass(frozen=True)
class Outcome:
    """What one in-process run of the CLI gave."""

    code: int
    """Its exit code."""
    err: str
    """Everything it wrote to stderr."""


def run_cli(argv: list[str]) -> Outcome:
    """``shieldkit.cli.main(argv)`` with stdout and stderr captured."""
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(argv)
    return Outcome(code, err.getvalue())


def assert_handled(outcome: Outcome, baseline: int, unchanged: bool, names: list[str]) -> None:
    """Exit 2 with one line naming one of ``names``, or a verdict (the baseline's when the
    mutation left the file's meaning ``unchanged``); never a traceback or an internal error."""
    assert "Traceback" not in outcome.err, outcome.err
    assert outcome.code in (0, 1, 2), outcome.err
    if outcome.code == 2:
        assert outcome.err.startswith("shieldkit: error: "), outcome.err
        assert outcome.err.count("\n") == 1, outcome.err
        assert any(name in outcome.err for name in names), outcome.err
    if unchanged:
        assert outcome.code == baseline, outcome.err


# -- mutations ----------------------------------------------------------------------------

_DEEP = "\x00deep:{}\x00"
_LONG_INT = "\x00long-int:{}\x00"

ODD_VALUES: tuple[Any, ...] = (
    10**20, -(10**20), 2**63, -1, 0, 1e308, -1e308, float("nan"), float("inf"),
    float("-inf"), True, None, "", "x", [], {}, [["z3"]], [[0, 0]], {"positions": []},
)  # fmt: skip
"""Values that a field of the wrong type, sign or size would hold."""

REPLACEMENT = st.one_of(
    st.sampled_from(ODD_VALUES),
    st.integers(min_value=65, max_value=200_000).map(_DEEP.format),
    st.integers(min_value=4_400, max_value=20_000).map(_LONG_INT.format),
    st.text(max_size=8),
    st.integers(),
    st.floats(),
)
"""What replaces a value: an odd value, deep nesting, a 4,400+ digit integer, anything."""


def _locations(value: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """The path of every value inside a parsed JSON document."""
    yield path
    if isinstance(value, dict):
        for key, child in value.items():
            yield from _locations(child, (*path, key))
    elif isinstance(value, list):
        for index, child in enumerate(value):
            yield from _locations(child, (*path, index))


def _replace(value: Any, path: tuple[Any, ...], new: Any) -> Any:
    if not path:
        return new
    out = dict(value) if isinstance(value, dict) else list(value)
    out[path[0]] = _replace(value[path[0]], path[1:], new)
    return out


def dump(value: Any) -> bytes:
    """JSON text of ``value`` with the deep-nesting and long-integer markers expanded."""
    text = json.dumps(value)
    for marker, expand in (
        (_DEEP, lambda n: "[" * n + "]" * n),
        (_LONG_INT, lambda n: "7" * n),
    ):
        prefix = json.dumps(marker.split("{}")[0])[:-1]
        while prefix in text:
            start = text.index(prefix)
            end = text.index('"', start + 1)
            n = int(text[start + len(prefix) : end].removesuffix("\\u0000"))
            text = text[:start] + expand(n) + text[end + 1 :]
    return text.encode()


@st.composite
def mutated_json(draw: st.DrawFn, value: Any) -> Any:
    """``value`` with one to three of its values replaced (``REPLACEMENT``) or wrapped in a
    list, or with a key dropped."""
    for _ in range(draw(st.integers(min_value=1, max_value=3))):
        path = draw(st.sampled_from(list(_locations(value))))
        inner = value
        for key in path:
            inner = inner[key]
        choice = draw(st.sampled_from(("replace", "wrap", "drop")))
        if choice == "drop" and path:
            parent = value
            for key in path[:-1]:
                parent = parent[key]
            trimmed = dict(parent) if isinstance(parent, dict) else list(parent)
            del trimmed[path[-1]]
            value = _replace(value, path[:-1], trimmed)
        elif choice == "wrap":
            value = _replace(value, path, [inner])
        else:
            value = _replace(value, path, draw(REPLACEMENT))
    return value


@st.composite
def mutated_bytes(draw: st.DrawFn, data: bytes) -> bytes:
    """``data`` truncated at a random byte, or with bytes flipped or inserted."""
    kind = draw(st.sampled_from(("truncate", "flip", "insert")))
    if kind == "truncate":
        return data[: draw(st.integers(min_value=0, max_value=len(data) - 1))]
    out = bytearray(data)
    for _ in range(draw(st.integers(min_value=1, max_value=4))):
        at = draw(st.integers(min_value=0, max_value=len(out) - 1))
        if kind == "flip":
            out[at] ^= draw(st.integers(min_value=1, max_value=255))
        else:
            out[at:at] = draw(st.binary(min_size=1, max_size=8))
    return bytes(out)


def same_json(a: bytes, b: bytes) -> bool:
    """Whether two byte strings hold the same JSON value (False when either is not JSON)."""
    try:
        return bool(json.loads(a) == json.loads(b))
    except (ValueError, RecursionError):
        return False


def json_file_mutations(original: bytes) -> st.SearchStrategy[bytes]:
    """Structural mutations of a JSON file's value, or byte mutations of its text."""
    return st.one_of(mutated_json(json.loads(original)).map(dump), mutated_bytes(original))


# -- the valid files ----------------------------------------------------------------------


@dataclass(frozen=True)
class Inputs:
    """One valid file of each kind, and the verdict of each."""

    root: Path
    """Where they are."""
    table: Path
    """A certified table shield of ISR, K = 2 (verdict 0)."""
    certificate: Path
    """Its certificate."""
    shield: Path
    """A small random learned shield of ISR, K = 2."""
    shield_verdict: int
    """Its verdict (it allows collisions: 1)."""
    run: Path
    """A run directory: that shield and a config.json."""
    layout: Path
    """The ``SMALL_LAYOUT`` file."""
    layout_table: Path
    """The most permissive table of that layout, which names the file."""
    layout_verdict: int
    """Its verdict."""
    work: Path
    """The work directory of the table's streaming check (its manifest and chunks)."""


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Inputs:
    root = tmp_path_factory.mktemp("untrusted")
    table = most_permissive_table(load_layout("isr"), 2).save(root / "table.json")
    assert run_cli(["verify", str(table)]).code == 0
    run = root / "run"
    run.mkdir()
    shield = save_shield(isr_learned_shield((8, 8)), run / "shield.safetensors")
    shutil.copy(FIXTURES / "runs" / "ci-isr-shielded-config.json", run / "config.json")
    layout = root / "small.txt"
    layout.write_text(SMALL_LAYOUT)
    layout_table = most_permissive_table(load_layout(str(layout)), 2).save(root / "small.json")
    work = root / "work"
    assert run_cli(["verify", str(table), "--work-dir", str(work)]).code == 0
    return Inputs(
        root=root,
        table=table,
        certificate=root / "table.certificate.json",
        shield=shield,
        shield_verdict=run_cli(["verify", str(shield)]).code,
        run=run,
        layout=layout,
        layout_table=layout_table,
        layout_verdict=run_cli(["verify", str(layout_table)]).code,
        work=work,
    )


def test_the_valid_files_give_their_verdicts(inputs: Inputs) -> None:
    assert run_cli(["verify", str(inputs.run)]).code == inputs.shield_verdict == 1
    assert (
        run_cli(["verify", str(inputs.table), "--certificate", str(inputs.certificate)]).code == 0
    )
    assert inputs.layout_verdict in (0, 1)
    assert json.loads(inputs.layout_table.read_text())["layout"] == str(inputs.layout)


@contextlib.contextmanager
def scratch() -> Iterator[Path]:
    """A fresh folder for one example."""
    with tempfile.TemporaryDirectory(prefix="fuzz-") as name:
        yield Path(name)


def fuzz(
    inputs: Inputs,
    original: Path,
    strategy: Callable[[bytes], st.SearchStrategy[bytes]],
    command: Callable[[Path, Path], list[str]],
    baseline: Callable[[Inputs], int],
    same: Callable[[bytes, bytes], bool] = same_json,
    place: Callable[[Path, Path], Path] | None = None,
    names: Callable[[Path, Path], list[str]] = lambda where, target: [str(target)],
) -> None:
    """Write each mutation of ``original`` into a scratch folder (``place`` copies what the
    command needs around it and returns where the file goes), run ``command(scratch, file)``
    and check the outcome (an error line names one of ``names(scratch, file)``)."""
    data = original.read_bytes()

    @FUZZ
    @given(mutated=strategy(data))
    def check(mutated: bytes) -> None:
        with scratch() as where:
            target = place(where, original) if place else where / original.name
            target.write_bytes(mutated)
            outcome = run_cli(command(where, target))
            assert_handled(outcome, baseline(inputs), same(data, mutated), names(where, target))

    check()


# -- one test per kind of file ------------------------------------------------------------


def test_a_mutated_certificate_is_refused_or_rechecked(inputs: Inputs) -> None:
    fuzz(
        inputs,
        inputs.certificate,
        json_file_mutations,
        lambda _, cert: ["verify", str(inputs.table), "--certificate", str(cert)],
        lambda _: 0,
    )


def test_a_mutated_table_shield_is_refused_or_verified(inputs: Inputs) -> None:
    fuzz(inputs, inputs.table, json_file_mutations, lambda _, t: ["verify", str(t)], lambda _: 0)


def test_a_mutated_run_config_is_refused_or_ignored(inputs: Inputs) -> None:
    def place(where: Path, original: Path) -> Path:
        shutil.copy(inputs.shield, where / "shield.safetensors")
        return where / "config.json"

    fuzz(
        inputs,
        inputs.run / "config.json",
        json_file_mutations,
        lambda run, _: ["verify", str(run)],
        lambda i: i.shield_verdict,
        place=place,
        names=lambda run, _: [str(run)],  # the file, or the run it belongs to
    )


def test_a_mutated_work_directory_manifest_is_refused_or_reused(inputs: Inputs) -> None:
    def place(where: Path, original: Path) -> Path:
        shutil.copytree(inputs.work, where / "work")
        return where / "work" / "manifest.json"

    fuzz(
        inputs,
        inputs.work / "manifest.json",
        json_file_mutations,
        lambda where, _: ["verify", str(inputs.table), "--work-dir", str(where / "work")],
        lambda _: 0,
        place=place,
        names=lambda where, _: [str(where / "work")],  # the manifest, or its directory
    )


def _same_layout(a: bytes, b: bytes) -> bool:
    try:
        return Layout.parse(a.decode()).text == Layout.parse(b.decode()).text
    except ValueError:
        return False


@st.composite
def mutated_layouts(draw: st.DrawFn, data: bytes) -> bytes:
    """Byte mutations, or the map grown to huge dimensions (rows x columns over the limit)."""
    if draw(st.booleans()):
        return draw(mutated_bytes(data))
    side = draw(st.integers(min_value=1_001, max_value=2_000))
    row = b"." * side + b"\n"
    return b"0" + row[1:] + row * (side - 2) + b"1" + row[1:]


def test_a_mutated_layout_file_is_refused_or_verified(inputs: Inputs) -> None:
    def place(where: Path, original: Path) -> Path:
        return Path(str(inputs.layout))  # the table names this path; restored below

    layout_text = inputs.layout.read_bytes()
    try:
        fuzz(
            inputs,
            inputs.layout,
            mutated_layouts,
            lambda *_: ["verify", str(inputs.layout_table)],
            lambda i: i.layout_verdict,
            same=_same_layout,
            place=place,
            # The layout, or the table whose states it no longer holds.
            names=lambda *_: [str(inputs.layout), str(inputs.layout_table)],
        )
    finally:
        inputs.layout.write_bytes(layout_text)


# -- learned shield files: the safetensors header and the metadata --------------------------

DTYPES = ("F16", "BF16", "F64", "I64", "I32", "U8", "BOOL", "F8_E4M3", "Q4")


def _split(data: bytes) -> tuple[dict[str, Any], bytes]:
    (size,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + size]), data[8 + size :]


def _join(header: bytes, body: bytes) -> bytes:
    return struct.pack("<Q", len(header)) + header + body


@st.composite
def mutated_shield_files(draw: st.DrawFn, data: bytes) -> bytes:
    """A shield file whose weights are recast to another dtype, whose header or metadata is
    mutated (a tensor's dtype or shape, any value) and re-packed, or whose bytes are."""
    header, body = _split(data)
    tensors = sorted(k for k in header if k != "__metadata__")
    kind = draw(st.sampled_from(("recast", "dtype", "shape", "header", "metadata", "bytes")))
    if kind == "bytes":
        return draw(mutated_bytes(data))
    if kind == "recast":  # a consistent file whose weights are of another dtype
        from safetensors.torch import load, save

        dtype = draw(st.sampled_from((torch.float16, torch.bfloat16, torch.float64, torch.int64)))
        weights = load(data)
        recast = draw(st.lists(st.sampled_from(tensors), min_size=1, unique=True))
        weights.update({name: weights[name].to(dtype) for name in recast})
        return bytes(save(weights, metadata=header["__metadata__"]))
    if kind == "dtype":
        name = draw(st.sampled_from(tensors))
        header[name] = dict(header[name], dtype=draw(st.sampled_from(DTYPES)))
    elif kind == "shape":
        name = draw(st.sampled_from(tensors))
        dims = st.one_of(st.integers(min_value=0, max_value=64), st.sampled_from((2**31, 2**62)))
        shape = draw(st.lists(dims, max_size=4))
        header[name] = dict(header[name], shape=shape)
    elif kind == "metadata":
        meta = json.loads(header["__metadata__"]["shieldkit"])
        text = dump(draw(mutated_json(meta))).decode()
        header["__metadata__"] = dict(header["__metadata__"], shieldkit=text)
    else:
        return _join(dump(draw(mutated_json(header))), body)
    return _join(json.dumps(header).encode(), body)


def _same_shield(a: bytes, b: bytes) -> bool:
    try:
        (ha, ba), (hb, bb) = _split(a), _split(b)
    except (ValueError, struct.error, RecursionError):
        return False
    return bool(ha == hb and ba == bb)


def test_a_mutated_shield_file_is_refused_or_verified(inputs: Inputs) -> None:
    fuzz(
        inputs,
        inputs.shield,
        mutated_shield_files,
        lambda _, s: ["verify", str(s)],
        lambda i: i.shield_verdict,
        same=_same_shield,
    )


# -- the reviewer's cases, each one explicit ---------------------------------------------


def _one_line(outcome: Outcome, path: Path, words: str) -> None:
    assert outcome.code == 2, outcome.err
    assert outcome.err.count("\n") == 1 and str(path) in outcome.err, outcome.err
    assert words in outcome.err, outcome.err


def test_weights_of_another_float_dtype_are_refused_with_one_line(
    inputs: Inputs, tmp_path: Path
) -> None:
    from safetensors.torch import load, save

    data = inputs.shield.read_bytes()
    header, _ = _split(data)
    for dtype in (torch.float16, torch.float64):
        tensors = {k: v.to(dtype) for k, v in load(data).items()}
        path = tmp_path / f"{dtype}.safetensors"
        path.write_bytes(save(tensors, metadata=header["__metadata__"]))
        _one_line(run_cli(["verify", str(path)]), path, "must be F32")


def test_a_certificate_whose_methods_are_not_names_is_refused(
    inputs: Inputs, tmp_path: Path
) -> None:
    cert = json.loads(inputs.certificate.read_text())
    path = tmp_path / "cert.json"
    path.write_text(json.dumps(cert | {"methods": [["z3"]]}))
    outcome = run_cli(["verify", str(inputs.table), "--certificate", str(path)])
    _one_line(outcome, path, "methods")


def test_a_table_position_of_ten_to_the_twenty_is_off_the_grid(
    inputs: Inputs, tmp_path: Path
) -> None:
    table = json.loads(inputs.table.read_text())
    table["states"][0]["positions"][0][0] = 10**20
    path = tmp_path / "far.json"
    path.write_text(json.dumps(table))
    _one_line(run_cli(["verify", str(path)]), path, "off the 10x9 grid")


@pytest.mark.parametrize("where", ["certificate", "table", "header", "metadata", "config"])
def test_json_nested_a_hundred_thousand_deep_is_refused_with_one_line(
    inputs: Inputs, tmp_path: Path, where: str
) -> None:
    deep = "[" * 100_000 + "]" * 100_000
    if where in ("certificate", "table", "config"):
        source = {"certificate": inputs.certificate, "table": inputs.table}.get(
            where, inputs.run / "config.json"
        )
        value = json.loads(source.read_text())
        path = tmp_path / ("config.json" if where == "config" else source.name)
        path.write_text(json.dumps(value)[:-1] + f', "x": {deep}}}')
        if where == "config":
            shutil.copy(inputs.shield, tmp_path / "shield.safetensors")
            argv = ["verify", str(tmp_path)]
        elif where == "certificate":
            argv = ["verify", str(inputs.table), "--certificate", str(path)]
        else:
            argv = ["verify", str(path)]
    else:
        header, body = _split(inputs.shield.read_bytes())
        if where == "header":
            raw = json.dumps(header)[:-1] + f', "x": {deep}}}'
        else:
            meta = header["__metadata__"]["shieldkit"]
            header["__metadata__"]["shieldkit"] = meta[:-1] + f', "x": {deep}}}'
            raw = json.dumps(header)
        path = tmp_path / "deep.safetensors"
        path.write_bytes(_join(raw.encode(), body))
        argv = ["verify", str(path)]
    _one_line(run_cli(argv), path, "nested 100,001 levels deep")


def test_repair_onto_a_symlink_loop_is_one_line_naming_it(inputs: Inputs, tmp_path: Path) -> None:
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    _one_line(run_cli(["repair", str(inputs.table), "--out", str(loop)]), loop, "symbolic links")


def test_a_garbage_config_json_is_refused_by_train_naming_the_file(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text('{"agents": 2, "env": "gridworld"')
    (tmp_path / "metrics.csv").write_text("")  # a run killed before its first checkpoint
    outcome = run_cli(["train", "gridworld", "--preset", "ci", "--out", str(tmp_path)])
    _one_line(outcome, tmp_path / "config.json", "invalid JSON")


def test_a_changed_byte_that_breaks_a_certified_file_is_a_certificate_mismatch(
    inputs: Inputs, tmp_path: Path
) -> None:
    broken = tmp_path / "table.json"
    broken.write_bytes(b"[" + inputs.table.read_bytes()[1:])  # no longer JSON
    outcome = run_cli(["verify", str(broken), "--certificate", str(inputs.certificate)])
    assert outcome.code == 1 and "certificate does not match" in outcome.err, outcome.err
    assert run_cli(["verify", str(broken)]).code == 2


# -- cost: the readers refuse before they allocate ------------------------------------------


def _peak_while(argv: list[str]) -> tuple[Outcome, float, int]:
    """The outcome, the seconds and the peak of traced memory (bytes) of one CLI run."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        outcome = run_cli(argv)
        return outcome, time.perf_counter() - t0, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_table_of_a_million_states_is_refused_before_it_is_parsed(
    inputs: Inputs, tmp_path: Path
) -> None:
    entry = '{"positions": [[1, 1], [1, 2]], "allowed": [[0], [0]]}, '
    head = '{"format": "shieldkit.table/1", "env": "gridworld", "layout": "isr", "agents": 2, '
    path = tmp_path / "huge.json"
    path.write_text(head + '"default": "all", "states": [' + entry * 10**6 + "{}]}")
    assert path.stat().st_size > MAX_TABLE_BYTES
    outcome, seconds, peak = _peak_while(["verify", str(path)])
    _one_line(outcome, path, "too large")
    assert seconds < 2 and peak < 10 * 2**20, (seconds, peak)


@pytest.mark.parametrize("side", [5_000, 1_500])
def test_a_huge_layout_is_refused_before_an_array_is_built(
    inputs: Inputs, tmp_path: Path, side: int
) -> None:
    layout = tmp_path / "huge.txt"
    row = "." * side + "\n"
    layout.write_text("0" + row[1:] + row * (side - 2) + "1" + row[1:])
    assert side * side > MAX_LAYOUT_CELLS
    table = json.loads(inputs.layout_table.read_text()) | {"layout": str(layout), "states": []}
    path = tmp_path / "table.json"
    path.write_text(json.dumps(table))
    outcome, seconds, peak = _peak_while(["verify", str(path)])
    _one_line(outcome, layout, "too large" if side == 5_000 else "cells")
    assert seconds < 2 and peak < 4 * side * side + 2**20, (seconds, peak)
