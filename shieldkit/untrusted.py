"""The one boundary for untrusted input: every file that a command reads goes through here.

A certificate, a table shield, a shield or policy file (its safetensors header and JSON
metadata), a run's ``config.json``, a work directory's manifest and a layout file can come from
anyone. Before any of them reaches the parsers and numpy, this module bounds what reading it
may cost and turns every way it can be malformed into one ``ShieldFileError`` line that names
the file:

- the size on disk is checked with ``os.stat`` before reading, and at most ``max_bytes + 1``
  bytes are read (a file that grows, or a device such as ``/dev/zero``, cannot exceed it);
- JSON nesting is measured before parsing (``json_depth``, linear in C), so ``json.loads``
  never recurses past ``max_depth``;
- ``NaN`` and ``Infinity``, which are not JSON, are refused where a file has no use for them;
- a grid's rows x columns is checked before an array of that size is built (``check_grid``),
  and integers that will reach numpy are checked to be small (``small_int``).

The limits are module constants, each far above the largest legitimate file of its kind (the
numbers in each docstring). It needs only the standard library and numpy, so that
``shieldkit.envs`` (numpy, no torch) reads its layout files here too: this module and
``shieldkit.errors`` are the two leaves that every layer, ``envs`` included, may import.
"""

from __future__ import annotations

import errno
import json
import os
import re
import stat
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.errors import ShieldFileError

MiB = 1 << 20

MAX_JSON_BYTES = 16 * MiB
"""Certificates, run configs, work-directory manifests: the largest in the repository are a
certificate of 2.5 KB and a config.json of 2.6 KB (a certificate or manifest also holds the
layout text, at most ``MAX_LAYOUT_BYTES``)."""

MAX_TABLE_BYTES = 32 * MiB
"""Table shield files: every state of ISR with K = 3 listed (74,046 states) is 5.3 MB."""

MAX_TABLE_STATES = 262_144
"""States a table shield may list: twice the most that ``shieldkit repair`` writes
(``verify.streaming.KEEP_EVALUATION_UP_TO``), 3.5x every state of ISR with K = 3 (what
checking them costs: docs/measurements.md)."""

MAX_HEADER_BYTES = 16 * MiB
"""A safetensors header (the tensor index and the JSON metadata, layout text included): 2.1 KB
for a shield of the ``ci`` preset, under 10 KB for a paper-size Overcooked shield."""

MAX_WEIGHTS_BYTES = 4096 * MiB
"""Shield and policy files: a paper-size shield (1024-1024-256, K = 4) is about 30 MB."""

MAX_LAYOUT_BYTES = 4 * MiB
"""Layout files (gridworld text grids, Overcooked ``.layout`` literals): ISR is 100 bytes, the
largest Overcooked layout under 1 KB."""

MAX_LAYOUT_CELLS = 1_000_000
"""Rows x columns of a layout: ISR has 90 cells, the largest Overcooked layout under 200."""

MAX_JSON_DEPTH = 64
"""Nesting of arrays and objects: the files of the project nest at most 5 deep (a table's
``states[n].positions[i]``)."""

MAX_INT = 2**31 - 1
"""The largest integer (coordinate, dimension, count) that is passed on to numpy or torch."""

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def json_depth(data: bytes) -> int:
    """The deepest nesting of arrays and objects in the JSON text ``data``.

    Strings are blanked first (brackets inside them do not nest), then every byte except the
    four brackets is deleted, and numpy sums the rest: a 10 MB file takes milliseconds. Exact
    for valid JSON; for invalid JSON it is exact up to the first error, which is as far as a
    parser gets.
    """
    brackets = np.frombuffer(_STRING.sub(b"", data).translate(None, _NOT_BRACKETS), np.uint8)
    if not len(brackets):
        return 0
    steps = np.where((brackets == ord("[")) | (brackets == ord("{")), 1, -1).astype(np.int32)
    return int(np.cumsum(steps).max(initial=0))


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def parse_json(
    data: bytes | str,
    source: str,
    what: str,
    *,
    part: str | None = None,
    max_depth: int = MAX_JSON_DEPTH,
    allow_nonfinite: bool = False,
) -> Any:
    """The value of the JSON text ``data`` (from ``source``, which should hold a ``what``;
    ``part``: which part of it ``data`` is, such as a safetensors header).

    ShieldFileError ``"<source>: not a <what> ([<part>: ]<reason>)"`` when it is not UTF-8,
    nests deeper than ``max_depth``, is not valid JSON, or holds NaN/Infinity (unless
    ``allow_nonfinite``).
    """

    def refused(reason: str) -> ShieldFileError:
        where = f"{part}: " if part else ""
        return ShieldFileError(f"{source}: not a {what} ({where}{reason})")

    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data
    depth = json_depth(raw)
    if depth > max_depth:
        raise refused(f"JSON nested {depth:,} levels deep; the limit is {max_depth}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise refused("not UTF-8 text") from None
    hook = None if allow_nonfinite else _refuse_constant
    try:
        return json.loads(text, parse_constant=hook)
    except json.JSONDecodeError as exc:
        raise refused(f"invalid JSON: {exc}") from None
    except (ValueError, RecursionError, MemoryError) as exc:
        # ValueError: NaN/Infinity above, or an integer of more than 4,300 digits.
        raise refused(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None


def read_bytes(
    path: str | os.PathLike[str], what: str, max_bytes: int, prefix: int | None = None
) -> bytes:
    """The bytes of the ``what`` file at ``path``, at most ``max_bytes`` of them (``prefix``:
    only its first ``prefix`` bytes).

    ShieldFileError naming the file when it is missing, unreadable, or larger than
    ``max_bytes`` (checked on disk before reading, and again on what was read).
    """
    p = Path(path)
    try:
        info = os.stat(p)
    except FileNotFoundError:
        raise ShieldFileError(f"{what} file not found: {p}") from None
    except (OSError, ValueError) as exc:
        raise ShieldFileError(f"cannot read {what} file {p}: {_reason(exc)}") from None
    if stat.S_ISDIR(info.st_mode):
        raise ShieldFileError(f"cannot read {what} file {p}: it is a directory")
    regular = stat.S_ISREG(info.st_mode)
    size = info.st_size if regular else 0
    if size > max_bytes:
        raise ShieldFileError(_too_large(p, what, size, max_bytes))
    if prefix is not None:
        try:
            with open(p, "rb") as fh:
                return fh.read(prefix)
        except (OSError, ValueError) as exc:
            raise ShieldFileError(f"cannot read {what} file {p}: {_reason(exc)}") from None
    chunks: list[bytes] = []
    total = 0
    # Sized by the stat (a read of n bytes allocates n up front), then in 1 MiB steps for a
    # file that grew or a device that has no size; never more than max_bytes + 1.
    want = min(size, max_bytes) + 1
    try:
        with open(p, "rb") as fh:
            while total <= max_bytes:
                request = min(want, max_bytes + 1 - total)
                chunk = fh.read(request)
                chunks.append(chunk)
                total += len(chunk)
                if not chunk or (regular and len(chunk) < request):
                    break  # the end of a regular file
                want = MiB
    except (OSError, ValueError) as exc:
        raise ShieldFileError(f"cannot read {what} file {p}: {_reason(exc)}") from None
    if total > max_bytes:
        raise ShieldFileError(_too_large(p, what, total, max_bytes, more=True))
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def read_text(path: str | os.PathLike[str], what: str, max_bytes: int) -> str:
    """``read_bytes`` decoded as UTF-8 (ShieldFileError naming the file when it is not)."""
    data = read_bytes(path, what, max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ShieldFileError(f"{path}: not a {what} file (not UTF-8 text)") from None


def read_json(
    path: str | os.PathLike[str],
    what: str,
    *,
    max_bytes: int = MAX_JSON_BYTES,
    max_depth: int = MAX_JSON_DEPTH,
    allow_nonfinite: bool = False,
) -> Any:
    """The JSON value of the ``what`` file at ``path``: ``read_bytes``, then ``parse_json``."""
    data = read_bytes(path, what, max_bytes)
    return parse_json(data, str(path), what, max_depth=max_depth, allow_nonfinite=allow_nonfinite)


def check_grid(rows: int, cols: int, source: str) -> None:
    """ShieldFileError unless a ``rows`` x ``cols`` grid is at most ``MAX_LAYOUT_CELLS``."""
    if rows * cols > MAX_LAYOUT_CELLS:
        raise ShieldFileError(
            f"{source}: a {rows:,} x {cols:,} grid has more than the {MAX_LAYOUT_CELLS:,} "
            "cells a layout may have"
        )


def small_int(value: Any, limit: int = MAX_INT) -> bool:
    """Whether ``value`` is an ``int`` (not a bool) with ``-limit <= value <= limit``."""
    return isinstance(value, int) and not isinstance(value, bool) and -limit <= value <= limit


def _too_large(path: Path, what: str, size: int, limit: int, more: bool = False) -> str:
    amount = f"more than {limit:,}" if more else f"{size:,}"
    return f"{path}: too large for a {what} file ({amount} bytes; the limit is {limit:,})"


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def resolve_path(path: str | os.PathLike[str]) -> Path:
    """``Path(path).resolve()``; a symlink loop raises OSError (ELOOP) naming the path, as on
    Python 3.13, rather than the RuntimeError of earlier versions."""
    p = Path(path)
    try:
        return p.resolve()
    except RuntimeError:
        raise OSError(errno.ELOOP, os.strerror(errno.ELOOP), str(p)) from None
