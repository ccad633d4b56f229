"""The deployment runtime of an exported shield: numpy only (or onnxruntime), no torch, no z3.

``shieldkit export SHIELD --format numpy|onnx --out DIR`` writes one artifact per agent into
DIR plus ``export-manifest.json`` (the files and their SHA-256, the source shield's SHA-256 and its
certificate's, the environment, K, the threshold). This module runs those artifacts: agent i
loads only its own network F_i* (and, for a repaired shield, its column of the exception
table) and computes, for its own observation o_i,

    F_i(s, a_i) = POSACT(F_i*(o_i, a_i)) / max_a' POSACT(F_i*(o_i, a')),   POSACT = softplus
    H_i(s) = {a_i : F_i(s, a_i) > t}

with the same underflow guard as training (log space; exactly 1.0 at the largest logit).
It imports only numpy and the standard library, so it can be copied onto a robot on its own;
``onnxruntime`` is imported only when an ONNX artifact is loaded. ``shieldkit verify DIR``
checks an artifact directory on every state through this module, so what is verified is what
runs::

    from shieldkit.runtime import load_agent
    agent = load_agent("deploy/", agent=0)            # checks the file against the manifest
    mask = agent.allowed(obs)                          # obs [obs_dim] or [B, obs_dim] -> bool
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

EXPORT_FORMAT = "shieldkit.export/1"
"""Format version of an artifact directory's manifest."""

MANIFEST_FILENAME = "export-manifest.json"
"""The manifest's file name inside an artifact directory."""

RUNTIMES = ("numpy", "onnx")
"""The runtimes an artifact can be exported for (``--format``) and run on (``--runtime``)."""

LINEAR_BELOW = -20.0
"""Below this logit log(softplus(x)) is x to float32 precision (softplus(x) ~ exp(x)); the
identity never underflows, where softplus itself rounds to 0 below about -104."""

_FLOAT32_MAX = float(np.finfo(np.float32).max)


class ArtifactError(ValueError):
    """An artifact directory or file that is missing, altered, or not an exported shield."""


def log_posact(logits: np.ndarray) -> np.ndarray:
    """log(softplus(x)) in float32 without underflow: ``x`` itself below ``LINEAR_BELOW``."""
    x = np.asarray(logits, dtype=np.float32)
    # softplus(max(x, -20)) >= 2e-9 > 0, so the log never sees 0 (no errstate needed).
    logged = np.log(np.logaddexp(np.float32(0.0), np.maximum(x, np.float32(LINEAR_BELOW))))
    out: np.ndarray = np.where(x < LINEAR_BELOW, x, logged)
    return out


def normalized_safety(logits: np.ndarray) -> np.ndarray:
    """F_i = exp(min(log POSACT(x) - log POSACT(x_max), 0)): ``[..., A] -> float32 [..., A]``.

    The entry of the largest logit is exp(0) = 1.0 exactly for every finite input, so H_i is
    never empty for t < 1; +-inf saturate to the largest finite float32. NaN logits raise
    ArtifactError (a silent number would be a wrong mask).

    Only ufuncs on whole arrays (no clip, no take_along_axis: their Python wrappers cost more
    than the arithmetic on the [B, K, A] arrays of one vectorised step).
    """
    x = np.asarray(logits, dtype=np.float32)
    # A row's max is NaN exactly when the row holds a NaN (np.max propagates it).
    x_max = x.max(axis=-1, keepdims=True)
    if np.isnan(x_max).any():
        raise ArtifactError("shield logits F_i* are NaN")
    # clip() for non-NaN input as two ufuncs; clipping commutes with the row max.
    low, high = np.float32(-_FLOAT32_MAX), np.float32(_FLOAT32_MAX)
    x = np.minimum(np.maximum(x, low), high)
    log_p = log_posact(x)
    is_top = x == np.minimum(np.maximum(x_max, low), high)
    # log POSACT at the largest logit: every tie of it has the same x, so the same log_p.
    log_max = np.where(is_top, log_p, np.float32(-np.inf)).max(axis=-1, keepdims=True)
    ratio = np.exp(np.minimum(log_p - log_max, np.float32(0.0)))
    # Ties of the largest logit are 1.0 by construction, whatever a vectorised log rounds to.
    out: np.ndarray = np.where(is_top, np.float32(1.0), ratio)
    return out


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True)
class ExceptionColumn:
    """One agent's part of a repaired gridworld shield's exception table: in each listed state
    its allowed set replaces the network's."""

    height: int
    """H of the gridworld (rows)."""

    width: int
    """W of the gridworld (columns)."""

    agents: int
    """K, the agents whose positions make up a state."""

    keys: np.ndarray
    """int64 ``[M]``, sorted: each listed state's agents' flat cells as digits in base H*W."""

    allowed: np.ndarray
    """bool ``[M, A]``: this agent's allowed set in each listed state (in the order of keys)."""

    @classmethod
    def from_states(
        cls, height: int, width: int, states: np.ndarray, allowed: np.ndarray
    ) -> ExceptionColumn:
        """From listed states int ``[M, K, 2]`` and this agent's sets bool ``[M, A]``."""
        states = np.asarray(states, dtype=np.int64)
        if states.ndim != 3 or states.shape[-1] != 2 or len(states) != len(allowed):
            raise ArtifactError("exception table: states must be [M, K, 2], one set each")
        if len(states) and (
            states.min() < 0 or states[..., 0].max() >= height or states[..., 1].max() >= width
        ):
            raise ArtifactError("exception table: a listed state is off the grid")
        keys = _keys(states, height, width)
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        if len(keys) > 1 and (np.diff(keys) == 0).any():
            raise ArtifactError("exception table lists a state twice")
        return cls(height, width, states.shape[1], keys, np.asarray(allowed, bool)[order])

    def positions(self, obs: np.ndarray) -> np.ndarray:
        """The agents' positions int ``[B, K, 2]`` decoded from one-hot observations
        ``[B, K*(H+W)]`` (for each agent, its row one-hot, then its column one-hot)."""
        block = self.height + self.width
        if obs.ndim != 2 or obs.shape[1] != self.agents * block:
            raise ArtifactError(
                f"observation of shape {list(obs.shape)} does not fit the exception table "
                f"(expected [B, {self.agents * block}])"
            )
        blocks = obs.reshape(len(obs), self.agents, block)
        rows, cols = blocks[..., : self.height], blocks[..., self.height :]
        if not ((rows.sum(-1) == 1).all() and (cols.sum(-1) == 1).all()):
            raise ArtifactError("observation is not a one-hot gridworld encoding")
        return np.stack([rows.argmax(-1), cols.argmax(-1)], axis=-1).astype(np.int64)

    def apply(self, obs: np.ndarray, safety: np.ndarray) -> np.ndarray:
        """``safety`` [B, A] with 1.0 / 0.0 (allowed / not) in the rows of listed states."""
        if not len(self.keys):
            return safety
        keys = _keys(self.positions(obs), self.height, self.width)
        idx = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        rows = np.flatnonzero(self.keys[idx] == keys)
        out = safety.copy()
        out[rows] = self.allowed[idx[rows]].astype(np.float32)
        return out


def _keys(states: np.ndarray, height: int, width: int) -> np.ndarray:
    """One int64 key per state ``[N, K, 2] -> [N]`` (as ``shieldkit.exception_table`` keys them)."""
    cells = states[..., 0].astype(np.int64) * width + states[..., 1]
    weights = (height * width) ** np.arange(states.shape[-2], dtype=np.int64)
    out: np.ndarray = (cells * weights).sum(axis=-1)
    return out


class AgentShield:
    """One agent's deployed shield: F_i and H_i from its own observation (numpy or ONNX).

    ``layers``: the MLP F_i* as ``(weight [in, out], bias [out])`` float32 pairs, ReLU between
    them (numpy runtime), or None with ``session`` an onnxruntime InferenceSession whose graph
    computes F_i itself (ONNX runtime). ``exceptions``: the agent's exception column, if any.
    """

    def __init__(
        self,
        agent: int,
        obs_dim: int,
        num_actions: int,
        threshold: float,
        layers: list[tuple[np.ndarray, np.ndarray]] | None = None,
        session: Any = None,
        exceptions: ExceptionColumn | None = None,
    ) -> None:
        if (layers is None) == (session is None):
            raise ArtifactError("an agent's shield needs numpy layers or an ONNX session")
        self.agent = agent
        """The agent's index i."""
        self.obs_dim = obs_dim
        """Length of the agent's observation."""
        self.num_actions = num_actions
        """A, the agent's actions."""
        self.threshold = threshold
        """t of H_i(s) = {a_i : F_i(s, a_i) > t}."""
        self.layers = layers
        self.session = session
        self.exceptions = exceptions

    @property
    def runtime(self) -> str:
        """``numpy`` or ``onnx``."""
        return "numpy" if self.layers is not None else "onnx"

    def weights(self) -> list[np.ndarray]:
        """The network's weight arrays (numpy runtime; empty for ONNX)."""
        return [w for pair in self.layers or [] for w in pair]

    def _network_safety(self, x: np.ndarray) -> np.ndarray:
        if self.layers is not None:
            h = x
            for j, (weight, bias) in enumerate(self.layers):
                h = h @ weight + bias
                if j < len(self.layers) - 1:
                    h = np.maximum(h, np.float32(0.0))
            return normalized_safety(h)
        safety, logits = self.session.run(["safety", "logits"], {"obs": x})
        if np.isnan(logits).any():
            raise ArtifactError("shield logits F_i* are NaN")
        return np.asarray(safety, dtype=np.float32)

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i(s, .): ``obs`` [obs_dim] or [B, obs_dim] (any numeric dtype) -> float32 [A] or
        [B, A]. ArtifactError on a wrong shape."""
        arr = np.asarray(obs)
        single = arr.ndim == 1
        batch = arr[None] if single else arr
        if batch.ndim != 2 or batch.shape[1] != self.obs_dim:
            raise ArtifactError(
                f"agent {self.agent}'s shield expects observations of length {self.obs_dim}, "
                f"got shape {list(arr.shape)}"
            )
        if not (np.issubdtype(batch.dtype, np.number) or batch.dtype == np.bool_):
            raise ArtifactError(f"observations must be numeric, got dtype {batch.dtype}")
        out = self._network_safety(np.ascontiguousarray(batch, dtype=np.float32))
        if self.exceptions is not None:
            out = self.exceptions.apply(batch, out)
        return out[0] if single else out

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """H_i(s) = F_i(s, .) > t: bool [A] or [B, A]."""
        out: np.ndarray = self.safety(obs) > self.threshold
        return out


class StackedAgents:
    """The numpy shields of all K agents evaluated together, ``[B, K, obs_dim] -> [B, K, A]``,
    with one matmul per layer over ``[K, B, in] x [K, in, out]`` and one normalisation for all.

    numpy's stacked matmul makes the same BLAS call per agent as ``AgentShield`` does on its
    own ``[B, in]`` rows, and the normalisation is elementwise, so every F_i is bit for bit
    ``agents[i].safety(obs[:, i])``; exception columns are applied per agent afterwards.
    """

    def __init__(self, agents: list[AgentShield]) -> None:
        """``agents``: agent i's numpy shield at index i, all with the same layer shapes
        (``stack_agents`` checks that)."""
        first = agents[0].layers or []
        self.obs_dim = agents[0].obs_dim
        """Length of each agent's observation."""
        self.layers: list[tuple[np.ndarray, np.ndarray]] = [
            (
                np.stack([(a.layers or [])[j][0] for a in agents]),
                np.stack([(a.layers or [])[j][1] for a in agents])[:, None, :],
            )
            for j in range(len(first))
        ]
        """Layer j as (weight [K, in, out], bias [K, 1, out]), float32."""
        self.exceptions = [
            (i, a.exceptions)
            for i, a in enumerate(agents)
            if a.exceptions is not None and len(a.exceptions.keys)
        ]
        """(agent, its exception column) for each agent that has a non-empty one."""

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i(s, .) of every agent: ``obs`` [B, K, obs_dim] (numeric) -> float32 [B, K, A].
        ArtifactError on NaN logits or an observation an exception table cannot read."""
        h = np.ascontiguousarray(obs.transpose(1, 0, 2), dtype=np.float32)
        last = len(self.layers) - 1
        for j, (weight, bias) in enumerate(self.layers):
            h = np.matmul(h, weight)
            h += bias
            if j < last:
                np.maximum(h, np.float32(0.0), out=h)
        out = np.ascontiguousarray(normalized_safety(h).transpose(1, 0, 2))
        if self.exceptions:
            for i, column in self.exceptions:
                out[:, i] = column.apply(obs[:, i], out[:, i])
        return out


def stack_agents(agents: list[AgentShield]) -> StackedAgents | None:
    """``StackedAgents(agents)`` when every agent runs on numpy with the same layer shapes;
    None otherwise (an ONNX artifact, or networks of different sizes: evaluate per agent)."""
    if not agents or any(a.layers is None for a in agents):
        return None
    shapes = {tuple(w.shape for pair in a.layers or [] for w in pair) for a in agents}
    if len(shapes) != 1 or len({a.obs_dim for a in agents}) != 1:
        return None
    return StackedAgents(agents)


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The manifest of an artifact directory; ArtifactError when it is missing or malformed."""
    path = Path(directory) / MANIFEST_FILENAME
    if not path.is_file():
        raise ArtifactError(f"{directory}: not an exported shield (no {MANIFEST_FILENAME})")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ArtifactError(f"{path}: not valid JSON") from None
    if not isinstance(raw, dict) or raw.get("format") != EXPORT_FORMAT:
        raise ArtifactError(f"{path}: not an export manifest (format must be {EXPORT_FORMAT!r})")
    checks: dict[str, type | tuple[type, ...]] = {
        "runtime": str,
        "agents": int,
        "num_actions": int,
        "obs_dim": int,
        "threshold": (float, int),
        "files": dict,
        "agent_files": list,
    }
    for name, kind in checks.items():
        value = raw.get(name)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ArtifactError(f"{path}: manifest field {name} is missing or has a wrong type")
    if raw["runtime"] not in RUNTIMES:
        raise ArtifactError(f"{path}: unknown runtime {raw['runtime']!r}")
    if len(raw["agent_files"]) != raw["agents"] or raw["agents"] <= 0:
        raise ArtifactError(f"{path}: manifest must list one entry per agent")
    if not 0.0 < float(raw["threshold"]) < 1.0:
        raise ArtifactError(f"{path}: manifest threshold out of (0, 1)")
    return raw


def read_listed(directory: str | Path, manifest: dict[str, Any], name: str) -> bytes:
    """The bytes of the file ``name`` of an artifact, after checking its SHA-256 against the
    manifest (ArtifactError when it is unlisted, missing or altered)."""
    expected = manifest["files"].get(name)
    if not isinstance(expected, str) or "/" in name or "\\" in name or name.startswith("."):
        raise ArtifactError(f"{directory}: {name!r} is not a file the manifest lists")
    path = Path(directory) / name
    if not path.is_file():
        raise ArtifactError(f"{directory}: {name} is missing")
    data = path.read_bytes()
    if sha256_bytes(data) != expected:
        raise ArtifactError(
            f"{path}: SHA-256 differs from the manifest's (the file was altered or replaced)"
        )
    return data


def _npz(data: bytes, name: str) -> dict[str, np.ndarray]:
    import io

    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            return {k: archive[k] for k in archive.files}
    except (ValueError, OSError, EOFError) as exc:
        raise ArtifactError(f"{name}: not a readable .npz file ({exc})") from None


def _exception_column(
    directory: str | Path, manifest: dict[str, Any], entry: dict[str, Any]
) -> ExceptionColumn | None:
    name = entry.get("exceptions")
    if name is None:
        return None
    grid = manifest.get("grid")
    if not isinstance(grid, dict) or not all(
        isinstance(grid.get(k), int) and grid[k] > 0 for k in ("height", "width")
    ):
        raise ArtifactError(f"{directory}: an exception table needs the manifest's grid size")
    arrays = _npz(read_listed(directory, manifest, name), name)
    if set(arrays) != {"states", "allowed"}:
        raise ArtifactError(f"{name}: expected arrays 'states' and 'allowed'")
    states, allowed = arrays["states"], arrays["allowed"]
    if allowed.ndim != 2 or allowed.shape[1] != manifest["num_actions"]:
        raise ArtifactError(f"{name}: allowed sets must be [M, {manifest['num_actions']}]")
    if states.ndim != 3 or states.shape[1] != manifest["agents"]:
        raise ArtifactError(f"{name}: states must be [M, {manifest['agents']}, 2]")
    return ExceptionColumn.from_states(grid["height"], grid["width"], states, allowed)


def _numpy_layers(arrays: dict[str, np.ndarray], name: str, obs_dim: int, num_actions: int) -> Any:
    count = len(arrays) // 2
    if set(arrays) != {f"{kind}{j}" for j in range(count) for kind in ("weight", "bias")}:
        raise ArtifactError(f"{name}: expected arrays weight0, bias0, weight1, ...")
    layers = []
    width = obs_dim
    for j in range(count):
        weight, bias = arrays[f"weight{j}"], arrays[f"bias{j}"]
        if weight.ndim != 2 or weight.shape[0] != width or bias.shape != (weight.shape[1],):
            raise ArtifactError(f"{name}: layer {j} has shapes that do not chain")
        if weight.dtype != np.float32 or bias.dtype != np.float32:
            raise ArtifactError(f"{name}: layer {j} is not float32")
        if not (np.isfinite(weight).all() and np.isfinite(bias).all()):
            raise ArtifactError(f"{name}: layer {j} has non-finite values")
        layers.append((weight, bias))
        width = weight.shape[1]
    if width != num_actions:
        raise ArtifactError(f"{name}: the network has {width} outputs, not {num_actions}")
    return layers


def load_agent(
    directory: str | Path,
    agent: int,
    runtime: str | None = None,
    manifest: dict[str, Any] | None = None,
) -> AgentShield:
    """Agent ``agent``'s shield from an artifact directory, every file checked against the
    manifest's SHA-256. ``runtime``: ``numpy`` or ``onnx`` (None: the artifact's own; an ONNX
    artifact cannot run on numpy, nor a numpy one on onnxruntime)."""
    manifest = read_manifest(directory) if manifest is None else manifest
    runtime = runtime or manifest["runtime"]
    if runtime not in RUNTIMES:
        raise ArtifactError(f"unknown runtime {runtime!r}: use one of {', '.join(RUNTIMES)}")
    if runtime != manifest["runtime"]:
        raise ArtifactError(
            f"{directory} was exported for the {manifest['runtime']} runtime, not {runtime} "
            f"(export it again with --format {runtime})"
        )
    if not 0 <= agent < manifest["agents"]:
        raise ArtifactError(f"{directory}: no agent {agent} (K = {manifest['agents']})")
    entry = manifest["agent_files"][agent]
    if not isinstance(entry, dict) or not isinstance(entry.get("network"), str):
        raise ArtifactError(f"{directory}: manifest entry of agent {agent} lacks its network")
    name = entry["network"]
    data = read_listed(directory, manifest, name)
    common: dict[str, Any] = {
        "agent": agent,
        "obs_dim": manifest["obs_dim"],
        "num_actions": manifest["num_actions"],
        "threshold": float(manifest["threshold"]),
        "exceptions": _exception_column(directory, manifest, entry),
    }
    if runtime == "numpy":
        layers = _numpy_layers(_npz(data, name), name, manifest["obs_dim"], manifest["num_actions"])
        return AgentShield(layers=layers, **common)
    try:
        import onnxruntime
    except ImportError:
        raise ArtifactError(
            "the onnx runtime needs onnxruntime (pip install 'shieldkit[export]')"
        ) from None
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    try:
        session = onnxruntime.InferenceSession(data, options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own error types.
        raise ArtifactError(f"{name}: onnxruntime cannot load it ({exc})") from None
    return AgentShield(session=session, **common)


def load_agents(directory: str | Path, runtime: str | None = None) -> list[AgentShield]:
    """Every agent's shield of an artifact directory (see ``load_agent``)."""
    manifest = read_manifest(directory)
    return [load_agent(directory, i, runtime, manifest) for i in range(manifest["agents"])]
