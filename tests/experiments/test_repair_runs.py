"""experiments.repair_runs: repairs each run's shield and tabulates it from the summary alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from experiments import repair_runs
from shieldkit.envs.gridworld import load_layout
from shieldkit.table import TableShield

ISR = load_layout("isr")


def test_a_run_whose_shield_allows_everything_is_repaired_and_tabulated(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "leaky"
    run.mkdir(parents=True)
    everything = TableShield(
        ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool)
    )
    # A table shield stands in for the run's shield file: load_shield reads either.
    (run / "shield.safetensors").write_text(json.dumps(everything.to_json()))
    out = tmp_path / "report"
    code = repair_runs.main([str(out), str(run), "--shields", str(tmp_path / "repaired")])
    assert code == 0
    (row,) = json.loads((out / "summary.json").read_text())["rows"]
    assert row["certified"] and row["before_violations"] == 662 and row["before_states"] == 217
    assert row["after_blocked"] == row["most_permissive"] == 807
    assert (tmp_path / "repaired" / "runs-leaky" / "repair.json").is_file()
    first = (out / "repair_table.md").read_text()
    assert "1 of 1 certified." in first
    (out / "repair_table.md").unlink()
    assert repair_runs.main(["--summary", str(out / "summary.json"), str(out)]) == 0
    assert (out / "repair_table.md").read_text() == first
