"""``shieldkit repair`` writes its shield and certificate as a pair: a crash at any step leaves
no certificate beside ``--out``, or one that matches the shield on disk there."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import shieldkit.verify.certificate as cert_mod
import shieldkit.verify.command as command
from shieldkit.envs.gridworld import load_layout
from shieldkit.repair import RepairOutcome, repair, save_certified
from shieldkit.table import TableShield, stay_only

ISR = load_layout("isr")


class Killed(BaseException):
    """Stands for a SIGKILL at one step of ``save_certified`` (nothing after it runs)."""


def _kill(*args: object, **kwargs: object) -> None:
    raise Killed


@pytest.fixture(scope="module")
def two_repairs() -> tuple[RepairOutcome, RepairOutcome]:
    """Two certified repairs whose tables differ: of an allow-everything and a stay-only table."""
    allow = TableShield(ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool))
    first, second = (
        repair(allow, method="exhaustive"),
        repair(stay_only(ISR, 2), method="exhaustive"),
    )
    assert first.certified and second.certified
    return first, second


STEPS = {
    "moving the shield into place": (TableShield, "save"),
    "reading it back": (command, "load_for_verify"),
    "verifying it": (command, "verify_shield"),
    "writing the certificate": (cert_mod, "write_certificate"),
}


@pytest.mark.parametrize("step", STEPS)
def test_a_crash_at_any_step_of_a_repair_leaves_no_certificate_of_another_shield(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    two_repairs: tuple[RepairOutcome, RepairOutcome],
    step: str,
) -> None:
    first, second = two_repairs
    out = tmp_path / "repaired.json"
    _, cert = save_certified(first, out, "exhaustive")
    assert cert == cert_mod.default_certificate_path(out) and cert.is_file()
    old = out.read_bytes()
    owner, name = STEPS[step]
    monkeypatch.setattr(owner, name, _kill)
    with pytest.raises(Killed):
        save_certified(second, out, "exhaustive")
    monkeypatch.undo()
    assert out.is_file() and not list(tmp_path.glob(".*.tmp"))
    if cert.exists():
        assert cert_mod.hash_mismatch(cert_mod.load_certificate(cert), out) is None
    if step != "moving the shield into place":
        assert out.read_bytes() != old  # the new shield landed; the old certificate is gone
        assert not cert.exists()
