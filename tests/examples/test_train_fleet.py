"""examples/train_fleet.py end to end: a tiny fleet run ends with a certified shield."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

from shieldkit.fleet_train import deploy, load_policy
from shieldkit.shield_io import load_shield
from shieldkit.verify.compositional import map_layout, verify_compositional

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "train_fleet.py"


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("train_fleet", SCRIPT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _train(out: Path, *extra: str) -> int:
    code: int = _script().main(["--out", str(out), "--quiet", *extra])
    return code


def test_a_tiny_fleet_run_ends_with_a_shield_certified_for_every_k(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code = _train(
        out, "--map", "random-6-6-10", "--agents", "3", "--envs", "2", "--steps", "100",
        "--rollout-steps", "25", "--updates", "2", "--cegis-rounds", "0",
    )  # fmt: skip
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["certification"]["certified"] is True
    assert summary["agent_steps"] == 100 * 3
    # An independent re-check of the written file, as `shieldkit verify` would do it.
    shield = load_shield(out / "shield.safetensors")
    again = verify_compositional(shield, map_layout("random-6-6-10"), freeze_on_goal=True)
    assert again.certified
    policy, radius = load_policy(out / "policy.safetensors")
    run = deploy(policy, shield, "random-6-6-10", 8, 2000, seed=3, obs_radius=radius)  # type: ignore[arg-type]
    assert run.collisions == 0 and run.agent_steps >= 2000


def test_an_unshielded_fleet_run_writes_no_shield(tmp_path: Path) -> None:
    out = tmp_path / "plain"
    code = _train(
        out, "--map", "random-8-8-15", "--agents", "3", "--envs", "1", "--steps", "40",
        "--rollout-steps", "20", "--updates", "1", "--unshielded",
    )  # fmt: skip
    assert code == 0
    assert not (out / "shield.safetensors").exists()
    assert (out / "policy.safetensors").is_file()


@pytest.mark.parametrize(
    "flags",
    [
        ["--agents", "0"],
        ["--map", "no-such-map"],
        ["--map", "random-8-8-15", "--agents", "40"],
    ],
)
def test_a_bad_fleet_argument_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str]
) -> None:
    assert _train(tmp_path / "bad", *flags) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_a_small_warehouse_fleet_trains_certifies_and_runs_without_collisions(
    tmp_path: Path,
) -> None:
    out = tmp_path / "run"
    code = _train(
        out, "--map", "random-20-20-10", "--agents", "16", "--envs", "2", "--steps", "2000",
        "--rollout-steps", "100", "--updates", "4", "--cegis-rounds", "1",
    )  # fmt: skip
    assert code == 0
    shield = load_shield(out / "shield.safetensors")
    policy, radius = load_policy(out / "policy.safetensors")
    for k in (16, 60):
        run = deploy(policy, shield, "random-20-20-10", k, 20_000, seed=k, obs_radius=radius)  # type: ignore[arg-type]
        assert run.collisions == 0


def test_fine_tuning_inside_a_fixed_certified_shield_keeps_the_shield(tmp_path: Path) -> None:
    import numpy as np

    first, tuned = tmp_path / "run", tmp_path / "tuned"
    tiny = ("--map", "random-6-6-10", "--agents", "3", "--envs", "2", "--rollout-steps", "25")
    assert _train(first, *tiny, "--steps", "100", "--updates", "2", "--cegis-rounds", "0") == 0
    code = _train(
        tuned, *tiny, "--steps", "50", "--updates", "2",
        "--init-policy", str(first / "policy.safetensors"),
        "--fixed-shield", str(first / "shield.safetensors"),
    )  # fmt: skip
    assert code == 0
    cert = json.loads((tuned / "summary.json").read_text())["certification"]
    assert cert["certified"] is True and cert["fixed_shield"] is True
    before, after = (
        load_shield(first / "shield.safetensors"),
        load_shield(tuned / "shield.safetensors"),
    )
    codes = np.arange(4096, dtype=np.int64)
    assert np.array_equal(before.allowed_for_views(codes), after.allowed_for_views(codes))  # type: ignore[union-attr]
    old, _ = load_policy(first / "policy.safetensors")
    new, _ = load_policy(tuned / "policy.safetensors")
    assert any((a != b).any() for a, b in zip(old.parameters(), new.parameters(), strict=True))


def test_a_fixed_shield_that_is_not_a_local_shield_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.table import stay_only

    joint = tmp_path / "joint.json"
    stay_only("isr", 2).save(joint)
    code = _train(tmp_path / "out", "--map", "random-6-6-10", "--agents", "3", "--steps", "20",
                  "--rollout-steps", "10", "--fixed-shield", str(joint))  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a local-view shield" in err[0]


def test_a_fixed_shield_with_an_unshielded_run_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first = tmp_path / "run"
    tiny = ("--map", "random-6-6-10", "--agents", "3", "--envs", "1", "--rollout-steps", "10")
    assert _train(first, *tiny, "--steps", "20", "--updates", "1", "--cegis-rounds", "0") == 0
    code = _train(tmp_path / "out", *tiny, "--steps", "20", "--unshielded",
                  "--fixed-shield", str(first / "shield.safetensors"))  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs a shielded run" in err[0]
