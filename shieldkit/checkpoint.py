"""Atomic, pickle-free checkpoints of a training run.

A checkpoint is one ``torch.save`` file of nested dicts, lists, strings, numbers and tensors
only, so that ``torch.load(..., weights_only=True)`` reads it without running code. numpy
arrays are stored as tensors wrapped in ``{"__ndarray__": tensor}`` and come back as arrays.
Every file is written to a temporary file in the same directory, fsynced, and moved into
place with ``os.replace``: a run killed at any moment leaves the previous file or the new one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shieldkit.errors import ShieldkitError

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


def atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Call ``write(tmp)`` on a temporary file next to ``path``, fsync it, then os.replace."""
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Atomically write ``payload`` (see ``to_storable``) as a checkpoint file."""
    storable = to_storable({"format": CHECKPOINT_FORMAT, **payload})
    atomic_write(path, lambda tmp: torch.save(storable, tmp))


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
