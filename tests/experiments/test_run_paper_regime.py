"""experiments/run_paper_regime.sh: the queue's trials, with a stand-in for ``shieldkit``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "experiments" / "run_paper_regime.sh"


def run_queue(tmp_path: Path, finished: list[tuple[str, str]], **env: str) -> list[list[str]]:
    """Run the queue with ``SHIELDKIT`` a script that records its arguments; returns one
    argument list per trial it would train."""
    log = tmp_path / "calls.jsonl"
    stub = tmp_path / "shieldkit"
    stub.write_text(
        f"#!{sys.executable}\nimport json, sys\n"
        f"open({str(log)!r}, 'a').write(json.dumps(sys.argv[1:]) + '\\n')\n"
    )
    stub.chmod(0o755)
    report = tmp_path / "report"
    report.mkdir()
    arms: dict[str, dict[str, list[dict[str, object]]]] = {}
    for arm, trial in finished:
        arms.setdefault(arm, {"trials": []})["trials"].append({"trial": trial, "finished": True})
    (report / "summary.json").write_text(json.dumps({"arms": arms}))
    result = subprocess.run(
        ["bash", str(SCRIPT)],
        env={
            **os.environ,
            "SHIELDKIT": str(stub),
            "PYTHON": sys.executable,
            "OUT": str(tmp_path / "runs"),
            "REPORT": str(report),
            **env,
        },
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def flag(args: list[str], name: str) -> str:
    return args[args.index(name) + 1]


def test_the_queue_skips_trials_the_committed_summary_has_finished(tmp_path: Path) -> None:
    calls = run_queue(
        tmp_path,
        [("combined", "isr-shielded-s0"), ("unshielded", "isr-unshielded-s1")],
        SEEDS="0 1",
        ONLY="combined unshielded",
    )
    trained = [(flag(c, "--method"), flag(c, "--seed"), Path(flag(c, "--out"))) for c in calls]
    assert [(m, s, o.parent.parent.name, o.name) for m, s, o in trained] == [
        ("unshielded", "0", "unshielded", "isr-unshielded-s0"),
        ("shielded", "1", "combined", "isr-shielded-s1"),
    ]


@pytest.mark.parametrize("arm", ["combined_centered", "penalty10", "reward_aug"])
def test_every_arm_trains_the_paper_preset_with_its_own_settings(tmp_path: Path, arm: str) -> None:
    (call,) = run_queue(tmp_path, [], SEEDS="0", ONLY=arm)
    assert flag(call, "--preset") == "paper" and flag(call, "--steps") == "500000"
    sets = [call[i + 1] for i, a in enumerate(call) if a == "--set"]
    wanted = {
        "combined_centered": {
            "shield.unsafe_fraction=0.5",
            "shield.stopgrad_denominator=false",
            "mappo.center_coef=0.01",
        },
        "penalty10": {"env.unsafe_reward=-10"},
        "reward_aug": set(),
    }[arm]
    assert set(sets) == wanted | {"torch_threads=1", "checkpoint_every=25000"}
    assert flag(call, "--method") == ("reward-aug" if arm == "reward_aug" else "shielded")


def test_the_queue_and_the_report_know_the_same_arms(tmp_path: Path) -> None:
    from experiments.paper_regime import ARMS

    calls = run_queue(tmp_path, [], SEEDS="0")
    assert sorted(Path(flag(c, "--out")).parent.parent.name for c in calls) == sorted(ARMS)
