"""``experiments.make_report``: the report drawn from run directories is the one drawn from the
``summary.json`` it writes, so a committed report regenerates without its runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments.make_report import main

REPORTS = Path(__file__).resolve().parents[2] / "reports"


def write_run(run: Path, seed: int, total: int = 20_000) -> None:
    """A run directory with a config.json and a metrics.csv of 100 episodes."""
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"total_steps": total, "num_envs": 2}))
    rows = ["env_steps,episode,return,length,unsafe_actions,allowed_agent0,allowed_agent1"]
    for episode in range(1, 101):
        unsafe = (episode + seed) % 7 == 0
        rows.append(f"{episode * 200},{episode},{episode - 50 + seed},20,{int(unsafe)},5,4")
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")


@pytest.fixture
def runs_root(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    for method in ("shielded", "unshielded"):
        for seed in (0, 1):
            write_run(root / "isr" / f"{method}-seed{seed}", seed)
    return root


def test_the_report_from_the_summary_equals_the_report_from_the_runs(
    runs_root: Path, tmp_path: Path
) -> None:
    from_runs, from_summary = tmp_path / "from_runs", tmp_path / "from_summary"
    assert main([str(runs_root), str(from_runs)]) == 0
    assert main(["--summary", str(from_runs / "summary.json"), str(from_summary)]) == 0
    for name in ("results.md", "isr_curves.png"):
        assert (from_summary / name).read_bytes() == (from_runs / name).read_bytes()


def test_the_results_table_has_one_row_per_run_and_one_aggregate_per_method(
    runs_root: Path, tmp_path: Path
) -> None:
    main([str(runs_root), str(tmp_path / "out")])
    lines = (tmp_path / "out" / "results.md").read_text().splitlines()
    assert sum(line.startswith("| shielded-seed") for line in lines) == 2
    assert any(line.startswith("| shielded | 2 | ") for line in lines)
    assert any(line.startswith("| unshielded | 2 | ") for line in lines)


def test_a_run_short_of_its_total_is_marked_unfinished(tmp_path: Path) -> None:
    write_run(tmp_path / "runs" / "isr" / "shielded-seed0", 0, total=100_000)
    main([str(tmp_path / "runs"), str(tmp_path / "out")])
    text = (tmp_path / "out" / "results.md").read_text()
    assert "| shielded-seed0 (unfinished) |" in text


def test_giving_both_runs_and_a_summary_is_a_usage_error(runs_root: Path, tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        main([str(runs_root), str(tmp_path), "--summary", str(tmp_path / "summary.json")])


def test_the_committed_training_report_regenerates_from_its_summary(tmp_path: Path) -> None:
    report = REPORTS / "training_v6"
    main(["--summary", str(report / "summary.json"), str(tmp_path)])
    assert (tmp_path / "results.md").read_text() == (report / "results.md").read_text()
    assert {p.name for p in tmp_path.glob("*.png")} == {"isr_curves.png", "cramped_room_curves.png"}
