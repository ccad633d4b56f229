"""``shieldkit export SHIELD --format numpy|onnx --out DIR``: deployment artifacts of a shield.

A learned shield (or a repaired one: networks plus an exception table) becomes one artifact
per agent, which ``shieldkit.runtime`` runs without torch: agent i's network F_i* (numpy
``agent_i.npz`` or ONNX ``agent_i.onnx``, the ONNX graph computing F_i itself, normalisation
and underflow guard included) and, where the shield has an exception table, agent i's sets of
it (``agent_i.exceptions.npz``). ``export-manifest.json`` lists every file with its SHA-256, the
source shield file's SHA-256, the certificate beside the source (its SHA-256, when it is the
source's certificate), the environment (id, layout, layout text, env config), K, A, the
observation size and the threshold.

``ArtifactShield`` serves an artifact directory through the ``Shield`` protocol, evaluated by
the runtime that will run it, so ``shieldkit verify DIR [--runtime numpy|onnx]`` checks the
deployed artifact itself on every state.
"""

from __future__ import annotations

import argparse
import io
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shieldkit import __version__
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.fileio import atomic_write_bytes, atomic_write_text
from shieldkit.runtime import (
    EXPORT_FORMAT,
    LINEAR_BELOW,
    MANIFEST_FILENAME,
    RUNTIMES,
    AgentShield,
    ArtifactError,
    load_agent,
    read_manifest,
    sha256_bytes,
    stack_agents,
)
from shieldkit.shield_meta import SHIELD_FORMAT, ShieldMeta

if TYPE_CHECKING:
    from shieldkit.shield import LearnedShield

ONNX_OPSET = 17
"""The ONNX operator set of exported graphs (onnxruntime has run it since 1.14)."""

ONNX_IR_VERSION = 8
"""The ONNX IR version of exported graphs, old enough for every onnxruntime of that opset."""


@dataclass(frozen=True)
class ExportResult:
    """What ``export_shield`` wrote."""

    directory: Path
    """The artifact directory."""

    manifest: dict[str, Any]
    """The manifest as written."""

    note: str | None
    """Why the source's certificate is not recorded, when there is one beside it."""


def is_artifact_dir(path: str | Path) -> bool:
    """Whether ``path`` is a directory holding an export manifest."""
    p = Path(path)
    return p.is_dir() and (p / MANIFEST_FILENAME).is_file()


def agent_layers(shield: LearnedShield, agent: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Agent ``agent``'s MLP F_i* as float32 ``(weight [in, out], bias [out])`` pairs."""
    from shieldkit.nets import GroupedLinear

    layers = []
    for layer in shield.individual.layers:
        assert isinstance(layer, GroupedLinear)
        weight = layer.weight.detach()[agent].to("cpu", copy=True).float().numpy()
        bias = layer.bias.detach()[agent].to("cpu", copy=True).float().numpy()
        layers.append((np.ascontiguousarray(weight), np.ascontiguousarray(bias)))
    return layers


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)  # type: ignore[arg-type]
    return buffer.getvalue()


def onnx_model(layers: list[tuple[np.ndarray, np.ndarray]], threshold: float) -> bytes:
    """One agent's shield as an ONNX graph: ``obs`` float32 [N, obs_dim] -> ``logits``,
    ``safety`` F_i float32 [N, A] and ``allowed`` bool [N, A] (F_i > t).

    Built with the ``onnx`` helper API and checked with ``onnx.checker``. log(softplus(x)) is
    composed from exact pieces (softplus = relu(x) + log1p(exp(-|x|)), log1p by Goldberg's
    ``log(w) * u / (w - 1)``) instead of the Softplus operator, whose float32 form rounds to 0
    for logits below about -17 and would turn a row of such logits into NaN.
    """
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise ShieldkitError("--format onnx needs onnx (pip install 'shieldkit[export]')") from None
    obs_dim, num_actions = layers[0][0].shape[0], layers[-1][0].shape[1]
    init = [
        numpy_helper.from_array(np.asarray(v, dtype=np.float32), name)
        for name, v in (
            ("fmax", np.finfo(np.float32).max),
            ("fmin", -np.finfo(np.float32).max),
            ("below", LINEAR_BELOW),
            ("zero", 0.0),
            ("one", 1.0),
            ("t", threshold),
        )
    ]
    nodes = []
    h = "obs"
    for j, (weight, bias) in enumerate(layers):
        init += [numpy_helper.from_array(weight, f"w{j}"), numpy_helper.from_array(bias, f"b{j}")]
        nodes += [
            helper.make_node("MatMul", [h, f"w{j}"], [f"mm{j}"]),
            helper.make_node("Add", [f"mm{j}", f"b{j}"], [f"z{j}"]),
        ]
        h = f"z{j}"
        if j < len(layers) - 1:
            nodes.append(helper.make_node("Relu", [h], [f"h{j}"]))
            h = f"h{j}"
    nodes += [
        helper.make_node("Identity", [h], ["logits"]),
        helper.make_node("Clip", ["logits", "fmin", "fmax"], ["x"]),
        helper.make_node("Less", ["x", "below"], ["linear"]),
        helper.make_node("Max", ["x", "below"], ["s"]),
        # softplus(s) = relu(s) + log1p(u), u = exp(-|s|) in (0, 1]
        helper.make_node("Relu", ["s"], ["pos"]),
        helper.make_node("Abs", ["s"], ["abs"]),
        helper.make_node("Neg", ["abs"], ["negabs"]),
        helper.make_node("Exp", ["negabs"], ["u"]),
        helper.make_node("Add", ["one", "u"], ["w"]),
        helper.make_node("Log", ["w"], ["logw"]),
        helper.make_node("Sub", ["w", "one"], ["wm1"]),
        helper.make_node("Mul", ["logw", "u"], ["num"]),
        helper.make_node("Div", ["num", "wm1"], ["ratio"]),
        helper.make_node("Equal", ["w", "one"], ["tiny"]),
        helper.make_node("Where", ["tiny", "u", "ratio"], ["log1p"]),
        helper.make_node("Add", ["pos", "log1p"], ["softplus"]),
        helper.make_node("Log", ["softplus"], ["logsp"]),
        helper.make_node("Where", ["linear", "x", "logsp"], ["logp"]),
        helper.make_node("ArgMax", ["x"], ["top"], axis=1, keepdims=1),
        helper.make_node("GatherElements", ["logp", "top"], ["logmax"], axis=1),
        helper.make_node("Sub", ["logp", "logmax"], ["diff"]),
        helper.make_node("Min", ["diff", "zero"], ["capped"]),
        helper.make_node("Exp", ["capped"], ["ratio_exp"]),
        # The entries equal to the largest logit are 1.0 by construction: onnxruntime's
        # vectorised Log differs in the last ulp between SIMD lanes and the scalar tail.
        helper.make_node("ReduceMax", ["x"], ["xmax"], keepdims=1),
        helper.make_node("Equal", ["x", "xmax"], ["is_top"]),
        helper.make_node("Where", ["is_top", "one", "ratio_exp"], ["safety"]),
        helper.make_node("Greater", ["safety", "t"], ["allowed"]),
    ]
    graph = helper.make_graph(
        nodes,
        "shieldkit_agent_shield",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", obs_dim])],
        [
            helper.make_tensor_value_info("safety", TensorProto.FLOAT, ["N", num_actions]),
            helper.make_tensor_value_info("allowed", TensorProto.BOOL, ["N", num_actions]),
            helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", num_actions]),
        ],
        init,
    )
    model = helper.make_model(
        graph,
        producer_name="shieldkit",
        producer_version=__version__,
        opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
    )
    model.ir_version = ONNX_IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    data: bytes = model.SerializeToString()
    return data


def _networks(shield: Any) -> tuple[LearnedShield, Any]:
    """``(the learned networks, the exception shield or None)`` of a loaded shield."""
    from shieldkit.exception_table import ExceptionShield
    from shieldkit.shield import LearnedShield

    if isinstance(shield, ExceptionShield) and isinstance(shield.base, LearnedShield):
        return shield.base, shield
    if isinstance(shield, LearnedShield):
        return shield, None
    raise ShieldkitError(
        "export takes a learned shield (shield.safetensors, a repaired shield or a run "
        f"directory); this is a {shield.meta.format} file, which needs no export"
    )


def _certificate_entry(source: Path, source_sha: str) -> tuple[dict[str, Any] | None, str | None]:
    """``(manifest entry, note)`` for the certificate beside the source shield."""
    from shieldkit.verify.certificate import default_certificate_path, load_certificate

    path = default_certificate_path(source)
    if not path.is_file():
        return None, None
    try:
        cert = load_certificate(path)
    except ShieldFileError as exc:
        return None, f"{path} is not recorded: {exc}"
    if cert["shield"]["sha256"] != source_sha:
        return None, f"{path} is not recorded: it is the certificate of another shield file"
    data = path.read_bytes()
    return {"file": path.name, "sha256": sha256_bytes(data), "verdict": cert.get("verdict")}, None


def _prepare_out(out: Path, source_file: Path) -> set[str]:
    """Check that ``out`` may receive an artifact; the files of an artifact already there."""
    if out.exists() and not out.is_dir():
        raise ShieldkitError(f"--out {out} is a file, not a directory")
    if out.resolve() == source_file.parent.resolve():
        raise ShieldkitError(f"--out {out} is the source shield's directory: use a new one")
    if not out.exists():
        return set()
    if is_artifact_dir(out):
        try:
            return set(read_manifest(out)["files"]) | {MANIFEST_FILENAME}
        except ArtifactError:
            return {MANIFEST_FILENAME}
    if any(out.iterdir()):
        raise ShieldkitError(f"--out {out} is a non-empty directory that holds no exported shield")
    return set()


def export_shield(source: str | Path, out: str | Path, fmt: str = "numpy") -> ExportResult:
    """Write the per-agent artifacts of the shield at ``source`` (a learned or repaired shield
    file, or a run directory) for the ``fmt`` runtime into ``out``, and its manifest last."""
    from shieldkit.shield_io import load_shield
    from shieldkit.verify.certificate import shield_file

    if fmt not in RUNTIMES:
        raise ShieldkitError(f"unknown format {fmt!r}: use one of {', '.join(RUNTIMES)}")
    src = Path(source)
    if not src.exists():
        raise ShieldFileError(f"no such shield file or run directory: {src}")
    shield = load_shield(src)
    networks, exceptions = _networks(shield)
    file = shield_file(src)
    source_bytes = file.read_bytes()
    out_dir = Path(out)
    previous = _prepare_out(out_dir, file)
    meta = shield.meta
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    agent_files = []

    def write(name: str, data: bytes) -> None:
        atomic_write_bytes(out_dir / name, data)
        files[name] = sha256_bytes(data)

    for i in range(meta.agents):
        layers = agent_layers(networks, i)
        if fmt == "numpy":
            arrays = {f"{kind}{j}": v for j, pair in enumerate(layers) for kind, v in
                      zip(("weight", "bias"), pair)}  # fmt: skip
            network = f"agent_{i}.npz"
            write(network, _npz_bytes(arrays))
        else:
            network = f"agent_{i}.onnx"
            write(network, onnx_model(layers, meta.threshold))
        entry: dict[str, Any] = {"agent": i, "network": network, "exceptions": None}
        if exceptions is not None:
            entry["exceptions"] = f"agent_{i}.exceptions.npz"
            table = {"states": exceptions.states, "allowed": exceptions.overrides[:, i]}
            write(entry["exceptions"], _npz_bytes(table))
        agent_files.append(entry)
    source_sha = sha256_bytes(source_bytes)
    certificate, note = _certificate_entry(src, source_sha)
    grid = None
    if exceptions is not None:
        grid = {"height": exceptions.layout.height, "width": exceptions.layout.width}
    manifest = {
        "format": EXPORT_FORMAT,
        "runtime": fmt,
        "source": {"file": file.name, "sha256": source_sha, "certificate": certificate},
        "env": meta.env_id,
        "layout": meta.layout,
        "layout_text": meta.layout_text,
        "env_config": meta.env_config,
        "agents": meta.agents,
        "num_actions": meta.num_actions,
        "obs_dim": meta.obs_dim,
        "state_dim": meta.state_dim,
        "threshold": meta.threshold,
        "architecture": meta.architecture,
        "grid": grid,
        "agent_files": agent_files,
        "files": dict(sorted(files.items())),
        "shieldkit_version": __version__,
    }
    atomic_write_text(out_dir / MANIFEST_FILENAME, json.dumps(manifest, indent=2) + "\n")
    for stale in sorted(previous - set(files) - {MANIFEST_FILENAME}):
        (out_dir / stale).unlink(missing_ok=True)
    return ExportResult(out_dir, manifest, note)


class ArtifactShield:
    """An exported artifact directory served through the ``Shield`` protocol: each agent's
    F_i computed by ``shieldkit.runtime`` (numpy or onnxruntime) from its own observation.

    Every file is checked against the manifest's SHA-256 when loaded, and the manifest's grid
    size against its layout text; ShieldFileError (one line) when anything disagrees.
    """

    def __init__(self, directory: str | Path, runtime: str | None = None) -> None:
        self.directory = Path(directory)
        try:
            manifest = read_manifest(self.directory)
            self._meta = _manifest_meta(manifest, self.directory)
            self.agents: list[AgentShield] = [
                load_agent(self.directory, i, runtime, manifest) for i in range(manifest["agents"])
            ]
        except ArtifactError as exc:
            raise ShieldFileError(str(exc)) from None
        self.manifest = manifest
        """The artifact's manifest."""
        self.stacked = stack_agents(self.agents)
        """All K numpy networks as one batched evaluation (None: ONNX, evaluated per agent)."""
        self.runtime = runtime or str(manifest["runtime"])
        """The runtime that evaluates it (``numpy`` or ``onnx``)."""

    @property
    def meta(self) -> ShieldMeta:
        """The source shield's description, as the manifest records it."""
        return self._meta

    def parameters(self) -> Iterator[np.ndarray]:
        """The numpy runtime's weight arrays (what a certificate's ``dtype`` reads); an ONNX
        artifact's graph holds float32 weights too, so it reports the first numpy one or none."""
        for agent in self.agents:
            yield from agent.weights()
        if self.runtime == "onnx":
            yield np.zeros(0, dtype=np.float32)

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i(s, .) of every agent, each from its own observation: [B, K, obs_dim] ->
        float32 [B, K, A]; ShieldkitError on a wrong shape."""
        obs = np.asarray(obs)
        expected = (self._meta.agents, self._meta.obs_dim)
        if obs.ndim != 3 or obs.shape[1:] != expected:
            raise ShieldkitError(
                f"shield expects observations of shape [B, {expected[0]}, {expected[1]}], "
                f"got {list(obs.shape)}"
            )
        if self.stacked is not None and not (
            np.issubdtype(obs.dtype, np.number) or obs.dtype == np.bool_
        ):
            raise ShieldkitError(f"observations must be numeric, got dtype {obs.dtype}")
        try:
            if self.stacked is not None:
                return self.stacked.safety(obs)
            return np.stack([a.safety(obs[:, i]) for i, a in enumerate(self.agents)], axis=1)
        except ArtifactError as exc:
            raise ShieldkitError(str(exc)) from None

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """H_i(s) of every agent: bool [B, K, A]."""
        out: np.ndarray = self.safety(obs) > self._meta.threshold
        return out


def _manifest_meta(manifest: dict[str, Any], directory: Path) -> ShieldMeta:
    """The ShieldMeta a manifest records, validated; its grid size re-derived from the layout."""
    fields = ("layout", "layout_text", "agents", "num_actions", "obs_dim", "state_dim")
    raw = {name: manifest.get(name) for name in fields}
    raw.update(
        env_id=manifest.get("env"),
        threshold=manifest.get("threshold"),
        env_config=manifest.get("env_config"),
        architecture=manifest.get("architecture"),
        format=SHIELD_FORMAT,
    )
    try:
        meta = ShieldMeta.from_dict(raw, str(directory / MANIFEST_FILENAME))
    except ShieldFileError as exc:
        raise ArtifactError(str(exc)) from None
    grid = manifest.get("grid")
    if grid is not None:
        from shieldkit.envs.gridworld import Layout

        if meta.env_id != "gridworld" or not meta.layout_text:
            raise ArtifactError(f"{directory}: an exception table needs a gridworld layout text")
        try:
            layout = Layout.parse(meta.layout_text, meta.layout or "<recorded>")
        except ValueError as exc:
            raise ArtifactError(f"{directory}: {exc}") from None
        if grid != {"height": layout.height, "width": layout.width}:
            raise ArtifactError(f"{directory}: the manifest's grid size is not its layout's")
    return meta


def artifact_shield(directory: str | Path, runtime: str | None = None) -> ArtifactShield:
    """``ArtifactShield(directory, runtime)``: what ``shieldkit verify DIR`` loads."""
    return ArtifactShield(directory, runtime)


def run_export_command(args: argparse.Namespace) -> int:
    """CLI handler of ``shieldkit export``."""
    result = export_shield(args.shield, args.out, args.format)
    manifest = result.manifest
    print(
        f"exported    {manifest['agents']} agents' shields ({manifest['runtime']} runtime) to "
        f"{result.directory}"
    )
    for name in manifest["files"]:
        print(f"            {name}")
    cert = manifest["source"]["certificate"]
    if cert is not None:
        print(
            f"certificate {cert['file']} of the source recorded (SHA-256 {cert['sha256'][:16]}...)"
        )
    elif result.note:
        print(f"certificate {result.note}")
    else:
        print("certificate none beside the source shield: run shieldkit verify on it first")
    print(f"verify it   shieldkit verify {result.directory} --runtime {manifest['runtime']}")
    return 0
