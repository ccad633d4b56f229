"""experiments.paper_regime: the ablation's summary and table, from runs and from the summary."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from experiments import paper_regime
from experiments.make_report import load_run, smooth
from shieldkit.config import CI, apply_overrides
from shieldkit.train_command import train


@pytest.fixture(scope="module")
def runs_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("paper_regime")
    base = apply_overrides(
        dataclasses.replace(CI, total_steps=1_200, checkpoint_every=400, progress=False),
        ["shield.update_every=100"],
    )
    train(base, root / "as_is" / "runs" / "isr-shielded-s0")
    penalty = apply_overrides(base, ["env.unsafe_reward=-10"])
    train(
        dataclasses.replace(penalty, stop_at_steps=800),
        root / "penalty10" / "runs" / "isr-shielded-s0",
    )
    train(
        dataclasses.replace(base, method="unshielded"),
        root / "unshielded" / "runs" / "isr-unshielded-s0",
    )
    return root


def test_every_arm_with_a_trial_is_summarized_finished_or_not(runs_root: Path) -> None:
    summary = paper_regime.summarize(runs_root)
    assert list(summary["arms"]) == ["as_is", "penalty10", "unshielded"]
    running = summary["arms"]["penalty10"]["trials"][0]
    assert not running["finished"] and running["steps_done"] == 800
    assert running["violating_states"] is not None and running["last_diagnostics"]
    assert "(unfinished)" in paper_regime.table(summary)
    # finished means trained to its total, however it was started (train or experiment)
    assert summary["arms"]["as_is"]["trials"][0]["finished"]


def test_the_actor_logit_level_is_read_from_the_latest_policy(runs_root: Path) -> None:
    trial = paper_regime.summarize(runs_root)["arms"]["as_is"]["trials"][0]
    level = trial["policy_logits"]
    assert level is not None and all(math.isfinite(v) for v in level.values())
    assert level["mean_p1"] <= level["mean_p50"] and level["spread_p50"] >= 0


def test_a_baseline_trial_has_no_shield_to_verify_but_its_policy_is_read(runs_root: Path) -> None:
    trial = paper_regime.summarize(runs_root)["arms"]["unshielded"]["trials"][0]
    assert trial["trial"] == "isr-unshielded-s0" and trial["finished"]
    assert trial["violating_states"] is None and trial["policy_logits"] is not None


def test_the_queue_is_told_which_trials_the_summary_has_finished(
    runs_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps(paper_regime.summarize(runs_root)))
    assert paper_regime.main(["--list-finished", str(summary)]) == 0
    assert capsys.readouterr().out.split() == [
        "as_is/isr-shielded-s0",
        "unshielded/isr-unshielded-s0",
    ]


def test_merging_keeps_committed_trials_the_runs_lack_or_have_trained_less_far(
    runs_root: Path,
) -> None:
    fresh = paper_regime.summarize(runs_root)
    ahead = dict(fresh["arms"]["penalty10"]["trials"][0], steps_done=10**6, trial="isr-shielded-s0")
    gone = dict(fresh["arms"]["as_is"]["trials"][0], trial="isr-shielded-s1")
    previous = {
        "arms": {
            "penalty10": {"meaning": "old words", "trials": [ahead]},
            "as_is": {"meaning": "old words", "trials": [gone]},
            "combined": {"meaning": "old words", "trials": [gone]},
        }
    }
    merged = paper_regime.merge(fresh, previous)
    assert list(merged["arms"]) == ["as_is", "penalty10", "combined", "unshielded"]  # ARMS order
    assert [t["trial"] for t in merged["arms"]["as_is"]["trials"]] == [
        "isr-shielded-s0",
        "isr-shielded-s1",
    ]
    assert merged["arms"]["penalty10"]["trials"] == [ahead]  # the runs' trial is behind
    assert merged["arms"]["combined"]["meaning"] == paper_regime.ARMS["combined"]
    assert paper_regime.merge(fresh, {}) == fresh


def test_returns_are_compared_under_the_papers_collision_reward(runs_root: Path) -> None:
    trial = paper_regime.summarize(runs_root)["arms"]["penalty10"]["trials"][0]
    data = load_run(runs_root / "penalty10" / "runs" / "isr-shielded-s0")
    held = data["steps"] <= 800  # up to the checkpoint
    last = held & (data["steps"] >= 0.9 * 800)
    paper = data["return"] - 90.0 * data["unsafe"]
    assert data["unsafe"][held].sum() > 0  # the shift matters
    assert trial["paper_return_last10"] == pytest.approx(paper[last].mean())
    grid = np.asarray(trial["curves"]["steps"])
    assert np.allclose(
        trial["curves"]["return"], smooth(data["steps"][held], paper[held], grid), equal_nan=True
    )
    assert trial["return_last10"] == pytest.approx(data["return"][last].mean())


def test_the_committed_summary_regenerates_the_same_table_and_figure(
    runs_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert paper_regime.main([str(runs_root), str(tmp_path / "a")]) == 0
    first = capsys.readouterr().out
    summary = tmp_path / "a" / "summary.json"
    assert paper_regime.main(["--summary", str(summary), str(tmp_path / "b")]) == 0
    assert capsys.readouterr().out == first
    assert (tmp_path / "b" / "curves.png").stat().st_size > 10_000
    assert np.isfinite(
        json.loads(summary.read_text())["arms"]["as_is"]["trials"][0]["return_last10"]
    )


def test_the_false_safe_projection_extends_the_second_half_to_zero_or_says_never() -> None:
    steps = [float(x) for x in range(0, 100_001, 10_000)]
    falling = {"env_steps": steps, "false_safe_held": [1.0 - x / 200_000 for x in steps]}
    trend = paper_regime.false_safe_projection(falling)
    assert trend is not None
    assert trend["slope_per_1e5"] == pytest.approx(-0.5)
    assert trend["steps_to_zero"] == pytest.approx(200_000)
    flat = {"env_steps": steps, "false_safe_held": [0.9] * len(steps)}
    assert math.isinf(paper_regime.false_safe_projection(flat)["steps_to_zero"])  # type: ignore[index]
    assert (
        paper_regime.false_safe_projection({"env_steps": steps[:3], "false_safe_held": [1.0] * 3})
        is None
    )


def report_readme(folder: Path, text: str) -> Path:
    """A report folder whose README.md holds ``text``; returns the README's path."""
    folder.mkdir()
    (folder / "README.md").write_text(text)
    return folder / "README.md"


def test_the_report_readme_gets_the_new_table_between_its_markers(
    runs_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report"
    before, after = "# Report\n\ntext before\n", "\ntext after\n"
    old = f"{paper_regime.TABLE_BEGIN}\n| old | table |\n{paper_regime.TABLE_END}"
    readme = report_readme(out, before + old + after)
    assert paper_regime.main([str(runs_root), str(out)]) == 0
    printed = capsys.readouterr().out.strip()
    assert readme.read_text() == (
        f"{before}{paper_regime.TABLE_BEGIN}\n\n{printed}\n\n{paper_regime.TABLE_END}{after}"
    )
    assert paper_regime.main(["--summary", str(out / "summary.json"), str(out)]) == 0
    assert readme.read_text().count("| arm | trial |") == 1  # replaced, not appended


def test_a_readme_with_a_broken_marker_pair_is_left_unchanged(
    runs_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report"
    broken = f"# Report\n{paper_regime.TABLE_BEGIN}\n| old | table |\n"  # no end marker
    readme = report_readme(out, broken)
    assert paper_regime.main([str(runs_root), str(out)]) == 2
    assert "README is unchanged" in capsys.readouterr().err
    assert readme.read_text() == broken
    assert (out / "summary.json").exists()  # the summary is still written
