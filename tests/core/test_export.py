"""``shieldkit export`` and ``shieldkit.runtime``: per-agent artifacts that run without torch,
give torch's allowed sets on every state, and are verified through the runtime that runs them."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given

from shieldkit import runtime
from shieldkit.cli import main
from shieldkit.envs.gridworld import Layout, encode_obs, enumerate_states, load_layout, obs_dim
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.exception_table import ExceptionShield
from shieldkit.export import ArtifactShield, export_shield, onnx_model
from shieldkit.repair import RepairConfig, repair
from shieldkit.shield import (
    LearnedShield,
    ShieldConfig,
    ShieldNetConfig,
    normalized_safety,
    shield_architecture,
)
from shieldkit.shield_io import save_shield
from shieldkit.shield_meta import ShieldMeta
from shieldkit.verify.permissive import most_permissive_table
from tests.helpers import one_line_error
from tests.strategies import logits_arrays, uniform_rows

ISR = load_layout("isr")
SMALL = Layout.parse("0.1.\n.#..\n..2.\n", "small")  # 110 states for K = 2


def learned(layout: Layout, agents: int, seed: int = 0) -> LearnedShield:
    """A small random LearnedShield (hidden 32-32)."""
    config = ShieldConfig(network=ShieldNetConfig(hidden=(32, 32)))
    d = obs_dim(layout, agents)
    meta = ShieldMeta(
        env_id="gridworld", layout=layout.name, layout_text=layout.text, agents=agents,
        num_actions=5, obs_dim=d, state_dim=d, env_config={"freeze_on_goal": True},
        architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(seed)
    return LearnedShield(meta, config)


def with_exceptions(shield: LearnedShield, layout: Layout, count: int = 25) -> ExceptionShield:
    """``shield`` with ``count`` states of ``layout`` overridden by random allowed sets."""
    rng = np.random.default_rng(1)
    states = enumerate_states(layout, shield.meta.agents)
    listed = states[rng.choice(len(states), count, replace=False)]
    allowed = rng.random((count, shield.meta.agents, 5)) < 0.5
    allowed[..., 0] = True
    return ExceptionShield(shield, layout, listed, allowed)


@pytest.mark.parametrize("agents", [2, 3])
def test_torch_numpy_and_onnxruntime_allow_the_same_sets_on_every_isr_state(
    tmp_path: Path, agents: int
) -> None:
    shield = with_exceptions(learned(ISR, agents), ISR)
    source = save_shield(shield, tmp_path / "shield.safetensors")
    obs = encode_obs(ISR, enumerate_states(ISR, agents))
    reference = shield.safety(obs)
    # The verification's margin, min |F_i - t| over every state (what verify reports).
    margin = float(np.abs(reference - 0.5).min())
    for fmt in ("numpy", "onnx"):
        export_shield(source, tmp_path / fmt, fmt)
        f = ArtifactShield(tmp_path / fmt).safety(obs)
        assert np.array_equal(f > 0.5, reference > 0.5), fmt
        difference = float(np.abs(f - reference).max())
        assert difference <= 1e-6, fmt  # float32 rounding, no more
        if agents == 2:
            # Here the margin (2.9e-5) exceeds every difference, so no rounding can flip a set;
            # the random K = 3 network comes within 6e-8 of t on one of its 74,046 states,
            # under the rounding, and its sets still agree (checked above).
            assert difference < margin, fmt


@given(logits_arrays())
def test_the_runtimes_normalisation_is_torchs_on_extreme_logits(logits: np.ndarray) -> None:
    ours = runtime.normalized_safety(logits)
    theirs = normalized_safety(torch.from_numpy(logits)).numpy()
    # log POSACT(x) reaches 88.7 for the largest float32: two of its ulps (7.6e-6) apart.
    assert np.abs(ours - theirs).max() <= 2e-5
    top = np.take_along_axis(ours, logits.argmax(-1)[..., None], axis=-1)
    assert (top == 1.0).all() and (ours >= 0).all() and (ours <= 1).all()


@functools.cache
def identity_graph(actions: int) -> Any:
    """An onnxruntime session of the exported graph over an identity network (obs = logits)."""
    import onnxruntime

    identity = [(np.eye(actions, dtype=np.float32), np.zeros(actions, np.float32))]
    return onnxruntime.InferenceSession(onnx_model(identity, 0.5))


@given(uniform_rows())
def test_the_onnx_graph_keeps_the_largest_entry_exactly_one_for_every_uniform_row(
    logits: np.ndarray,
) -> None:
    safety, allowed = identity_graph(logits.shape[1]).run(["safety", "allowed"], {"obs": logits})
    assert (safety == 1.0).all() and allowed.all()


def test_the_onnx_graph_matches_torch_where_softplus_rounds_to_zero() -> None:
    logits = np.array(
        [[-19.9, -19.95, -18.0, -17.5, -19.99], [-1e30, -200, -105, -50, -30],
         [25, 21, 19, 3.4e38, 3], [-5, -1, 0, 1e-3, -1e-7]], np.float32,
    )  # fmt: skip
    (safety,) = identity_graph(5).run(["safety"], {"obs": logits})
    expected = normalized_safety(torch.from_numpy(logits)).numpy()
    assert np.isfinite(safety).all() and np.abs(safety - expected).max() < 1e-5


def test_the_runtime_runs_with_torch_and_z3_unimportable(tmp_path: Path) -> None:
    source = save_shield(with_exceptions(learned(SMALL, 2), SMALL), tmp_path / "s.safetensors")
    export_shield(source, tmp_path / "art", "numpy")
    blocked = tmp_path / "blocked"
    for name in ("torch", "z3"):
        (blocked / name).mkdir(parents=True)
        (blocked / name / "__init__.py").write_text(f"raise ImportError('{name} is blocked')\n")
    obs = encode_obs(SMALL, enumerate_states(SMALL, 2))[:, 1]
    np.save(tmp_path / "obs.npy", obs)
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(blocked)!r})
        import numpy as np
        from shieldkit.runtime import load_agent
        agent = load_agent({str(tmp_path / "art")!r}, 1)
        np.save({str(tmp_path / "mask.npy")!r}, agent.allowed(np.load({str(tmp_path / "obs.npy")!r})))
        assert "torch" not in sys.modules and "z3" not in sys.modules
        """
    )
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
    shield = ArtifactShield(tmp_path / "art")
    full = encode_obs(SMALL, enumerate_states(SMALL, 2))
    assert np.array_equal(np.load(tmp_path / "mask.npy"), shield.allowed(full)[:, 1])


def test_a_single_observation_gives_one_mask(tmp_path: Path) -> None:
    export_shield(save_shield(learned(SMALL, 2), tmp_path / "s.safetensors"), tmp_path / "a")
    agent = runtime.load_agent(tmp_path / "a", 0)
    obs = encode_obs(SMALL, enumerate_states(SMALL, 2)[:3])[:, 0]
    assert agent.allowed(obs[0]).shape == (5,)
    assert np.array_equal(agent.allowed(obs[0]), agent.allowed(obs)[0])
    with pytest.raises(runtime.ArtifactError, match="observations of length"):
        agent.allowed(obs[:, :-1])


@pytest.fixture(scope="module")
def certified_source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A repaired (networks + exception table) SMALL shield, verified, its certificate beside."""
    outcome = repair(learned(SMALL, 2, seed=1), RepairConfig(rounds=0))
    path = save_shield(outcome.shield, tmp_path_factory.mktemp("src") / "repaired.safetensors")
    assert main(["verify", str(path)]) == 0
    return path


@pytest.mark.parametrize("fmt", ["numpy", "onnx"])
def test_an_exported_certified_shield_is_certified_again_through_its_runtime(
    certified_source: Path, tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "deploy"
    assert main(["export", str(certified_source), "--format", fmt, "--out", str(out)]) == 0
    manifest = json.loads((out / "export-manifest.json").read_text())
    source_cert = certified_source.with_name("repaired.certificate.json")
    assert manifest["source"]["certificate"]["sha256"] == runtime.sha256_bytes(
        source_cert.read_bytes()
    )
    assert (
        manifest["agents"] == 2 and manifest["threshold"] == 0.5 and manifest["env"] == "gridworld"
    )
    for name, sha in manifest["files"].items():
        assert runtime.sha256_bytes((out / name).read_bytes()) == sha
    capsys.readouterr()
    assert main(["verify", str(out), "--runtime", fmt]) == 0
    assert "CERTIFIED" in capsys.readouterr().out
    cert = json.loads((out / "export-manifest.certificate.json").read_text())
    assert cert["artifact"]["runtime"] == fmt
    assert cert["shield"]["sha256"] == runtime.sha256_bytes(
        (out / "export-manifest.json").read_bytes()
    )
    assert cert["artifact"]["source_sha256"] == manifest["source"]["sha256"]
    assert (
        main(["verify", str(out), "--certificate", str(out / "export-manifest.certificate.json")])
        == 0
    )


def test_an_altered_artifact_file_is_refused_with_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export_shield(save_shield(learned(SMALL, 2), tmp_path / "s.safetensors"), tmp_path / "a")
    target = tmp_path / "a" / "agent_1.npz"
    data = bytearray(target.read_bytes())
    data[-100] ^= 1
    target.write_bytes(bytes(data))
    assert main(["verify", str(tmp_path / "a")]) == 2
    assert "agent_1.npz: SHA-256 differs from the manifest's" in one_line_error(capsys)


def test_an_artifact_runs_only_on_the_runtime_it_was_exported_for(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export_shield(save_shield(learned(SMALL, 2), tmp_path / "s.safetensors"), tmp_path / "a")
    assert main(["verify", str(tmp_path / "a"), "--runtime", "onnx"]) == 2
    assert "exported for the numpy runtime, not onnx" in one_line_error(capsys)


def test_runtime_is_refused_for_a_shield_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = save_shield(learned(SMALL, 2), tmp_path / "s.safetensors")
    assert main(["verify", str(path), "--runtime", "numpy"]) == 2
    assert "--runtime is for an exported artifact directory" in one_line_error(capsys)


def test_export_refuses_a_table_shield_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    table = most_permissive_table(ISR, 2).save(tmp_path / "t.json")
    assert main(["export", str(table), "--out", str(tmp_path / "a")]) == 2
    assert "export takes a learned shield" in one_line_error(capsys)
    assert not (tmp_path / "a").exists()


def test_export_refuses_a_non_empty_directory_that_is_not_an_artifact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "src").mkdir()
    path = save_shield(learned(SMALL, 2), tmp_path / "src" / "s.safetensors")
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("keep me")
    assert main(["export", str(path), "--out", str(tmp_path / "busy")]) == 2
    assert "non-empty directory that holds no exported shield" in one_line_error(capsys)
    assert (tmp_path / "busy" / "notes.txt").read_text() == "keep me"


def test_exporting_again_replaces_the_artifact_and_removes_its_stale_files(
    tmp_path: Path,
) -> None:
    repaired = save_shield(with_exceptions(learned(SMALL, 2), SMALL), tmp_path / "r.safetensors")
    plain = save_shield(learned(SMALL, 2, seed=3), tmp_path / "p.safetensors")
    export_shield(repaired, tmp_path / "a")
    assert (tmp_path / "a" / "agent_0.exceptions.npz").is_file()
    export_shield(plain, tmp_path / "a")
    assert not (tmp_path / "a" / "agent_0.exceptions.npz").exists()
    assert ArtifactShield(tmp_path / "a").agents[0].exceptions is None


def test_a_certificate_of_another_shield_beside_the_source_is_not_recorded(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = save_shield(learned(SMALL, 2), tmp_path / "s.safetensors")
    cert = {"format": "shieldkit.certificate/1", "shield": {"sha256": "0" * 64},
            "methods": ["exhaustive"]}  # fmt: skip
    (tmp_path / "s.certificate.json").write_text(json.dumps(cert))
    assert main(["export", str(path), "--out", str(tmp_path / "a")]) == 0
    assert "certificate of another shield file" in capsys.readouterr().out
    assert (
        json.loads((tmp_path / "a" / "export-manifest.json").read_text())["source"]["certificate"]
        is None
    )


def test_a_manifest_whose_grid_is_not_its_layouts_is_refused(tmp_path: Path) -> None:
    repaired = save_shield(with_exceptions(learned(SMALL, 2), SMALL), tmp_path / "r.safetensors")
    export_shield(repaired, tmp_path / "a")
    manifest_path = tmp_path / "a" / "export-manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["grid"]["width"] += 1
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(ShieldFileError, match="grid size is not its layout's"):
        ArtifactShield(tmp_path / "a")


def test_the_artifact_shield_refuses_observations_of_the_wrong_shape(tmp_path: Path) -> None:
    export_shield(save_shield(learned(SMALL, 2), tmp_path / "s.safetensors"), tmp_path / "a")
    with pytest.raises(ShieldkitError, match="observations of shape"):
        ArtifactShield(tmp_path / "a").safety(np.zeros((1, 3, obs_dim(SMALL, 2))))
