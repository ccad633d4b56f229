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

A training run's checkpoint holds a ``TrainerCheckpoint`` (``payload`` is the dict written);
``write_run_checkpoint`` and ``read_run_checkpoint`` write and read it with the manifest, and
``check_resumable`` compares a resumed run's config with the recorded one.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch

from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.fileio import atomic_write_bytes, atomic_write_text
from shieldkit.run_dir import (
    CHECKPOINT_FILE,
    DIAGNOSTICS_FILE,
    METRICS_FILE,
    config_additions,
    config_changes,
)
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


# -- the trainer's run directory ----------------------------------------------------------------


def write_log(log: TextIO, text: str | None) -> None:
    """Append ``text`` to the open log ``log`` (None: flush and fsync it, as before a
    checkpoint records its length); an OSError names the file."""
    try:
        if text is None:
            log.flush()
            os.fsync(log.fileno())
        else:
            log.write(text)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), log.name) from None


def cut_log(path: Path, length: int) -> None:
    """Drop the rows after the checkpoint's: shorten the log ``path`` to ``length`` bytes. A
    file shorter than that is refused (``check_logs``), never padded."""
    if path.stat().st_size < length:
        raise ShieldkitError(f"{path} is shorter than its checkpoint records; cannot resume")
    os.truncate(path, length)


def check_resumable(saved: dict[str, Any], resolved: dict[str, Any], where: str) -> tuple[str, ...]:
    """Refuse to resume the run recorded at ``where`` whose config ``saved`` differs from
    ``resolved`` (both ``config_to_dict`` output); returns ``key=value`` of the fields
    ``saved`` lacks (added to shieldkit since it was written), filled from ``resolved``."""
    changed = config_changes(saved, resolved)
    if changed:
        raise ShieldkitError(
            f"{where} was trained with another config ({', '.join(changed)} "
            f"differ); resume with the same settings or choose another --out"
        )
    return tuple(config_additions(saved, resolved))


_CHECKPOINT_KEYS = (
    "integrity",
    "env_steps",
    "episodes",
    "next_shield_at",
    "next_checkpoint_at",
    "episodes_since_update",
    "metrics_bytes",
    "finished",
    "policy",
    "policy_opt",
    "episode",
    "last_losses",
    "recent",
    "segment",
    "segment_steps",
    "obs",
    "state",
    "env",
    "rng",
    "config",
    "shield",
    "shield_opt",
    "buffer",
    "diagnostics_bytes",
)


@dataclass(frozen=True)
class TrainerCheckpoint:
    """The payload of a run's ``checkpoint.pt``: everything a resumed ``train.Trainer`` needs,
    in the order written (``payload``). Shapes: B envs, T steps of the rollout segment, K
    agents. Fields of a method's schedule (``cegis``: the store) are ``extra``."""

    env_steps: int
    """Environment steps done (all B envs together)."""
    episodes: int
    """Finished episodes."""
    next_shield_at: int
    """The step count at which the next shield update round runs."""
    next_checkpoint_at: int
    """The step count at which the next checkpoint is written."""
    episodes_since_update: int
    """Episodes finished since the last MAPPO round."""
    metrics_bytes: int
    """The length of ``metrics.csv`` at the checkpoint."""
    finished: bool
    """The run reached ``total_steps`` (and ran its final rounds)."""
    policy: dict[str, Any]
    """The MAPPO policy's ``state_dict``."""
    policy_opt: dict[str, Any]
    """Its optimizer's ``state_dict``."""
    episode: dict[str, np.ndarray]
    """The running episodes' ``return``, ``length``, ``unsafe`` [B] and ``allowed`` [B, K]."""
    last_losses: dict[str, float]
    """The latest loss statistics (the metrics rows repeat them)."""
    recent: list[tuple[float, int]]
    """(return, unsafe actions) of the latest finished episodes (the progress bar's)."""
    segment: dict[str, np.ndarray]
    """The rollout since the last MAPPO round: each recorded quantity stacked [T, B, ...]."""
    segment_steps: int
    """T, the steps in ``segment``."""
    obs: np.ndarray
    """The current observations [B, K, obs_dim]."""
    state: np.ndarray
    """The current global states [B, state_dim]."""
    env: dict[str, Any]
    """The environments' state (``capture_env_state``)."""
    rng: dict[str, Any]
    """torch's global RNG state (``torch``), the action sampler's (``sample``) and the numpy
    Generator of the update rounds (``numpy``)."""
    config: str | None
    """The run's config as JSON (``config_to_dict``; None in checkpoints before it was kept)."""
    shield: dict[str, Any] | None = None
    """Shielded methods: the learned shield's ``state_dict``."""
    shield_opt: dict[str, Any] | None = None
    """Its optimizer's ``state_dict``."""
    buffer: dict[str, Any] | None = None
    """The replay buffer's ``state_dict``."""
    diagnostics_bytes: int | None = None
    """The length of ``shield_diagnostics.csv`` at the checkpoint (None: none kept)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """The schedule's entries (``cegis``: ``counterexamples``, ``clean_shield``,
    ``search_log_bytes``), written after the trainer's."""
    integrity: bool = True
    """The checkpoint is vouched for by ``manifest.json`` (False only in checkpoints of an
    older shieldkit, which had none)."""

    def payload(self) -> dict[str, Any]:
        """The dict written to ``checkpoint.pt`` (``checkpoint_bytes``): the keys of the
        format in their order, those of a shielded run only when set, then ``extra``."""
        out: dict[str, Any] = {}
        for key in _CHECKPOINT_KEYS:
            value = getattr(self, key)
            if key == "integrity":
                if value:
                    out[key] = MANIFEST_FILE
            elif key == "recent":
                out[key] = [list(item) for item in value]
            elif value is not None:
                out[key] = value
        out.update(self.extra)
        return out

    @staticmethod
    def from_payload(data: dict[str, Any], path: Path) -> TrainerCheckpoint:
        """The checkpoint ``load_checkpoint(path)`` read; ShieldkitError when it is not a
        trainer's checkpoint (a key missing, or an inconsistent rollout segment)."""
        required = [k for k in _CHECKPOINT_KEYS[1:20] if k != "config"]
        missing = [k for k in required if k not in data]
        if missing:
            raise ShieldkitError(f"{path}: not a training checkpoint ({missing[0]} is missing)")
        steps = int(data["segment_steps"])
        segment = dict(data["segment"])
        if any(len(rows) != steps for rows in segment.values()):
            raise ShieldkitError(f"{path}: inconsistent rollout segment")
        known = {*_CHECKPOINT_KEYS, "format"}
        diag = data.get("diagnostics_bytes")
        return TrainerCheckpoint(
            env_steps=int(data["env_steps"]),
            episodes=int(data["episodes"]),
            next_shield_at=int(data["next_shield_at"]),
            next_checkpoint_at=int(data["next_checkpoint_at"]),
            episodes_since_update=int(data["episodes_since_update"]),
            metrics_bytes=int(data["metrics_bytes"]),
            finished=bool(data["finished"]),
            policy=data["policy"],
            policy_opt=data["policy_opt"],
            episode=dict(data["episode"]),
            last_losses={k: float(v) for k, v in data["last_losses"].items()},
            recent=[(float(r), int(u)) for r, u in data["recent"]],
            segment=segment,
            segment_steps=steps,
            obs=data["obs"],
            state=data["state"],
            env=data["env"],
            rng=data["rng"],
            config=str(data["config"]) if "config" in data else None,
            shield=data.get("shield"),
            shield_opt=data.get("shield_opt"),
            buffer=data.get("buffer"),
            diagnostics_bytes=None if diag is None else int(diag),
            extra={k: v for k, v in data.items() if k not in known},
            integrity="integrity" in data,
        )

    def log_lengths(self, logs: dict[str, str]) -> dict[str, int]:
        """``{log file name: bytes at the checkpoint}`` of ``metrics.csv``, the diagnostics
        (when kept) and each of ``logs`` (``{file name: extra key}``) that ``extra`` records."""
        out = {METRICS_FILE: self.metrics_bytes}
        for name, key in logs.items():
            if key in self.extra:
                out[name] = int(self.extra[key])
        if self.diagnostics_bytes is not None:
            out[DIAGNOSTICS_FILE] = self.diagnostics_bytes
        return out


def write_run_checkpoint(
    run_dir: Path,
    checkpoint: TrainerCheckpoint,
    logs: dict[str, str],
    previous: dict[str, Any] | None,
    write_files: Callable[[], dict[str, str]],
) -> dict[str, Any]:
    """Write ``checkpoint`` as ``run_dir``'s ``checkpoint.pt``, then the files of
    ``write_files`` (it returns ``{name: SHA-256}``: the policy and shield files), then the
    manifest; returns the manifest's record of the new checkpoint. The manifest is first
    rewritten with the new checkpoint as *pending* next to ``previous`` (the record of the
    checkpoint on disk), so a kill at any moment leaves a checkpoint the manifest vouches for.
    ``logs``: the schedule's logs (see ``TrainerCheckpoint.log_lengths``)."""
    records = {
        name: log_record(run_dir / name, length)
        for name, length in checkpoint.log_lengths(logs).items()
    }
    data = checkpoint_bytes(checkpoint.payload())
    record = checkpoint_record(hashlib.sha256(data).hexdigest(), checkpoint.env_steps, records)
    write_manifest(run_dir, previous, pending=record)
    atomic_write_bytes(run_dir / CHECKPOINT_FILE, data)
    write_manifest(run_dir, record, files=write_files())
    return record


def read_run_checkpoint(
    run_dir: Path, logs: dict[str, str]
) -> tuple[TrainerCheckpoint, dict[str, Any] | None, list[str]]:
    """Read ``run_dir``'s ``checkpoint.pt`` after checking it and its logs against the
    manifest: the checkpoint, the manifest's record of it (None for a checkpoint of an older
    shieldkit without a manifest, whose logs are checked for their length alone) and notes
    for the user. ``logs``: the schedule's logs (see ``TrainerCheckpoint.log_lengths``)."""
    path = run_dir / CHECKPOINT_FILE
    manifest = read_manifest(run_dir)
    record = check_manifest(run_dir, path, manifest) if manifest is not None else None
    checkpoint = TrainerCheckpoint.from_payload(load_checkpoint(path), path)
    notes = []
    if record is None:
        if checkpoint.integrity:
            raise ShieldkitError(
                f"{run_dir / MANIFEST_FILE} is missing, so {path} cannot be checked; restore it "
                "from a backup, or train again into an empty --out"
            )
        lengths = checkpoint.log_lengths(logs)
        check_logs(run_dir, {name: {"bytes": n} for name, n in lengths.items()})
        notes.append(
            f"{path} was written by an older shieldkit without a manifest; resuming "
            "unchecked (the next checkpoint writes one)"
        )
    return checkpoint, record, notes
