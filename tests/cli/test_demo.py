"""``shieldkit demo``: train, verify, repair, prove and report, ending certified."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shieldkit.cli import main


@pytest.mark.slow
def test_a_short_demo_ends_with_a_certified_repaired_shield_and_exit_zero(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "4000"]) == 0
    text = capsys.readouterr().out
    assert "verdict, repaired" in text and "CERTIFIED" in text
    after = json.loads((out / "repaired-verification.json").read_text())
    assert after["constraint1"]["holds"] and after["liveness"]["holds"]
    assert after["agreement"]["agree"]
    cert = out / "repaired.certificate.json"
    assert json.loads(cert.read_text())["verdict"] == "certified"
    assert main(["verify", str(out / "repaired.safetensors"), "--certificate", str(cert)]) == 0
    page = (out / "report" / "index.html").read_text()
    assert "learned (paper method)" in page and "repaired" in page and "Proofs" in page
