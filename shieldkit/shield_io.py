"""Self-describing shield files: saving and loading every kind of shield.

The ``Shield`` protocol and ``ShieldMeta`` they implement live in ``shieldkit.shield_meta``.
A learned shield file is a safetensors file: the weights of a LearnedShield, plus its
ShieldMeta as JSON in the header's ``__metadata__`` (key ``shieldkit``). Loading parses the
header and the raw tensors and never unpickles anything. A table shield is a JSON file
(format ``shieldkit.table/1``, see docs/design.md) read by ``shieldkit.table``.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.exception_table import EXCEPTION_DTYPES, ExceptionShield, split_exception_tensors
from shieldkit.exception_table import METADATA_KEY as EXCEPTIONS_KEY
from shieldkit.fileio import atomic_write_bytes
from shieldkit.run_dir import SHIELD_FILENAME
from shieldkit.shield_meta import (
    TABLE_FORMAT,
    Shield,
    ShieldMeta,
    fit_problems,
)
from shieldkit.untrusted import (
    MAX_HEADER_BYTES,
    MAX_TABLE_BYTES,
    MAX_WEIGHTS_BYTES,
    parse_json,
    read_bytes,
    small_int,
)

__all__ = [
    "assign_weights",
    "check_compatible",
    "check_dtypes",
    "load_shield",
    "load_weights",
    "locate_file",
    "read_file",
    "read_safetensors_header",
    "save_shield",
]

if TYPE_CHECKING:
    import torch

    from shieldkit.shield import LearnedShield

_METADATA_KEY = "shieldkit"

NETWORK_DTYPE = "F32"
"""The safetensors dtype of every network weight (shields and policies are float32)."""


def save_shield(shield: LearnedShield | ExceptionShield, path: str | os.PathLike[str]) -> Path:
    """Write ``shield`` as safetensors weights plus JSON metadata, atomically; returns the path.

    A repaired shield (``ExceptionShield`` over a LearnedShield) is written as its networks
    plus its exception table in the same file. The file is written to a temporary file in the
    same directory and moved into place (``shieldkit.fileio``), so a reader never sees a
    half-written shield.
    """
    import torch
    from safetensors.torch import save

    target = Path(path)
    network = shield.base if isinstance(shield, ExceptionShield) else shield
    tensors = {
        name: t.detach().to("cpu", copy=True).contiguous()
        for name, t in network.state_dict().items()
    }
    metadata = {_METADATA_KEY: shield.meta.to_json()}
    if isinstance(shield, ExceptionShield):
        tensors.update({k: torch.from_numpy(v) for k, v in shield.tensors().items()})
        metadata[EXCEPTIONS_KEY] = shield.metadata()
    data = save(tensors, metadata=metadata)
    try:
        return atomic_write_bytes(target, data)
    except OSError as exc:
        raise ShieldFileError(f"cannot write shield file {target}: {exc.strerror}") from None


def locate_file(path: str | os.PathLike[str], filename: str, what: str) -> Path:
    """The ``what`` file at ``path``, or ``filename`` inside ``path`` when it is a run
    directory; ShieldFileError with one clear line when it is missing."""
    p = Path(path)
    if p.is_dir():
        p = p / filename
        if not p.is_file():
            raise ShieldFileError(f"run directory {path} has no {filename}")
    if not p.is_file():
        raise ShieldFileError(f"{what} file not found: {p}")
    return p


def read_file(path: str | os.PathLike[str], filename: str, what: str) -> tuple[Path, bytes]:
    """The bytes of ``locate_file(path, filename, what)`` (at most ``MAX_WEIGHTS_BYTES``);
    ShieldFileError with one clear line when it is missing, too large or unreadable."""
    p = locate_file(path, filename, what)
    return p, read_bytes(p, what, MAX_WEIGHTS_BYTES)


def load_shield(path: str | os.PathLike[str]) -> Shield:
    """Rebuild a shield from a file, without any other input and without unpickling.

    ``path``: a learned shield (safetensors), a table shield (JSON, ``shieldkit.table/1``), a
    local-view shield (``shieldkit.local-shield/1`` safetensors or ``shieldkit.local-table/1``
    JSON, ``shieldkit.local_shield``), or a run directory holding ``shield.safetensors``. Raises ShieldFileError with one clear line
    for a missing, truncated, corrupted or foreign file, or weights that do not fit the metadata.
    """
    p = locate_file(path, SHIELD_FILENAME, "shield")
    # The kind decides the size limit, so it is told from the first bytes and the size.
    head = read_bytes(p, "shield", MAX_WEIGHTS_BYTES, prefix=_HEAD_BYTES)
    if not _looks_like_safetensors(head, p.stat().st_size) and head.lstrip()[:1] == b"{":
        return _load_json_shield(p, read_bytes(p, "table shield", MAX_TABLE_BYTES))
    return _load_learned_shield(p, read_bytes(p, "shield", MAX_WEIGHTS_BYTES))


_HEAD_BYTES = 4096
"""Bytes of a shield file read to tell a safetensors file from a JSON table."""


def _looks_like_safetensors(head: bytes, size: int) -> bool:
    """An 8-byte little-endian header size that fits the file of ``size`` bytes, then a JSON
    object (``head``: the file's first bytes)."""
    if len(head) < 9:
        return False
    (header,) = struct.unpack("<Q", head[:8])
    return 8 + header <= size and head[8:9] == b"{"


def _load_json_shield(path: Path, data: bytes) -> Shield:
    raw = parse_json(data, str(path), "shield file")
    fmt = raw.get("format") if isinstance(raw, dict) else None
    from shieldkit.local_shield import LOCAL_TABLE_FORMAT, local_table_from_dict

    if fmt == LOCAL_TABLE_FORMAT:
        return local_table_from_dict(raw, str(path))
    if fmt != TABLE_FORMAT:
        raise ShieldFileError(
            f"{path}: not a shield file (JSON format {fmt!r}, expected {TABLE_FORMAT!r})"
        )
    from shieldkit.table import load_table_shield

    shield: Shield = load_table_shield(path)
    return shield


def read_safetensors_header(path: Path, data: bytes, what: str = "shield") -> dict[str, Any]:
    """The JSON header of the safetensors bytes ``data`` read from ``path``, after checking
    that the tensors it lists fill the file exactly; ShieldFileError (naming ``what`` kind of
    file was expected) for a file that is too short, truncated, has trailing bytes or a
    corrupted header."""
    if len(data) < 8:
        raise ShieldFileError(f"{path}: not a {what} file (too short for safetensors)")
    (size,) = struct.unpack("<Q", data[:8])
    if size > MAX_HEADER_BYTES or 8 + size > len(data):
        raise ShieldFileError(f"{path}: not a {what} file (truncated or not safetensors)")
    corrupted = f"{path}: not a {what} file (corrupted safetensors header)"
    header = parse_json(data[8 : 8 + size], str(path), f"{what} file", part="safetensors header")
    if not isinstance(header, dict):
        raise ShieldFileError(corrupted)
    metadata = header.get("__metadata__", {})
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise ShieldFileError(f"{path}: not a {what} file (safetensors metadata must map to text)")
    entries = {k: v for k, v in header.items() if k != "__metadata__"}
    for entry in entries.values():
        if (
            not isinstance(entry, dict)
            or not isinstance(entry.get("dtype"), str)
            or not isinstance(entry.get("shape"), list)
            or not all(small_int(n, 2**62) and n >= 0 for n in entry["shape"])
            or not isinstance(entry.get("data_offsets"), list)
            or len(entry["data_offsets"]) != 2
            or not all(small_int(n, 2**62) and n >= 0 for n in entry["data_offsets"])
        ):
            raise ShieldFileError(corrupted)
    end = max((int(v["data_offsets"][1]) for v in entries.values()), default=0)
    if 8 + size + end != len(data):
        state = "truncated" if 8 + size + end > len(data) else "has trailing bytes"
        raise ShieldFileError(f"{path}: corrupted {what} file ({state})")
    return header


def check_dtypes(
    header: dict[str, Any], path: Path, what: str, special: dict[str, str] | None = None
) -> None:
    """ShieldFileError unless every tensor of ``header`` has the safetensors dtype the network
    expects: ``NETWORK_DTYPE`` (float32), or ``special[name]`` for the tensors named there."""
    expected = special or {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        want = expected.get(name, NETWORK_DTYPE)
        if entry["dtype"] != want:
            raise ShieldFileError(
                f"{path}: {what} tensor {name} is {entry['dtype']}; it must be {want}"
            )


def _load_learned_shield(path: Path, data: bytes) -> Shield:
    import torch

    from shieldkit.shield import LearnedShield, config_from_meta

    header = read_safetensors_header(path, data)
    metadata = header.get("__metadata__")
    from shieldkit.local_shield import METADATA_KEY as LOCAL_KEY
    from shieldkit.local_shield import learned_local_from_header

    if isinstance(metadata, dict) and LOCAL_KEY in metadata:
        local = learned_local_from_header(path, header)
        check_dtypes(header, path, "local shield")
        assign_weights(local.net, load_weights(data, path, "shield"), path)
        local.device = torch.device("cpu")
        return local
    if not isinstance(metadata, dict) or _METADATA_KEY not in metadata:
        raise ShieldFileError(f"{path}: a safetensors file without shieldkit metadata")
    check_dtypes(header, path, "shield", EXCEPTION_DTYPES)
    meta = ShieldMeta.from_json(metadata[_METADATA_KEY], source=str(path))
    tensors, table = split_exception_tensors(
        load_weights(data, path, "shield"), metadata, str(path)
    )
    try:
        # Built on the meta device: no random initialisation that the file would overwrite.
        with torch.device("meta"):
            shield = LearnedShield(meta, config_from_meta(meta))
    except ShieldkitError as exc:
        raise ShieldFileError(f"{path}: {exc}") from None
    assign_weights(shield, tensors, path)
    if table is None:
        return shield
    from shieldkit.envs.gridworld import Layout, load_layout

    try:
        layout = (
            Layout.parse(meta.layout_text, meta.layout or "<recorded>")
            if meta.layout_text
            else load_layout(meta.layout or "")
        )
        return ExceptionShield(shield, layout, *table)
    except (ValueError, ShieldkitError) as exc:
        raise ShieldFileError(f"{path}: exception table: {exc}") from None


def load_weights(data: bytes, path: Path, what: str) -> dict[str, torch.Tensor]:
    """The tensors of the safetensors bytes ``data`` (read from ``path``, a ``what`` file);
    ShieldFileError when they cannot be decoded."""
    from safetensors.torch import load

    try:
        return load(data)
    except Exception as exc:  # safetensors raises its own (Rust) error types.
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ShieldFileError(f"{path}: corrupted {what} weights ({reason})") from None


def assign_weights(module: torch.nn.Module, tensors: dict[str, torch.Tensor], path: Path) -> None:
    """Load ``tensors`` (read from ``path``) into ``module``, built on the meta device from the
    file's metadata, and put it in eval mode; ShieldFileError unless they are exactly its
    parameters, by name and shape, float32 and finite."""
    import torch

    expected = {name: tuple(t.shape) for name, t in module.state_dict().items()}
    found = {name: tuple(t.shape) for name, t in tensors.items()}
    if expected.keys() != found.keys():
        missing = sorted(expected.keys() - found.keys())
        extra = sorted(found.keys() - expected.keys())
        raise ShieldFileError(
            f"{path}: weights do not match the metadata (missing {missing}, unexpected {extra})"
        )
    for name, shape in expected.items():
        tensor = tensors[name]
        if found[name] != shape:
            raise ShieldFileError(
                f"{path}: weights do not match the metadata ({name} has shape "
                f"{list(found[name])}, expected {list(shape)})"
            )
        if tensor.dtype != torch.float32:
            dtype = str(tensor.dtype).removeprefix("torch.")
            raise ShieldFileError(f"{path}: weight {name} is {dtype}; weights must be float32")
        # numpy's isfinite is ~300x faster than torch's on the CPU for these sizes.
        if not np.isfinite(tensor.detach().float().numpy()).all():
            raise ShieldFileError(f"{path}: weight {name} has non-finite values")
    module.load_state_dict(tensors, assign=True)
    module.eval()


def check_compatible(
    shield: Shield,
    env_id: str,
    obs_dim: int,
    agents: int,
    *,
    num_actions: int | None = None,
) -> None:
    """Raise ShieldFileError unless ``shield`` was made for this environment's observations."""
    problems = fit_problems(
        shield.meta, env_id=env_id, agents=agents, obs_dim=obs_dim, num_actions=num_actions
    )
    if problems:
        raise ShieldFileError(
            f"shield does not fit this environment: it is for {'; '.join(problems)}"
        )
