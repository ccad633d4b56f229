"""``shieldkit experiment``: the grid runs, aggregates like the paper, resumes, and Ray agrees."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shieldkit.config import METHODS
from shieldkit.errors import ShieldkitError
from shieldkit.sweep import (
    DOMAINS,
    PAPER_METHODS,
    TrialResult,
    aggregate,
    compare_claims,
    final_value,
    make_specs,
    mean_se,
    run_experiment,
    smoothed_curve,
)

ISR_ONLY = [d for d in DOMAINS if d.name == "isr"]
TINY = ("--steps", "600")


def test_the_moving_window_averages_episodes_that_ended_inside_it() -> None:
    steps = np.array([100.0, 5_000.0, 12_000.0, 30_000.0])
    vals = np.array([1.0, 3.0, 5.0, 7.0])
    grid = np.array([5_000.0, 12_000.0, 20_000.0, 30_000.0])
    out = smoothed_curve(steps, vals, grid, window=10_000)
    assert out[0] == pytest.approx(2.0)  # episodes at 100 and 5,000
    assert out[1] == pytest.approx(4.0)  # 5,000 and 12,000 (100 is outside (2,000, 12,000])
    assert out[2] == pytest.approx(5.0)
    assert out[3] == pytest.approx(7.0)


def test_the_final_value_is_the_mean_over_the_last_tenth_of_training() -> None:
    steps = np.array([10.0, 50.0, 91.0, 100.0])
    assert final_value(steps, np.array([9.0, 9.0, 1.0, 3.0]), total=100.0) == pytest.approx(2.0)


def test_the_standard_error_uses_the_sample_deviation() -> None:
    m, se = mean_se([1.0, 2.0, 3.0])
    assert m == pytest.approx(2.0) and se == pytest.approx(1.0 / np.sqrt(3.0))


def test_claims_missing_domains_are_not_yet_tested() -> None:
    verdicts = {c: v for c, v, _ in compare_claims({})}
    assert set(verdicts.values()) == {"not yet tested at this scale"}


def _table(out: Path) -> dict[str, object]:
    summary = json.loads((out / "summary.json").read_text())
    return {
        f"{dom}/{m}": (
            e["unsafe"]["final_per_trial"],
            e["return"]["final_per_trial"],
            e["violating_states"],
        )
        for dom, methods in summary.items()
        for m, e in methods.items()
    }


TINY_GRID: dict[str, Any] = dict(
    trials=2,
    preset="ci",
    steps=int(TINY[1]),
    backend="local",
    workers=2,
    methods=("shielded", "unshielded"),
    domains=ISR_ONLY,
    progress=False,
)
"""ISR, shielded and unshielded, 2 trials of 600 ci steps on the local pool."""


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``TINY_GRID`` run once, for the tests that compare with it; copy it before changing it."""
    out = tmp_path_factory.mktemp("tiny") / "exp"
    run_experiment(out, **TINY_GRID)
    return out


def _shielded_rows(out: Path) -> dict[str, object]:
    return {k: v for k, v in _table(out).items() if k.endswith("/shielded")}


def test_a_tiny_grid_runs_aggregates_and_keeps_finished_trials(
    tiny_grid: Path, tmp_path: Path
) -> None:
    out = tmp_path / "exp"
    shutil.copytree(tiny_grid, out)
    results = [TrialResult(**json.loads(p.read_text())) for p in out.glob("runs/*/trial.json")]
    assert len(results) == 4 and all(r.exit_code == 0 for r in results)
    text = (out / "README.md").read_text()
    assert "| isr | shielded | 2 |" in text and "## The paper's claims, point by point" in text
    assert (out / "figure2.png").exists()
    shielded = [r for r in results if "shielded-" in r.name and "un" not in r.name]
    assert all(r.violating_states is not None for r in shielded)
    first = _table(out)
    stamp = (out / "runs" / "isr-shielded-s0" / "metrics.csv").stat().st_mtime_ns
    run_experiment(out, **TINY_GRID)
    assert (out / "runs" / "isr-shielded-s0" / "metrics.csv").stat().st_mtime_ns == stamp
    assert _table(out) == first
    (out / "runs" / "isr-unshielded-s1" / "trial.json").unlink()
    report, _ = run_experiment(out, **TINY_GRID, report_only=True)
    assert "| unfinished trials, left out | isr-unshielded-s1 |" in report.read_text()
    assert "| isr | unshielded | 1 |" in report.read_text()
    # Trials trained with another step count or preset are refused, never reused or reported.
    for change in ({"steps": 700}, {"preset": "quick", "steps": None}):
        with pytest.raises(ShieldkitError, match="was trained with"):
            run_experiment(out, **{**TINY_GRID, **change}, report_only=True)


@pytest.mark.slow  # 16 s; the trainer's own kill-and-resume tests (test_run_dir) run by default
def test_a_killed_experiment_resumes_to_the_uninterrupted_result(
    tiny_grid: Path, tmp_path: Path
) -> None:
    argv = [
        sys.executable,
        "-m",
        "shieldkit.cli",
        "experiment",
        "paper",
        "--trials",
        "2",
        "--preset",
        "ci",
        *TINY,
        "--domains",
        "isr",
        "--methods",
        "shielded",
        "--workers",
        "1",
        "--no-progress",
    ]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [*argv, "--out", str(killed)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 300
    while time.time() < deadline and not list(killed.glob("runs/*/trial.json")):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert list(killed.glob("runs/*/trial.json")), "no trial finished before the kill"
    # Exit 1 is the verdict "a verified shield fails", with the report written.
    assert subprocess.run([*argv, "--out", str(killed)], capture_output=True).returncode in (0, 1)
    # The same seeds give the same trials, whatever the number of workers.
    assert _table(killed) == _shielded_rows(tiny_grid)


@pytest.mark.ray
@pytest.mark.slow  # 18 s, most of it Ray's start-up; the local pool's table is tested by default
def test_the_ray_backend_gives_the_same_table_as_the_local_pool(
    tiny_grid: Path, tmp_path: Path
) -> None:
    pytest.importorskip("ray")
    ray_grid = {**TINY_GRID, "backend": "ray", "workers": None, "methods": ("shielded",)}
    run_experiment(tmp_path / "ray", **ray_grid)
    assert _table(tmp_path / "ray") == _shielded_rows(tiny_grid)


def test_specs_cover_every_domain_method_and_trial(tmp_path: Path) -> None:
    specs = make_specs(tmp_path, trials=3, preset="quick", steps=None)
    assert len(specs) == 36  # 3 domains x 4 methods (the paper's three and cegis) x 3 trials
    assert len({s.run_dir for s in specs}) == 36
    assert {s.method for s in specs} == set(METHODS) == {*PAPER_METHODS, "cegis"}
    assert aggregate([], []) == {}


def test_curves_average_across_trials_ignoring_empty_windows() -> None:
    from shieldkit.sweep import across_trials

    curves = np.array([[1.0, np.nan, np.nan], [3.0, 4.0, np.nan]])
    mean, se = across_trials(curves)
    assert mean[0] == pytest.approx(2.0) and se[0] == pytest.approx(1.0)
    assert mean[1] == pytest.approx(4.0) and se[1] == 0.0
    assert np.isnan(mean[2]) and se[2] == 0.0


def test_the_command_exits_1_naming_a_failing_trial_when_a_verified_shield_is_not_certified(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from shieldkit.sweep import TrialResult, experiment_exit_code

    ok = TrialResult("isr-shielded-s0", 0, 1.0, verified=True, violating_states=0)
    bad = TrialResult("isr-shielded-s1", 0, 1.0, verified=False, violating_states=3)
    unchecked = TrialResult("cramped_room-shielded-s0", 0, 1.0)
    assert experiment_exit_code([ok, unchecked]) == 0 and capsys.readouterr().out == ""
    assert experiment_exit_code([ok, bad, unchecked]) == 1
    assert capsys.readouterr().out == (
        "verdict: 1 of 2 verified shields fail (1), (2) or (3), e.g. isr-shielded-s1; "
        "the report is written\n"
    )


def test_the_summary_table_says_per_gridworld_trial_whether_it_is_certified() -> None:
    from shieldkit.sweep import summary_table

    stat = {"final_mean": 0.0, "final_se": 0.0}
    entry = {"trials": 3, "unsafe": stat, "return": stat}
    agg = {
        "isr": {"shielded": {**entry, "violating_states": [0, 4, None],
                             "verified": [True, False, None]}},
        "cramped_room": {"shielded": {**entry, "violating_states": [None] * 3,
                                      "verified": [None] * 3}},
    }  # fmt: skip
    lines = summary_table(agg).splitlines()
    assert lines[0].endswith("| certified (1)+(2)+(3) |")
    assert lines[2].endswith("| 0, 4, - | yes, no, - |") and lines[3].endswith("| n/a | n/a |")


def test_a_trial_trains_with_the_config_its_shieldkit_train_flags_give(tmp_path: Path) -> None:
    from shieldkit.cli import build_parser
    from shieldkit.train_command import config_from_args

    (spec,) = make_specs(tmp_path, 1, "ci", 600, ("cegis",), ISR_ONLY, ("mappo.lr=0.001",))
    argv = ["train", "gridworld", "--layout", "isr", "--agents", "2", "--method", "cegis"]
    argv += ["--preset", "ci", "--seed", "0", "--steps", "600", "--no-progress"]
    argv += ["--set", "mappo.lr=0.001"]
    assert spec.train_config() == config_from_args(build_parser().parse_args(argv))


def test_a_pool_worker_whose_experiment_process_is_gone_starts_no_further_trial(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from shieldkit import pool
    from shieldkit.sweep import trials

    spec = make_specs(tmp_path, 1, "ci", 600, ("shielded",), ISR_ONLY)[0]
    monkeypatch.setattr(pool, "_parent_pid", os.getppid() + 1)  # not this process's parent
    result = trials.run_trial(spec)
    assert result.exit_code == pool.ORPHANED_EXIT and not Path(spec.run_dir).exists()
    monkeypatch.setattr(pool, "_parent_pid", os.getppid())  # the parent is alive: it runs
    assert trials.run_trial(spec).exit_code == 0 and Path(spec.run_dir).exists()
