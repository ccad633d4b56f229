"""experiments.certified_trials: one row per finished gridworld trial, a table from the rows."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from experiments import certified_trials


def fake_trial(
    root: Path, name: str, certified: bool, unsafe_late: int, allowed: bool = False
) -> None:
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
    if allowed:  # the masking shield's allowed actions per step, per agent
        extra = [",allowed_agent0,allowed_agent1", ",6,6", ",5,1", ",6,1"]
        rows = [r + e for r, e in zip(rows, extra)]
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
    methods = json.loads(out.read_text())["methods"]
    assert methods["cegis"]["certified"] == 1 and methods["shielded"]["unsafe_last10"] == [2]
    assert rows[0]["certified"] and not rows[1]["certified"]
    assert rows[1]["violating_states"] == 1 and rows[1]["unsafe_last10"] == 2
    assert rows[0]["return_last10"] == pytest.approx(85.0)
    assert "- cegis: 1/1 certified" in first and "zero unsafe actions in the last 10%: 1/1" in first
    assert certified_trials.main(["--summary", str(out)]) == 0
    assert capsys.readouterr().out == first


def test_episode_rows_average_the_last_tenth_per_episode_and_regenerate_the_same_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for seed, late in ((0, 0), (1, 2)):
        fake_trial(tmp_path, f"cramped_room-cegis-s{seed}", True, late, allowed=True)
    fake_trial(tmp_path, "cramped_room-unshielded-s0", True, 6)
    out = tmp_path / "rows.json"
    assert certified_trials.main(["--episodes", str(tmp_path), str(out)]) == 0
    first = capsys.readouterr().out
    rows = json.loads(out.read_text())["rows"]
    s1 = next(r for r in rows if r["trial"] == "cramped_room-cegis-s1")
    assert s1["episodes_last10"] == 2 and s1["unsafe_per_episode_last10"] == 1.0
    assert s1["return_last10"] == 85.0 and s1["domain"] == "cramped_room"
    assert s1["allowed_last10"] == [5.5, 1.0]
    assert "| 5.50 / 1.00 |" in first
    methods = json.loads(out.read_text())["methods"]
    assert methods["cramped_room cegis"]["unsafe_per_episode_last10"] == [0.0, 1.0]
    assert methods["cramped_room unshielded"]["trials"] == 1
    assert "cramped_room cegis (2 trials): unsafe actions per episode 0.500 ± 0.500" in first
    assert certified_trials.main(["--episodes", "--summary", str(out)]) == 0
    assert capsys.readouterr().out == first


def test_an_overcooked_trial_with_a_shield_gets_the_position_audit_of_its_final_shield(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.config import preset_config
    from shieldkit.train_command import run_training

    run = tmp_path / "runs" / "cramped_room-shielded-s0"
    config = dataclasses.replace(preset_config("ci", "overcooked"), total_steps=200)
    assert run_training(config, run) == 0
    (run / "trial.json").write_text("{}")
    out = tmp_path / "rows.json"
    assert certified_trials.main(["--episodes", str(tmp_path), str(out)]) == 0
    row = json.loads(out.read_text())["rows"][0]
    audit = row["position_audit"]
    assert audit["states"] > 0
    assert 0 <= audit["violating_states"] <= audit["states"]
    assert audit["allowed_unsafe"] >= audit["violating_states"]
    assert f"of {audit['states']:,} |" in capsys.readouterr().out
