"""Float error bounds: every float32 evaluation lies within them, and thin margins fail."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.cli import main
from shieldkit.config import CounterexampleConfig
from shieldkit.envs.gridworld import encode_obs, enumerate_states, load_layout
from shieldkit.errors import ShieldkitError
from shieldkit.exception_table import ExceptionShield
from shieldkit.repair import RepairConfig, certified_targets, repair
from shieldkit.shield import LearnedShield, normalized_safety
from shieldkit.shield_io import save_shield
from shieldkit.table import stay_only
from shieldkit.verify.command import verify_shield
from shieldkit.verify.numerics import gamma, safety_error_bound
from tests.helpers import isr_learned_shield

ISR = load_layout("isr")
STATES = enumerate_states(ISR, 2)
OBS = encode_obs(ISR, STATES)


def random_shield(hidden: tuple[int, ...], seed: int, scale: float = 1.0) -> LearnedShield:
    """A LearnedShield for ISR K = 2 with random weights, scaled by ``scale``."""
    shield = isr_learned_shield(hidden, seed=seed)
    with torch.no_grad():
        for layer in shield.individual.layers:
            layer.weight.mul_(scale)
            layer.bias.normal_(0.0, scale)
    return shield.eval()


def float64_safety(shield: LearnedShield, obs: np.ndarray) -> np.ndarray:
    """F_i in float64: the same functions on a float64 copy of the networks."""
    wide = copy.deepcopy(shield).double()
    with torch.no_grad():
        logits = wide.individual_logits(torch.from_numpy(obs.astype(np.float64)))
        out: np.ndarray = normalized_safety(logits).numpy()
    return out


def reversed_numpy_safety(shield: LearnedShield, obs: np.ndarray) -> np.ndarray:
    """F_i in numpy float32, every dot product summed bias first, then the terms backwards,
    with numpy's own exp, log1p and log."""
    h = np.swapaxes(obs.astype(np.float32), 0, 1)
    layers = shield.individual.layers
    for n, layer in enumerate(layers):
        w = layer.weight.detach().numpy()
        acc = np.broadcast_to(layer.bias.detach().numpy()[:, None, :], (*h.shape[:2], w.shape[2]))
        acc = acc.copy()
        for j in reversed(range(w.shape[1])):
            acc = acc + h[:, :, j, None] * w[:, None, j, :]
        h = np.maximum(acc, np.float32(0)) if n < len(layers) - 1 else acc
    x = np.swapaxes(h, 0, 1)
    with np.errstate(over="ignore"):
        sp = np.where(x > 20, x, np.log1p(np.exp(np.minimum(x, 20)))).astype(np.float32)
        log_p = np.where(x < -20, x, np.log(np.maximum(sp, np.float32(1e-38))))
    top = np.take_along_axis(log_p, x.argmax(axis=-1)[..., None], axis=-1)
    out: np.ndarray = np.exp(np.minimum(log_p - top, np.float32(0))).astype(np.float32)
    return out


@settings(max_examples=25, deadline=None)
@given(
    hidden=st.lists(st.integers(1, 12), min_size=1, max_size=3).map(tuple),
    seed=st.integers(0, 2**16),
    scale=st.sampled_from([0.3, 1.0, 4.0, 30.0]),
    rows=st.lists(st.integers(0, len(STATES) - 1), min_size=1, max_size=40),
)
def test_every_float32_evaluation_lies_within_the_bound_of_the_verified_values(
    hidden: tuple[int, ...], seed: int, scale: float, rows: list[int]
) -> None:
    shield = random_shield(hidden, seed, scale)
    obs = OBS[rows]
    verified = shield.safety(obs).astype(np.float64)
    bound = safety_error_bound(shield, obs)
    assert bound is not None and (bound > 0).all()
    others = [
        float64_safety(shield, obs),
        reversed_numpy_safety(shield, obs),
        np.concatenate([shield.safety(obs[i : i + 1]) for i in range(len(obs))]),
        shield.safety(obs, batch_size=7),
    ]
    for other in others:
        assert (np.abs(other.astype(np.float64) - verified) <= bound).all()


def test_the_bound_of_a_ci_sized_shield_is_far_below_its_decisions_spacing() -> None:
    bound = safety_error_bound(random_shield((32, 32), 0), OBS)
    assert bound is not None and 0 < bound.max() < 1e-3


def test_gamma_is_undefined_where_n_u_reaches_one() -> None:
    assert gamma(1) == pytest.approx(2.0**-24, rel=1e-6)
    with pytest.raises(ValueError, match="undefined"):
        gamma(2**24)


def test_a_table_shield_and_the_states_of_an_exception_table_have_no_float_error() -> None:
    assert not safety_error_bound(stay_only("isr", 2), OBS).any()  # type: ignore[union-attr]
    base = random_shield((8,), 1)
    listed = ExceptionShield(base, ISR, STATES[:10], np.ones((10, 2, 5), dtype=bool))
    bound = safety_error_bound(listed, OBS)
    assert bound is not None
    assert not bound[:10].any() and (bound[10:] > 0).all()


def near_threshold_shield(gap: float) -> tuple[ExceptionShield, np.ndarray]:
    """A certified-by-construction shield whose networks decide one state, s0, with agent 0's
    action 1 at F = t + ``gap`` (the nearest float32 above t for a tiny gap); the exception
    table gives every other state the nearest certified sets. Returns it and s0."""
    base = random_shield((4,), 2)
    last = base.individual.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([5.0, -30.0, -30.0, -30.0, -30.0]))
        # softplus(x) / softplus(5) = t + gap for action 1 of agent 0.
        want = np.float64(0.5 + gap) * np.log1p(np.exp(5.0))
        last.bias[0, 1] = float(np.log(np.expm1(want)))
        f = base.safety(OBS[:1])[0, 0, 1]
        while f <= 0.5:  # the nearest float32 above t
            last.bias[0, 1] = float(np.nextafter(np.float32(last.bias[0, 1]), np.float32(9)))
            f = base.safety(OBS[:1])[0, 0, 1]
    allowed = base.allowed(OBS)
    targets = certified_targets(ISR, STATES, allowed)
    same = np.flatnonzero((targets == allowed).all(axis=(1, 2)))
    s0 = int(same[0])
    rest = np.setdiff1d(np.arange(len(STATES)), [s0])
    return ExceptionShield(base, ISR, STATES[rest], targets[rest]), STATES[s0]


def test_a_decision_within_the_float_error_of_the_threshold_is_not_certified() -> None:
    shield, s0 = near_threshold_shield(1e-9)
    result = verify_shield(shield, "exhaustive")
    assert result.constraint1_holds and result.constraint2_holds and result.liveness_holds
    assert result.numerics is not None and result.numerics.within_error == 1
    at = result.numerics.slack_at
    assert at is not None and at.positions == tuple(map(tuple, s0.tolist())) and at.agent == 0
    assert not result.certified
    assert result.to_json()["numerics"]["holds"] is False


def test_verify_exits_1_on_a_decision_within_the_float_error_and_writes_no_certificate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, _ = near_threshold_shield(1e-9)
    path = save_shield(shield, tmp_path / "thin.safetensors")
    assert main(["verify", str(path), "--json", str(tmp_path / "v.json")]) == 1
    out = capsys.readouterr().out
    assert "decisions within floating-point error of the threshold" in out
    assert not (tmp_path / "thin.certificate.json").exists()
    assert json.loads((tmp_path / "v.json").read_text())["numerics"]["within_error"] == 1


def test_a_wide_margin_certifies_and_the_certificate_records_the_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shield, _ = near_threshold_shield(0.2)
    path = save_shield(shield, tmp_path / "wide.safetensors")
    assert main(["verify", str(path)]) == 0
    cert = json.loads((tmp_path / "wide.certificate.json").read_text())
    assert 0 < cert["float_error_bound"] < 1e-3
    assert cert["numerics"]["min_slack"] == pytest.approx(
        cert["margin"] - cert["numerics"]["margin_at"]["bound"], abs=cert["float_error_bound"]
    )
    assert "float error  bound <=" in capsys.readouterr().out


def test_repair_hands_a_decision_within_the_float_error_to_the_exception_table() -> None:
    shield, s0 = near_threshold_shield(1e-9)
    outcome = repair(shield, method="exhaustive")
    assert outcome.certified and outcome.after.numerics.within_error == 0
    table = outcome.shield
    assert isinstance(table, ExceptionShield)
    listed = {tuple(map(tuple, s.tolist())) for s in table.states}
    assert tuple(map(tuple, s0.tolist())) in listed
    # The input's own table is kept: its states are still decided by a table.
    assert len(table.states) == len(STATES)


def test_repair_also_takes_over_decisions_thinner_than_min_margin() -> None:
    shield, _ = near_threshold_shield(1e-4)
    assert verify_shield(shield, "exhaustive").certified
    # Not permissive: a certified shield is then kept as it is unless its margins are thin.
    kept = repair(shield, RepairConfig(min_margin=0.0, permissive=False), method="exhaustive")
    assert kept.exception_states == 0 and kept.shield is shield
    wide = repair(shield, RepairConfig(min_margin=1e-3), method="exhaustive")
    assert wide.certified and wide.after.margin >= 1e-3


def test_a_min_margin_outside_0_to_a_half_is_refused_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ShieldkitError, match="min_margin must be in"):
        RepairConfig(min_margin=0.5)
    with pytest.raises(ShieldkitError, match="min_margin must be in"):
        CounterexampleConfig(min_margin=-1e-3)
    shield, _ = near_threshold_shield(0.2)
    path = save_shield(shield, tmp_path / "wide.safetensors")
    out = tmp_path / "out.safetensors"
    assert main(["repair", str(path), "--out", str(out), "--min-margin", "0.7"]) == 2
    err = capsys.readouterr().err
    assert "min_margin must be in [0, 0.5)" in err and err.count("\n") == 1
    assert not out.exists()
