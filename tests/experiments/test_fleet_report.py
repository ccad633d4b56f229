"""experiments/fleet_report.py: the summary, tables and figures from run and eval files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments.fleet_report import TRAIN_MAP, aggregate, figures, main, summarize, tables


def _fake_runs(root: Path, seeds: tuple[int, ...]) -> None:
    """Run summaries and eval files as the trainer and ``evaluate`` write them."""
    for seed in seeds:
        for mode in ("shielded", "unshielded"):
            d = root / f"{mode}-s{seed}"
            d.mkdir(parents=True)
            cert = {"certified": True, "exceptions": 5} if mode == "shielded" else {}
            phases = {"rollout": 3.0, "shield_update": 1.0, "mappo_update": 2.0, "certify": 4.0}
            (d / "summary.json").write_text(
                json.dumps(
                    {
                        "agent_steps": 1000,
                        "train_seconds": 6.0,
                        "agent_steps_per_second": 166.0,
                        "phases": phases,
                        "peak_share": {"shield_update": 0.5, "mappo_update": 0.25},
                        "final": {"goals_per_agent_1000": 0.1},
                        "certification": cert,
                    }
                )
            )
            (d / "metrics.csv").write_text(
                "round,agent_steps,goals_per_agent_1000,collisions_per_agent_1000\n0,500,0.1,2\n"
                "1,1000,0.2,1\n"
            )
        rows = [
            {"map": TRAIN_MAP, "agents": 32, "variant": v, "agent_steps": 100, "collisions": c,
             "goals": 2 + seed, "throughput": 20.0 + 10 * seed, "stay_only_share": 0.5 * (v == "shielded"),
             "seconds": 1.0}
            for v, c in (("shielded", 0), ("unshielded", 7), ("rule", 0))
        ]  # fmt: skip
        (root / f"eval-s{seed}.json").write_text(
            json.dumps({"seed": seed, "maps": {TRAIN_MAP: {"certified": True}}, "deploy": rows,
                        "audit": None})
        )  # fmt: skip


def test_the_summary_aggregates_seeds_and_lists_what_is_missing(tmp_path: Path) -> None:
    _fake_runs(tmp_path, (0, 1))
    s = summarize(tmp_path)
    agg = aggregate(s["deploy"])
    assert agg[TRAIN_MAP, 32, "unshielded"]["collisions"] == 14
    assert agg[TRAIN_MAP, 32, "shielded"]["throughput"] == pytest.approx(25.0)
    assert agg[TRAIN_MAP, 32, "shielded"]["seeds"] == 2
    assert "training run shielded-s2" in s["not_measured"]
    assert "liveness audit (random policy) of seed 0" in s["not_measured"]
    assert "liveness audit (trained policy) of seed 0" in s["not_measured"]
    assert "share of matmul peak in the update steps" in s["not_measured"]
    assert "the kinds of the deployed policies' moves" in s["not_measured"]
    assert "the uniform random policy's throughput" in s["not_measured"]
    text = tables(s)
    assert "| shielded-s0 | 1,000 |" in text and "| 50.0 | 25.0 | True | 5 |" in text
    # Every variant has the same throughput per seed here: ratio 1 (within 10%), not above.
    (row,) = s["targets"]
    assert row["shielded_over_unshielded"] == pytest.approx(1.0) and row["within_10_percent"]
    assert row["per_seed_over_unshielded"] == [pytest.approx(1.0)] * 2 and not row["above_rule"]
    assert (
        "| warehouse-10-20-10-2-1 | 32 | shielded | 1.000 | 1.00, 1.00 | yes | 1.00 | no |" in text
    )


def test_the_report_writes_its_summary_and_both_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs, out = tmp_path / "runs", tmp_path / "out"
    _fake_runs(runs, (0,))
    assert main(["report", "--runs", str(runs), "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["deploy"]
    assert (out / "throughput.png").stat().st_size > 0
    assert (out / "training.png").stat().st_size > 0
    assert "| warehouse-10-20-10-2-1 | 32 | shielded |" in capsys.readouterr().out


def test_figures_without_deployments_still_draw_the_training_curves(tmp_path: Path) -> None:
    _fake_runs(tmp_path / "r", (0,))
    s = summarize(tmp_path / "r")
    s["deploy"] = []
    written = figures(s, tmp_path / "r", tmp_path / "o")
    assert [p.name for p in written] == ["training.png"]


def test_evaluating_a_seed_without_runs_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", "--seed", "0", "--runs", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")


def test_the_uniform_random_policy_baseline_counts_goals_on_both_maps() -> None:
    from experiments.fleet_report import UNSEEN_MAP, random_walk

    out = random_walk(agent_steps=2000, agents=4, seed=1)
    assert set(out) == {TRAIN_MAP, UNSEEN_MAP}
    for row in out.values():
        assert row["agent_steps"] >= 2000
        assert row["throughput"] == pytest.approx(1000 * row["goals"] / row["agent_steps"])


def test_the_update_share_is_a_fraction_of_a_peak_measured_alongside() -> None:
    from experiments.fleet_report import update_share

    out = update_share(reps=1)
    assert out["matmul_peak_flops"] > 0
    assert 0 < out["mappo_share"] and 0 < out["shield_share"]
    assert (
        out["mappo_step_flops"]
        == 2 * 3 * 2560 * 2 * (367 * 128 + 128 * 128) + 3 * 2 * 2560 * 128 * 6
    )


def test_the_move_kinds_are_averaged_over_seeds_with_the_range_of_safe_follows() -> None:
    from experiments.fleet_report import mean_move_kinds

    rows = [
        {"seed": s, "variant": "unshielded", "agents": 32, "moves_share": 0.9 + 0.02 * s,
         "follow_share": 0.01, "contested_share": 0.02, "stay_only_share": 0.0,
         "follow_safe_of_follow": 0.8 + 0.1 * s}
        for s in (0, 1)
    ]  # fmt: skip
    (row,) = mean_move_kinds(rows)
    assert row["seeds"] == 2 and row["moves_share"] == pytest.approx(0.91)
    assert row["follow_safe_of_follow"] == [pytest.approx(0.8), pytest.approx(0.9)]


def test_the_round_share_weighs_each_update_step_by_its_time() -> None:
    from experiments.fleet_report import update_phase_share

    share = {"matmul_peak_flops": 100.0, "mappo_step_flops": 60.0, "mappo_step_seconds": 1.0,
             "shield_step_flops": 10.0, "shield_step_seconds": 1.0}  # fmt: skip
    # 3 MAPPO steps (60% of peak) and 1 shield step (10%): 190 FLOPs in 4 s of a 100 FLOP/s peak.
    assert update_phase_share(share, 3, 1) == pytest.approx(190 / 4 / 100)


def test_an_arm_adds_its_own_summary_and_a_bad_arm_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs, tuned, out = tmp_path / "runs", tmp_path / "tuned", tmp_path / "out"
    _fake_runs(runs, (0,))
    _fake_runs(tuned, (0, 1))
    assert main(["report", "--runs", str(runs), "--out", str(out), "--arm", f"tuned={tuned}"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["arms"]["tuned"]["deploy"]) == 2 * len(summary["deploy"])
    assert "## arm tuned" in capsys.readouterr().out
    for bad in ("tuned", f"x={tmp_path / 'missing'}"):
        assert main(["report", "--runs", str(runs), "--out", str(out), "--arm", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ")
