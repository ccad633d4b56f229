"""``shieldkit.runtime``, the numpy runtime of exported shields: its batched path (all K agents'
networks in one matmul per layer and one normalisation) is bit for bit each agent's own
evaluation (what verify checks and a robot runs); bad observations and NaN logits are refused.
Export itself and the artifacts' files are tested in ``test_export.py``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shieldkit import runtime
from shieldkit.envs.gridworld import encode_obs, enumerate_states
from shieldkit.errors import ShieldkitError
from shieldkit.export import ArtifactShield, export_shield
from shieldkit.nets import GroupedMLP
from shieldkit.shield_io import save_shield
from tests.core.test_export import ISR, learned, with_exceptions
from tests.strategies import logits_arrays

_MAX = float(np.finfo(np.float32).max)


def reference_normalized_safety(logits: np.ndarray) -> np.ndarray:
    """The formula written out plainly (clip, argmax, gather): what the fast one must equal."""
    x = np.clip(np.asarray(logits, dtype=np.float32), -_MAX, _MAX)
    safe = np.maximum(x, np.float32(runtime.LINEAR_BELOW))
    with np.errstate(divide="ignore"):
        logged = np.log(np.logaddexp(np.float32(0.0), safe))
    log_p = np.where(x < runtime.LINEAR_BELOW, x, logged).astype(np.float32)
    top = np.argmax(x, axis=-1)[..., None]
    log_max = np.take_along_axis(log_p, top, axis=-1)
    ratio = np.exp(np.minimum(log_p - log_max, np.float32(0.0)))
    is_top = x == np.take_along_axis(x, top, axis=-1)
    out: np.ndarray = np.where(is_top, np.float32(1.0), ratio).astype(np.float32)
    return out


def export(tmp_path: Path, shield: object, fmt: str = "numpy") -> ArtifactShield:
    source = save_shield(shield, tmp_path / "shield.safetensors")  # type: ignore[arg-type]
    export_shield(source, tmp_path / fmt, fmt)
    return ArtifactShield(tmp_path / fmt)


def per_agent(shield: ArtifactShield, obs: np.ndarray) -> np.ndarray:
    return np.stack([a.safety(obs[:, i]) for i, a in enumerate(shield.agents)], axis=1)


@pytest.mark.parametrize("agents", [2, 3])
def test_the_batched_runtime_gives_every_agent_its_own_floats_on_every_isr_state(
    tmp_path: Path, agents: int
) -> None:
    shield = export(tmp_path, with_exceptions(learned(ISR, agents), ISR))
    assert shield.stacked is not None
    obs = encode_obs(ISR, enumerate_states(ISR, agents))
    got = shield.safety(obs)
    assert got.dtype == np.float32 and got.flags.c_contiguous
    assert np.array_equal(got.view(np.uint32), per_agent(shield, obs).view(np.uint32))
    # BLAS blocks by batch size, so compare at the vector env's B = 64 as well.
    for start in range(0, 64 * 8, 64):
        part = obs[start : start + 64]
        assert np.array_equal(shield.safety(part), per_agent(shield, part))


def test_an_onnx_artifact_is_evaluated_per_agent(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    shield = export(tmp_path, learned(ISR, 2), "onnx")
    assert shield.stacked is None
    obs = encode_obs(ISR, enumerate_states(ISR, 2)[:50])
    assert shield.safety(obs).shape == (50, 2, 5)


def test_the_batched_runtime_refuses_text_observations_with_one_line(tmp_path: Path) -> None:
    shield = export(tmp_path, learned(ISR, 2))
    obs = np.full((3, 2, shield.meta.obs_dim), "x")
    with pytest.raises(ShieldkitError, match="must be numeric"):
        shield.safety(obs)


def test_nan_logits_are_refused_by_the_batched_runtime(tmp_path: Path) -> None:
    shield = export(tmp_path, learned(ISR, 2))
    assert shield.stacked is not None
    bias = shield.stacked.layers[-1][1]
    bias[1, 0, 2] = np.nan  # agent 1's third logit
    obs = encode_obs(ISR, enumerate_states(ISR, 2)[:4])
    with pytest.raises(ShieldkitError, match="NaN"):
        shield.safety(obs)


EXTREME = st.one_of(
    st.sampled_from(
        [float(np.float32(v)) for v in (0.0, -20.0, -21.0, 20.0, 1e-30, -1e30, 1e30, _MAX, -_MAX)]
    ),
    st.floats(-1e4, 1e4, width=32),
    st.sampled_from([np.inf, -np.inf]),
)


@given(
    st.one_of(
        logits_arrays(),
        arrays(np.float32, st.tuples(st.integers(1, 6), st.integers(1, 7)), elements=EXTREME),
    )
)
def test_the_runtimes_normalisation_equals_the_plain_formula_bit_for_bit(
    logits: np.ndarray,
) -> None:
    got = runtime.normalized_safety(logits)
    want = reference_normalized_safety(logits)
    assert got.dtype == np.float32 and got.shape == logits.shape
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))


def test_the_grouped_mlp_equals_its_layers_applied_as_modules_bit_for_bit() -> None:
    torch.manual_seed(0)
    net = GroupedMLP(3, 11, 5, (16, 8))
    x = torch.rand(7, 3, 11)
    h = x.transpose(0, 1).contiguous()
    for i, layer in enumerate(net.layers):
        h = layer(h)
        h = torch.relu(h) if i < len(net.layers) - 1 else h
    assert torch.equal(net(x), h.transpose(0, 1))
