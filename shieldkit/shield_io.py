"""The Shield protocol and self-describing shield files.

A learned shield file is a safetensors file: the weights of a LearnedShield, plus its
ShieldMeta as JSON in the header's ``__metadata__`` (key ``shieldkit``). Loading parses the
header and the raw tensors and never unpickles anything. A table shield is a JSON file
(format ``shieldkit.table/1``, see DESIGN.md) read by ``shieldkit.table``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from shieldkit.errors import ShieldFileError, ShieldkitError

if TYPE_CHECKING:
    import torch

    from shieldkit.shield import LearnedShield

SHIELD_FORMAT = "shieldkit.shield/1"
"""Format version of learned shield files (``ShieldMeta.format``)."""

TABLE_FORMAT = "shieldkit.table/1"
"""Format version of table shield files (DESIGN.md)."""

SHIELD_FILENAME = "shield.safetensors"
"""The learned shield's file name inside a run directory."""

_METADATA_KEY = "shieldkit"
_MAX_HEADER_BYTES = 100_000_000


@dataclass(frozen=True)
class ShieldMeta:
    """What a shield file says about the shield, so it can be rebuilt with no other input."""

    env_id: str
    """Environment id the shield was trained on (``gridworld``, ``overcooked``)."""

    layout: str | None
    """Layout as given to the environment: a name (``isr``) or a path."""

    layout_text: str | None
    """The layout's grid text, so that the file is self-describing (None if not recorded)."""

    agents: int
    """K, the number of agents."""

    num_actions: int
    """A, the actions of each agent."""

    obs_dim: int
    """Length of each agent's flat observation."""

    state_dim: int
    """Length of the global state fed to D."""

    threshold: float = 0.5
    """t of H_i(s) = {a_i : F_i(s, a_i) > t}."""

    env_config: dict[str, Any] = field(default_factory=dict)
    """The environment's resolved config (JSON values), e.g. the gridworld rewards and horizon."""

    architecture: dict[str, Any] = field(
        default_factory=lambda: {"hidden": [1024, 1024, 256], "posact": "softplus"}
    )
    """Network description: ``hidden`` layer sizes and ``posact`` (softplus)."""

    format: str = SHIELD_FORMAT
    """File format version."""

    def to_json(self) -> str:
        """The metadata as one JSON object (ShieldkitError if a field is not JSON)."""
        try:
            return json.dumps(dataclasses.asdict(self), sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise ShieldkitError(f"shield metadata is not JSON-serialisable: {exc}") from None

    @classmethod
    def from_json(cls, text: str, source: str = "shield metadata") -> ShieldMeta:
        """Parse and validate metadata written by ``to_json`` (ShieldFileError if invalid)."""
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ShieldFileError(f"{source}: metadata is not valid JSON ({exc})") from None
        if not isinstance(raw, dict):
            raise ShieldFileError(f"{source}: metadata is not a JSON object")
        return cls.from_dict(raw, source)

    @classmethod
    def from_dict(cls, raw: dict[str, Any], source: str = "shield metadata") -> ShieldMeta:
        """Validate a metadata dict (ShieldFileError naming the bad field)."""
        fmt = raw.get("format")
        if fmt != SHIELD_FORMAT:
            raise ShieldFileError(
                f"{source}: unsupported shield format {fmt!r} (this version reads {SHIELD_FORMAT})"
            )
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(names - raw.keys())
        if missing:
            raise ShieldFileError(f"{source}: metadata lacks {', '.join(missing)}")
        checks: dict[str, tuple[type, ...]] = {
            "env_id": (str,),
            "layout": (str, type(None)),
            "layout_text": (str, type(None)),
            "agents": (int,),
            "num_actions": (int,),
            "obs_dim": (int,),
            "state_dim": (int,),
            "threshold": (float, int),
            "env_config": (dict,),
            "architecture": (dict,),
        }
        for name, types in checks.items():
            value = raw[name]
            if not isinstance(value, types) or isinstance(value, bool):
                raise ShieldFileError(f"{source}: metadata field {name} has a wrong type")
        for name in ("agents", "num_actions", "obs_dim"):
            if raw[name] <= 0:
                raise ShieldFileError(f"{source}: metadata field {name} must be positive")
        if raw["state_dim"] < 0 or not 0.0 < raw["threshold"] < 1.0:
            raise ShieldFileError(f"{source}: metadata state_dim or threshold out of range")
        hidden = raw["architecture"].get("hidden")
        if (
            not isinstance(hidden, list)
            or not hidden
            or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in hidden)
        ):
            raise ShieldFileError(f"{source}: metadata architecture.hidden must list layer sizes")
        if raw["architecture"].get("posact") != "softplus":
            raise ShieldFileError(
                f"{source}: unsupported posact {raw['architecture'].get('posact')!r}"
            )
        values = {name: raw[name] for name in names}
        values["threshold"] = float(values["threshold"])
        return cls(**values)


@runtime_checkable
class Shield(Protocol):
    """A decentralized shield, as the trainer and the verifier use it.

    ``safety(obs [B, K, obs_dim]) -> float32 [B, K, A]`` in [0, 1] and
    ``allowed(obs) -> bool [B, K, A]`` (H_i(s) of every agent); ``meta`` describes it.
    """

    @property
    def meta(self) -> ShieldMeta:
        """The environment and network description."""
        ...

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i(s, a_i) for every state, agent and action."""
        ...

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """H_i(s) as a boolean mask for every state and agent."""
        ...


def save_shield(shield: LearnedShield, path: str | os.PathLike[str]) -> Path:
    """Write ``shield`` as safetensors weights plus JSON metadata, atomically; returns the path.

    The file is written to a temporary file in the same directory and moved into place with
    os.replace, so a reader never sees a half-written shield.
    """
    from safetensors.torch import save

    target = Path(path)
    tensors = {
        name: t.detach().to("cpu", copy=True).contiguous()
        for name, t in shield.state_dict().items()
    }
    data = save(tensors, metadata={_METADATA_KEY: shield.meta.to_json()})
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise ShieldFileError(f"cannot write shield file {target}: {exc.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise ShieldFileError(f"cannot write shield file {target}: {exc.strerror}") from None
    return target


def read_file(path: str | os.PathLike[str], filename: str, what: str) -> tuple[Path, bytes]:
    """The bytes of the ``what`` file at ``path``, or of ``filename`` inside ``path`` when it is
    a run directory; ShieldFileError with one clear line when it is missing or unreadable."""
    p = Path(path)
    if p.is_dir():
        p = p / filename
        if not p.is_file():
            raise ShieldFileError(f"run directory {path} has no {filename}")
    if not p.is_file():
        raise ShieldFileError(f"{what} file not found: {p}")
    try:
        return p, p.read_bytes()
    except OSError as exc:
        raise ShieldFileError(f"cannot read {what} file {p}: {exc.strerror}") from None


def load_shield(path: str | os.PathLike[str]) -> Shield:
    """Rebuild a shield from a file, without any other input and without unpickling.

    ``path``: a learned shield (safetensors), a table shield (JSON, ``shieldkit.table/1``), or
    a run directory holding ``shield.safetensors``. Raises ShieldFileError with one clear line
    for a missing, truncated, corrupted or foreign file, or weights that do not fit the metadata.
    """
    p, data = read_file(path, SHIELD_FILENAME, "shield")
    if not _looks_like_safetensors(data) and data.lstrip()[:1] == b"{":
        return _load_json_shield(p, data)
    return _load_learned_shield(p, data)


def _looks_like_safetensors(data: bytes) -> bool:
    """An 8-byte little-endian header size that fits the file, then a JSON object."""
    if len(data) < 9:
        return False
    (size,) = struct.unpack("<Q", data[:8])
    return 8 + size <= len(data) and data[8:9] == b"{"


def _load_json_shield(path: Path, data: bytes) -> Shield:
    try:
        raw = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ShieldFileError(f"{path}: not a shield file (invalid JSON)") from None
    fmt = raw.get("format") if isinstance(raw, dict) else None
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
    if size > _MAX_HEADER_BYTES or 8 + size > len(data):
        raise ShieldFileError(f"{path}: not a {what} file (truncated or not safetensors)")
    corrupted = f"{path}: not a {what} file (corrupted safetensors header)"
    try:
        header = json.loads(data[8 : 8 + size])
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ShieldFileError(corrupted) from None
    if not isinstance(header, dict):
        raise ShieldFileError(corrupted)
    try:
        end = max(
            (int(v["data_offsets"][1]) for k, v in header.items() if k != "__metadata__"),
            default=0,
        )
    except (TypeError, KeyError, IndexError, ValueError):
        raise ShieldFileError(corrupted) from None
    if 8 + size + end != len(data):
        state = "truncated" if 8 + size + end > len(data) else "has trailing bytes"
        raise ShieldFileError(f"{path}: corrupted {what} file ({state})")
    return header


def _load_learned_shield(path: Path, data: bytes) -> LearnedShield:
    import torch

    from shieldkit.shield import LearnedShield, config_from_meta

    header = read_safetensors_header(path, data)
    metadata = header.get("__metadata__")
    if not isinstance(metadata, dict) or _METADATA_KEY not in metadata:
        raise ShieldFileError(f"{path}: a safetensors file without shieldkit metadata")
    meta = ShieldMeta.from_json(metadata[_METADATA_KEY], source=str(path))
    tensors = load_weights(data, path, "shield")
    try:
        # Built on the meta device: no random initialisation that the file would overwrite.
        with torch.device("meta"):
            shield = LearnedShield(meta, config_from_meta(meta))
    except ShieldkitError as exc:
        raise ShieldFileError(f"{path}: {exc}") from None
    assign_weights(shield, tensors, path)
    return shield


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
    parameters, by name and shape, floating point and finite."""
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
        if not tensor.is_floating_point():
            raise ShieldFileError(f"{path}: weight {name} is not floating point")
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
    meta = shield.meta
    problems = []
    if meta.env_id != env_id:
        problems.append(f"environment {meta.env_id!r}, not {env_id!r}")
    if meta.agents != agents:
        problems.append(f"{meta.agents} agents, not {agents}")
    if meta.obs_dim != obs_dim:
        problems.append(f"observation size {meta.obs_dim}, not {obs_dim}")
    if num_actions is not None and meta.num_actions != num_actions:
        problems.append(f"{meta.num_actions} actions, not {num_actions}")
    if problems:
        raise ShieldFileError(
            f"shield does not fit this environment: it is for {'; '.join(problems)}"
        )
