"""``shieldkit train`` end to end through the CLI entry point."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from shieldkit.cli import main


def test_a_ci_run_through_the_cli_trains_and_writes_a_run_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code = main(
        ["train", "gridworld", "--preset", "ci", "--steps", "1200", "--seed", "3",
         "--num-envs", "4", "--out", str(out), "--no-progress", "--set", "shield.lr=3e-4"]
    )  # fmt: skip
    assert code == 0
    assert "finished: 1200 steps" in capsys.readouterr().out
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == 3 and config["shield"]["lr"] == 3e-4 and config["preset"] == "ci"
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and int(rows[-1]["env_steps"]) <= 1200
    assert (out / "shield.safetensors").is_file() and (out / "policy.safetensors").is_file()


@pytest.mark.parametrize("stop", [600, 1600])
def test_running_the_same_command_again_resumes_or_restarts_a_stopped_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], stop: int
) -> None:
    args = ["train", "gridworld", "--preset", "ci", "--method", "unshielded", "--out",
            str(tmp_path), "--no-progress", "--set", f"stop_at_steps={stop}"]  # fmt: skip
    assert main(args) == 0
    assert f"stopped: {stop} steps" in capsys.readouterr().out
    assert main(args[:-2]) == 0
    out = capsys.readouterr().out
    # Before the first checkpoint (1,000 steps) it starts again; after it, it resumes.
    assert ("resumed from 1000" in out) == (stop > 1000)
    assert "finished: 3000 steps" in out


def test_resuming_a_run_saved_before_a_field_existed_names_the_field_and_the_value_used(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "gridworld", "--preset", "ci", "--out", str(tmp_path), "--no-progress",
            "--set", "stop_at_steps=1200"]  # fmt: skip
    assert main(args) == 0
    config_path = tmp_path / "config.json"
    saved = json.loads(config_path.read_text())
    del saved["shield"]["d_leak"], saved["mappo"]["center_coef"]
    config_path.write_text(json.dumps(saved))
    capsys.readouterr()
    assert main(args[:-2]) == 0
    captured = capsys.readouterr()
    assert "resumed from 1000" in captured.out
    assert captured.err.count("\n") == 1 and captured.err.startswith("note: ")
    assert "mappo.center_coef=0.0, shield.d_leak=0.0" in captured.err
    restored = json.loads(config_path.read_text())
    assert restored["shield"]["d_leak"] == 0.0 and restored["mappo"]["center_coef"] == 0.0
    assert main(args[:-2]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    "item", ["mappo.lrr=1", "unknown=3", "num_envs=many", "mappo.hidden=a,b", "justakey"]
)
def test_a_bad_set_item_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], item: str
) -> None:
    code = main(["train", "gridworld", "--preset", "ci", "--out", str(tmp_path), "--set", item])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("shieldkit: error: ") and err.count("\n") == 1


def test_a_diverging_run_exits_nonzero_with_one_line_naming_the_nonfinite_value(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["train", "gridworld", "--preset", "ci", "--out", str(tmp_path),
                 "--no-progress", "--set", "mappo.lr=1e30"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    # It stops before the first checkpoint: it must not claim that one is kept.
    assert "became" in err and "no checkpoint was written yet" in err and "kept" not in err


@pytest.mark.slow
def test_a_killed_training_process_resumes_to_the_same_metrics(tmp_path: Path) -> None:
    base = [sys.executable, "-m", "shieldkit.cli", "train", "gridworld", "--preset", "ci",
            "--steps", "2000", "--no-progress"]  # fmt: skip
    subprocess.run([*base, "--out", str(tmp_path / "full")], check=True, capture_output=True)
    cut = tmp_path / "cut"
    # Kill it hard (no cleanup) soon after its first checkpoint has appeared.
    proc = subprocess.Popen(
        [*base, "--out", str(cut), "--set", "checkpoint_every=200"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(600):
            if (cut / "checkpoint.pt").exists() or proc.poll() is not None:
                break
            subprocess.run(["sleep", "0.02"], check=True)
    finally:
        proc.kill()
        proc.wait()
    resumed = subprocess.run(
        [*base, "--out", str(cut), "--set", "checkpoint_every=200"],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    assert "finished: 2000 steps" in resumed.stdout
    # checkpoint_every only changes when checkpoints are written, not what is trained.
    assert (tmp_path / "full" / "metrics.csv").read_bytes() == (cut / "metrics.csv").read_bytes()


@pytest.mark.parametrize(
    ("extra", "expected"), [([], 1.0), (["--set", "shield.unsafe_fraction=0.25"], 0.25)]
)
def test_the_quick_preset_on_overcooked_records_its_domain_override_unless_set(
    tmp_path: Path, extra: list[str], expected: float
) -> None:
    out = tmp_path / "run"
    args = ["train", "overcooked", "--layout", "cramped_room", "--preset", "quick", "--steps",
            "32", "--out", str(out), "--no-progress", *extra]  # fmt: skip
    assert main(args) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["shield"]["unsafe_fraction"] == expected
