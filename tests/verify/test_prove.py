"""``shieldkit prove``: every statement holds, and the proof is tied to the implementation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import example, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shieldkit.cli import main
from shieldkit.shield import log_posact, normalized_safety
from shieldkit.verify import prove

F32_MAX = float(np.finfo(np.float32).max)


def test_every_statement_holds_and_the_naive_formula_has_the_all_zero_counterexample() -> None:
    results = prove.run_all_proofs(naive_actions=2, direct_actions=())
    failed = [r.statement for r in results if not r.holds]
    assert not failed
    naive = next(r for r in results if "naive" in r.statement)
    assert naive.result == "holds: z3 found it"
    assert naive.counterexample == "p = [+0.0, +0.0]"
    covered = " ".join(r.statement for r in results)
    for k in range(1, 9):
        assert f"Theorem 2: max(D, min F_i) satisfies IGS, K={k} " in covered
        assert f"Theorem 1: IGS of indicator => constraint (1), K={k} " in covered
    for a in range(2, 11):
        assert f"has an action > t, A={a} (reals)" in covered
        assert f"keeps (2), A={a}" in covered


def test_a_false_statement_is_reported_as_failed() -> None:
    def build(s: object) -> None:
        import z3

        x = z3.Real("x")
        s.add(x > 0)  # type: ignore[attr-defined]

    result = prove._prove("x > 0 is impossible", build)
    assert not result.holds and result.result.startswith("FAILED") and result.counterexample


@pytest.mark.slow
def test_the_end_to_end_float32_check_holds_for_two_actions() -> None:
    assert prove.prove_log_space_normalisation(2).holds


logit_rows = arrays(
    np.float32,
    st.integers(2, 9),
    elements=st.floats(-F32_MAX, F32_MAX, width=32, allow_nan=False, allow_infinity=False),
)


@given(logit_rows)
@example(np.full(5, -104.0, dtype=np.float32))
@example(np.full(5, -1e4, dtype=np.float32))
@example(np.array([0.0, -0.0, 1e4, -1e4, -104.5], dtype=np.float32))
@example(np.array([F32_MAX, -F32_MAX, 0.0], dtype=np.float32))
def test_normalized_safety_is_exp_of_the_proven_log_space_differences(logits: np.ndarray) -> None:
    """The formula the float32 lemmas are about is exactly what the implementation computes."""
    x = torch.from_numpy(logits)
    log_p = log_posact(x)
    assert torch.isfinite(log_p).all()  # the proof assumes finite l_k
    top = int(torch.argmax(x))
    clamped = prove.evaluate_clamped_differences(log_p.numpy(), top)
    expected = torch.exp(torch.from_numpy(clamped))
    got = normalized_safety(x)
    assert torch.equal(got.view(torch.int32), expected.view(torch.int32))
    assert (got == 1.0).any() and bool(((got >= 0) & (got <= 1)).all())


@given(st.floats(max_value=0.0, width=32, allow_nan=False))
@example(0.0)
@example(-0.0)
@example(float("-inf"))
def test_torch_exp_has_the_facts_the_proof_assumes(x: float) -> None:
    """(E): exp(+-0) = 1 exactly and 0 <= exp(x) <= 1 for x <= 0, in float32."""
    value = float(torch.exp(torch.tensor(x, dtype=torch.float32)))
    assert 0.0 <= value <= 1.0
    if x == 0.0:
        assert value == 1.0


@pytest.mark.slow
def test_prove_command_exits_zero_and_writes_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "prove.json"
    assert main(["prove", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "statements hold" in table and "holds: z3 found it" in table
    rows = json.loads(out.read_text())
    assert all(r["holds"] for r in rows) and {"statement", "result", "seconds"} <= set(rows[0])
