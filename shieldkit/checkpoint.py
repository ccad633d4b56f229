"""Atomic, pickle-free checkpoints of a training run.

A checkpoint is one ``torch.save`` file of nested dicts, lists, strings, numbers and tensors
only, so that ``torch.load(..., weights_only=True)`` reads it without running code. numpy
arrays are stored as tensors wrapped in ``{"__ndarray__": tensor}`` and come back as arrays.
Every file is written with ``shieldkit.fileio.atomic_write_bytes`` (temporary file, fsync,
rename, fsync of the directory): a run killed at any moment leaves the previous file or the new
one.

Integrity: beside the checkpoint, a small ``manifest.json`` (written last, atomically) records
the checkpoint's SHA-256 and the length and SHA-256 of each log (``metrics.csv``) up to the
checkpoint's row. ``check_manifest`` compares them on resume; a mismatch is a ShieldkitError
naming the file and what to do (never a silent repair).
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.fileio import atomic_write_bytes, atomic_write_text
from shieldkit.untrusted import read_json

CHECKPOINT_FORMAT = "shieldkit.checkpoint/1"
"""Format tag stored in every checkpoint."""

_ARRAY_KEY = "__ndarray__"
_GENERATOR_KEY = "__np_generator__"


def to_storable(obj: Any) -> Any:
    """``obj`` with numpy arrays, numpy scalars and numpy Generators made weights_only-safe."""
    if isinstance(obj, np.ndarray):
        return {_ARRAY_KEY: torch.from_numpy(np.array(obj, order="C", copy=True))}
    if isinstance(obj, np.random.Generator):
        return {_GENERATOR_KEY: obj.bit_generator.state}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {key: to_storable(value) for key, value in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_storable(value) for value in obj]
    return obj


def _generator_from_state(state: dict[str, Any]) -> np.random.Generator:
    bit_generator_cls = getattr(np.random, str(state["bit_generator"]))
    bit_generator = bit_generator_cls()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def from_storable(obj: Any) -> Any:
    """Inverse of ``to_storable``."""
    if isinstance(obj, dict):
        if set(obj) == {_ARRAY_KEY}:
            return obj[_ARRAY_KEY].numpy()
        if set(obj) == {_GENERATOR_KEY}:
            return _generator_from_state(obj[_GENERATOR_KEY])
        return {key: from_storable(value) for key, value in obj.items()}
    if isinstance(obj, list):
        return [from_storable(value) for value in obj]
    return obj


def checkpoint_bytes(payload: dict[str, Any]) -> bytes:
    """The bytes of a checkpoint file of ``payload`` (see ``to_storable``)."""
    buf = io.BytesIO()
    torch.save(to_storable({"format": CHECKPOINT_FORMAT, **payload}), buf)
    return buf.getvalue()


def save_checkpoint(path: Path, payload: dict[str, Any]) -> str:
    """Atomically write ``payload`` (see ``to_storable``) as a checkpoint file; returns the
    SHA-256 (hex) of the bytes written."""
    data = checkpoint_bytes(payload)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True``; ShieldkitError if it is not one."""
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a bad file.
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ShieldkitError(f"cannot read checkpoint {path}: {reason}") from None
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise ShieldkitError(f"{path} is not a shieldkit checkpoint")
    out: dict[str, Any] = from_storable(raw)
    return out


def capture_env_state(env: Any) -> dict[str, Any]:
    """Everything mutable of a numpy environment: its ``get_state()`` when it has one, else
    every numpy array, numpy Generator and plain scalar attribute (``vars(env)``)."""
    if hasattr(env, "get_state"):
        return {"get_state": env.get_state()}
    out: dict[str, Any] = {}
    for name, value in vars(env).items():
        if isinstance(value, (np.ndarray, np.random.Generator)):
            out[name] = value.copy() if isinstance(value, np.ndarray) else value
        elif isinstance(value, (bool, int, float, str)) or value is None:
            out[name] = value
    return out


def restore_env_state(env: Any, state: dict[str, Any]) -> None:
    """Put ``capture_env_state`` output back into ``env`` (a freshly built one of the same
    config: arrays are overwritten in place, so views between them stay views)."""
    if "get_state" in state:
        env.set_state(state["get_state"])
        return
    for name, value in state.items():
        current = getattr(env, name, None)
        if (
            isinstance(value, np.ndarray)
            and isinstance(current, np.ndarray)
            and current.shape == value.shape
            and current.dtype == value.dtype
        ):
            # In place: an environment's arrays may be views of one another (a flat buffer and
            # its reshaped rows); replacing one attribute would cut that link.
            np.copyto(current, value)
        else:
            setattr(env, name, value.copy() if isinstance(value, np.ndarray) else value)


MANIFEST_FILE = "manifest.json"
"""The run directory's integrity manifest (see the module docstring)."""
MANIFEST_FORMAT = "shieldkit.manifest/1"
"""Format tag of ``manifest.json``."""


def sha256_prefix(path: Path, length: int | None = None) -> str:
    """SHA-256 (hex) of the first ``length`` bytes of ``path`` (all of it when None)."""
    digest = hashlib.sha256()
    left = length
    with open(path, "rb") as fh:
        while left is None or left > 0:
            block = fh.read(1 << 20 if left is None else min(1 << 20, left))
            if not block:
                break
            digest.update(block)
            if left is not None:
                left -= len(block)
    return digest.hexdigest()


def log_record(path: Path, length: int) -> dict[str, Any]:
    """``{"bytes", "sha256"}`` of the first ``length`` bytes of the log ``path``."""
    return {"bytes": length, "sha256": sha256_prefix(path, length)}


def checkpoint_record(sha256: str, env_steps: int, logs: dict[str, Any]) -> dict[str, Any]:
    """The manifest's description of one checkpoint: its SHA-256, its step and its logs
    (``{file name: log_record}``)."""
    return {"sha256": sha256, "env_steps": env_steps, "logs": logs}


def write_manifest(
    run_dir: Path,
    current: dict[str, Any] | None,
    pending: dict[str, Any] | None = None,
    files: dict[str, str] | None = None,
) -> None:
    """Atomically write ``manifest.json``: the checkpoint record ``current``, and ``pending``,
    the record of a checkpoint about to replace it (written just before that rename, so a kill
    between the rename and the final manifest still resumes), and ``files``
    (``{name: SHA-256}`` of the policy and shield files written with the checkpoint)."""
    body = {
        "format": MANIFEST_FORMAT,
        "checkpoint": current,
        "pending": pending,
        "files": dict(files or {}),
    }
    atomic_write_text(run_dir / MANIFEST_FILE, json.dumps(body, indent=2, sort_keys=True) + "\n")


def read_manifest(run_dir: Path) -> dict[str, Any] | None:
    """The parsed ``manifest.json`` of ``run_dir``; None when there is none; ShieldkitError when
    it is not a manifest."""
    path = run_dir / MANIFEST_FILE
    if not path.is_file():
        return None
    try:
        data = read_json(path, "run manifest")
    except ShieldFileError as exc:
        raise ShieldkitError(
            f"{exc}; restore it from a backup, or train again into an empty --out"
        ) from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise ShieldkitError(f"{path} is not a shieldkit manifest")
    return data


def check_manifest(run_dir: Path, checkpoint: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Check ``checkpoint`` and the logs against ``manifest``; returns the matching checkpoint
    record. ShieldkitError (one line: which file, what to do) when the checkpoint's SHA-256 is
    neither the manifest's current nor its pending one, when a log is shorter than the length
    recorded, or when its bytes up to that length differ."""
    digest = sha256_prefix(checkpoint)
    records = [r for r in (manifest.get("checkpoint"), manifest.get("pending")) if r]
    record = next((r for r in records if r.get("sha256") == digest), None)
    if record is None:
        raise ShieldkitError(
            f"{checkpoint} does not match the SHA-256 recorded in {run_dir / MANIFEST_FILE} "
            "(the file is damaged); restore it from a backup, or train again into an empty --out"
        )
    check_logs(run_dir, record["logs"])
    return record


def check_logs(run_dir: Path, logs: dict[str, Any]) -> None:
    """Each log of ``logs`` (``{name: {"bytes", "sha256"?}}``) must be at least as long as
    recorded, with the recorded SHA-256 up to that length; ShieldkitError otherwise."""
    for name, rec in logs.items():
        path = run_dir / name
        want = int(rec["bytes"])
        size = path.stat().st_size if path.exists() else None
        if size is None or size < want:
            have = "missing" if size is None else f"{size} bytes"
            raise ShieldkitError(
                f"{path} is shorter than the checkpoint records ({have}, expected at least "
                f"{want} bytes); restore it from a backup, or train again into an empty --out"
            )
        if "sha256" in rec and sha256_prefix(path, want) != rec["sha256"]:
            raise ShieldkitError(
                f"{path} differs from the checkpoint's record in its first {want} bytes (the "
                "file was changed or damaged); restore it from a backup, or train again into an "
                "empty --out"
            )
