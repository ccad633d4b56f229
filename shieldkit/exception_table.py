"""Exception tables: per-state overrides of a gridworld shield's allowed sets.

``shieldkit repair`` falls back to one when fine-tuning the networks does not certify a
shield: for each listed state the table gives the allowed sets H_1(s), ..., H_K(s) that
replace the network's there; every other state keeps the network's decision. The table
travels in the shield's own safetensors file (tensors ``exceptions.states`` int64
``[M, K, 2]`` and ``exceptions.allowed`` uint8 ``[M, K, A]``, and the metadata key
``shieldkit.exceptions``), and ``load_shield`` serves the combination through the ``Shield``
protocol, so verify, report and the PettingZoo wrapper use it unchanged.

A file with exception tensors cannot be read as a plain learned shield: a loader that did not
know the table would find unexpected tensors and refuse the file rather than silently drop
the overrides.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from shieldkit.envs.gridworld import Layout, decode_positions
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.shield_meta import ShieldMeta
from shieldkit.untrusted import parse_json

EXCEPTIONS_FORMAT = "shieldkit.exceptions/1"
"""Format version of the exception table inside a shield file."""

METADATA_KEY = "shieldkit.exceptions"
"""The safetensors metadata key that announces an exception table."""

STATES_TENSOR = "exceptions.states"
ALLOWED_TENSOR = "exceptions.allowed"

EXCEPTION_DTYPES = {STATES_TENSOR: "I64", ALLOWED_TENSOR: "U8"}
"""The safetensors dtype of each exception-table tensor (``tensors`` writes these)."""


def _keys(layout: Layout, positions: np.ndarray) -> np.ndarray:
    """One int64 key per state ``[N, K, 2] -> [N]`` (row-major cell indices, base H*W)."""
    cells = positions[..., 0] * layout.width + positions[..., 1]
    base = layout.height * layout.width
    weights = base ** np.arange(positions.shape[-2], dtype=np.int64)
    out: np.ndarray = (cells.astype(np.int64) * weights).sum(axis=-1)
    return out


class ExceptionShield:
    """A shield whose allowed sets are overridden in the listed gridworld states.

    ``base``: any gridworld Shield; ``states`` int ``[M, K, 2]``; ``allowed`` bool
    ``[M, K, A]``, the sets that replace the base's in those states.
    """

    def __init__(self, base: Any, layout: Layout, states: np.ndarray, allowed: np.ndarray):
        meta: ShieldMeta = base.meta
        if meta.env_id != "gridworld":
            raise ShieldkitError("exception tables are for gridworld shields")
        k, a = meta.agents, meta.num_actions
        states = np.asarray(states, dtype=np.int64).reshape(-1, k, 2)
        allowed = np.asarray(allowed, dtype=bool).reshape(-1, k, a)
        if len(states) != len(allowed):
            raise ShieldkitError("exception table: as many allowed sets as states are needed")
        inside = (states >= 0) & (states < np.array([layout.height, layout.width]))
        if not inside.all():
            raise ShieldkitError(f"exception table lists a state off the {layout.name} grid")
        self.base = base
        self.layout = layout
        keys = _keys(layout, states)
        order = np.argsort(keys, kind="stable")
        self._keys = keys[order]
        if len(self._keys) > 1 and (np.diff(self._keys) == 0).any():
            raise ShieldkitError("exception table lists a state twice")
        self.states = states[order]
        """Overridden states, int ``[M, K, 2]`` (sorted by key)."""
        self.overrides = allowed[order]
        """Their allowed sets, bool ``[M, K, A]``."""

    @property
    def meta(self) -> ShieldMeta:
        """The base shield's metadata."""
        meta: ShieldMeta = self.base.meta
        return meta

    def parameters(self) -> Any:
        """The base networks' parameters (for the dtype a certificate records)."""
        params = getattr(self.base, "parameters", None)
        return params() if callable(params) else iter(())

    def _match(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rows of obs that are listed, their index into the table)``."""
        if not len(self._keys):
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty
        try:
            positions = decode_positions(self.layout, np.asarray(obs)[:, 0, :])
        except ValueError as exc:
            raise ShieldkitError(f"exception table: {exc}") from None
        keys = _keys(self.layout, positions)
        idx = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
        rows = np.flatnonzero(self._keys[idx] == keys)
        return rows, idx[rows]

    def match(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rows of obs [B, K, obs_dim] that the table lists, their index into the table)``."""
        return self._match(obs)

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i(s, a_i): the base's, except 1.0 / 0.0 (allowed / not) in the listed states."""
        out = np.array(self.base.safety(obs), dtype=np.float32, copy=True)
        rows, idx = self._match(obs)
        out[rows] = self.overrides[idx].astype(np.float32)
        return out

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """H_i(s): the base's, except the table's in the listed states."""
        out: np.ndarray = self.safety(obs) > self.meta.threshold
        return out

    def tensors(self) -> dict[str, np.ndarray]:
        """The table as the two tensors stored in the shield file."""
        return {
            STATES_TENSOR: self.states.astype(np.int64),
            ALLOWED_TENSOR: self.overrides.astype(np.uint8),
        }

    def metadata(self) -> str:
        """The JSON stored under ``METADATA_KEY``."""
        return json.dumps({"format": EXCEPTIONS_FORMAT, "states": len(self.states)})


def split_exception_tensors(
    tensors: dict[str, Any], metadata: dict[str, str], path: str
) -> tuple[dict[str, Any], tuple[np.ndarray, np.ndarray] | None]:
    """``(network tensors, (states, allowed) or None)`` of a shield file's tensors.

    ShieldFileError when the metadata and the tensors disagree about the table.
    """
    announced = METADATA_KEY in metadata
    present = STATES_TENSOR in tensors or ALLOWED_TENSOR in tensors
    if not announced:
        return tensors, None
    info = parse_json(metadata[METADATA_KEY], path, "shield file", part="exception table metadata")
    if not isinstance(info, dict) or info.get("format") != EXCEPTIONS_FORMAT:
        raise ShieldFileError(f"{path}: unsupported exception table format")
    if not present or STATES_TENSOR not in tensors or ALLOWED_TENSOR not in tensors:
        raise ShieldFileError(f"{path}: the exception table's tensors are missing")
    rest = {k: v for k, v in tensors.items() if k not in (STATES_TENSOR, ALLOWED_TENSOR)}
    states = tensors[STATES_TENSOR].numpy()
    allowed = tensors[ALLOWED_TENSOR].numpy()
    if states.ndim != 3 or allowed.ndim != 3 or len(states) != info.get("states"):
        raise ShieldFileError(f"{path}: the exception table's tensors have wrong shapes")
    if allowed.max(initial=0) > 1:
        raise ShieldFileError(f"{path}: the exception table's allowed sets are not 0/1")
    return rest, (states.astype(np.int64), allowed.astype(bool))
