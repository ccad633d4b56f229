"""experiments.certified_trials: one row per finished gridworld trial, a table from the rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments import certified_trials


def fake_trial(root: Path, name: str, certified: bool, unsafe_late: int) -> None:
    run = root / "runs" / name
    run.mkdir(parents=True)
    (run / "trial.json").write_text("{}")
    (run / "config.json").write_text(json.dumps({"total_steps": 1000}))
    violations = [] if certified else [{"positions": [[0, 1], [1, 1]], "joint_action": [2, 0]}]
    ver = {
        "constraint1": {"holds": certified, "violations": violations},
        "constraint2": {"holds": True, "empty": []},
        "liveness": {"holds": True, "deadlocked": []},
        "conservativeness": {"count": 900, "most_permissive": {"count": 807}},
    }
    (run / "verification.json").write_text(json.dumps(ver))
    rows = ["env_steps,return,unsafe_actions", "100,-50,3", f"950,80,{unsafe_late}", "1000,90,0"]
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")


def test_rows_count_only_the_last_tenth_and_the_table_regenerates_from_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fake_trial(tmp_path, "isr-cegis-s0", True, 0)
    fake_trial(tmp_path, "isr-shielded-s0", False, 2)
    (tmp_path / "runs" / "isr-cegis-s1").mkdir()  # unfinished: no trial.json
    out = tmp_path / "rows.json"
    assert certified_trials.main([str(tmp_path), str(out)]) == 0
    first = capsys.readouterr().out
    rows = json.loads(out.read_text())["rows"]
    assert [r["trial"] for r in rows] == ["isr-cegis-s0", "isr-shielded-s0"]
    assert rows[0]["certified"] and not rows[1]["certified"]
    assert rows[1]["violating_states"] == 1 and rows[1]["unsafe_last10"] == 2
    assert rows[0]["return_last10"] == pytest.approx(85.0)
    assert "- cegis: 1/1 certified" in first and "zero unsafe actions in the last 10%: 1/1" in first
    assert certified_trials.main(["--summary", str(out)]) == 0
    assert capsys.readouterr().out == first
