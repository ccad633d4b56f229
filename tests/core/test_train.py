"""The trainer: run directory, metrics, determinism, kill-and-resume, non-finite stops."""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from shieldkit.config import CI, apply_overrides
from shieldkit.errors import NonFiniteError, ShieldkitError
from shieldkit.run_dir import metric_columns
from shieldkit.shield_io import load_shield
from shieldkit.train_command import make_trainer, train
from tests.core.cegis_fixtures import CEGIS, cegis_schedule, search_rows

SMALL = dataclasses.replace(CI, total_steps=1_200, checkpoint_every=400, progress=False)


def _rows(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_a_ci_run_writes_config_metrics_checkpoint_policy_and_shield(tmp_path: Path) -> None:
    result = train(SMALL, tmp_path)
    assert result.finished and result.env_steps >= SMALL.total_steps
    for name in ("config.json", "metrics.csv", "checkpoint.pt", "policy.safetensors"):
        assert (tmp_path / name).is_file()
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["mappo"]["clip"] == 0.1 and config["shield"]["network"]["hidden"] == [32, 32]
    rows = _rows(tmp_path)
    assert len(rows) == result.episodes > 0
    assert list(rows[0]) == metric_columns(2)
    steps = [int(r["env_steps"]) for r in rows]
    assert steps == sorted(steps) and [int(r["episode"]) for r in rows] == list(
        range(1, len(rows) + 1)
    )
    assert all(1 <= float(r["allowed_agent0"]) <= 5 for r in rows)
    assert rows[-1]["loss_ppo"] != "" and rows[-1]["shield_loss"] != ""
    shield = load_shield(tmp_path)
    assert shield.meta.env_id == "gridworld" and shield.meta.agents == 2
    weights = load_file(str(tmp_path / "policy.safetensors"))
    assert any(name.startswith("actors.") for name in weights)


def test_the_same_seed_gives_an_identical_metrics_file(tmp_path: Path) -> None:
    train(SMALL, tmp_path / "a")
    train(SMALL, tmp_path / "b")
    other = train(dataclasses.replace(SMALL, seed=1), tmp_path / "c")
    a = (tmp_path / "a" / "metrics.csv").read_bytes()
    assert a == (tmp_path / "b" / "metrics.csv").read_bytes()
    assert other.episodes > 0 and a != (tmp_path / "c" / "metrics.csv").read_bytes()


@pytest.mark.parametrize(
    ("method", "priority"), [("shielded", 0.0), ("shielded", 2.0), ("unshielded", 0.0)]
)
def test_a_killed_and_resumed_run_writes_the_same_metrics_as_an_uninterrupted_run(
    tmp_path: Path, method: str, priority: float
) -> None:
    cfg = dataclasses.replace(SMALL, method=method)
    if priority:
        cfg = apply_overrides(
            cfg, ["shield.unsafe_fraction=0.5", f"shield.unsafe_priority={priority}"]
        )
    train(cfg, tmp_path / "full")
    # Stop (as if killed) 200 steps after the checkpoint at 800 steps; then resume.
    stopped = train(dataclasses.replace(cfg, stop_at_steps=1_000), tmp_path / "cut")
    assert not stopped.finished
    with open(tmp_path / "cut" / "metrics.csv", "a") as fh:
        fh.write("12345,999,-1")  # a torn row, as a kill in the middle of a write leaves it
    resumed = train(cfg, tmp_path / "cut")
    assert resumed.resumed_from is not None and 400 <= resumed.resumed_from <= 1_000
    assert resumed.finished
    full = (tmp_path / "full" / "metrics.csv").read_bytes()
    assert full == (tmp_path / "cut" / "metrics.csv").read_bytes()
    a = load_file(str(tmp_path / "full" / "policy.safetensors"))
    b = load_file(str(tmp_path / "cut" / "policy.safetensors"))
    assert all(torch.equal(a[name], b[name]) for name in a)


def test_an_overcooked_run_resumes_to_the_same_metrics(tmp_path: Path) -> None:
    cfg = dataclasses.replace(SMALL, env="overcooked", total_steps=800, checkpoint_every=400)
    train(cfg, tmp_path / "full")
    train(dataclasses.replace(cfg, stop_at_steps=600), tmp_path / "cut")
    assert train(cfg, tmp_path / "cut").resumed_from == 400
    full = (tmp_path / "full" / "metrics.csv").read_bytes()
    assert full.count(b"\n") > 1 and full == (tmp_path / "cut" / "metrics.csv").read_bytes()


def test_env_overrides_parse_as_the_domains_config_fields_and_reach_the_environment(
    tmp_path: Path,
) -> None:
    cfg = apply_overrides(SMALL, ["env.unsafe_reward=-10", "env.terminate_on_unsafe=false"])
    assert cfg.env_config == {"unsafe_reward": -10.0, "terminate_on_unsafe": False}
    train(cfg, tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["env_config"] == {"unsafe_reward": -10.0, "terminate_on_unsafe": False}
    env_config = load_shield(tmp_path).meta.env_config
    assert env_config["unsafe_reward"] == -10.0 and env_config["terminate_on_unsafe"] is False
    cooked = apply_overrides(dataclasses.replace(SMALL, env="overcooked"), ["env.cook_time=5"])
    assert cooked.env_config == {"cook_time": 5}
    with pytest.raises(ShieldkitError, match="cook_time must be None or in"):
        apply_overrides(dataclasses.replace(SMALL, env="overcooked"), ["env.cook_time=0"])


@pytest.mark.parametrize(
    ("first", "then"),
    [
        (["env.unsafe_reward=-10"], ["env.unsafe_reward=-20"]),
        (["env.unsafe_reward=-10"], []),
        ([], ["env.unsafe_reward=-10"]),
    ],
)
def test_resuming_with_another_env_override_is_refused(
    tmp_path: Path, first: list[str], then: list[str]
) -> None:
    train(apply_overrides(dataclasses.replace(SMALL, stop_at_steps=500), first), tmp_path)
    with pytest.raises(ShieldkitError, match="env_config differ"):
        train(apply_overrides(SMALL, then), tmp_path)


def test_a_run_saved_before_env_overrides_existed_resumes_only_without_them() -> None:
    from shieldkit.run_dir import config_changes

    assert config_changes({"seed": 0}, {"seed": 0, "env_config": {}}) == []
    with_override = {"seed": 0, "env_config": {"unsafe_reward": -10.0}}
    assert config_changes({"seed": 0}, with_override) == ["env_config"]


def test_vectorized_shield_units_run_b_times_fewer_shield_rounds(tmp_path: Path) -> None:
    env_unit = make_trainer(SMALL, tmp_path / "env")
    vector = make_trainer(
        apply_overrides(SMALL, ["shield.update_unit=vector"]), tmp_path / "vector"
    )
    assert vector.shield_interval == SMALL.num_envs * env_unit.shield_interval
    assert env_unit.shield_interval == SMALL.shield.update_every


def test_resuming_with_another_config_is_refused(tmp_path: Path) -> None:
    train(dataclasses.replace(SMALL, stop_at_steps=500), tmp_path)
    with pytest.raises(ShieldkitError, match="another config"):
        train(dataclasses.replace(SMALL, seed=5), tmp_path)


def test_a_finished_run_can_be_extended_with_more_steps(tmp_path: Path) -> None:
    train(SMALL, tmp_path)
    longer = train(dataclasses.replace(SMALL, total_steps=1_600), tmp_path)
    assert longer.finished and longer.env_steps >= 1_600


def test_reward_augmentation_logs_the_environments_original_reward(tmp_path: Path) -> None:
    base = dataclasses.replace(SMALL, method="reward-aug", reward_aug_penalty=-1e6)
    train(base, tmp_path)
    rows = _rows(tmp_path)
    unsafe_returns = [float(r["return"]) for r in rows if int(r["unsafe_actions"]) > 0]
    assert unsafe_returns and min(unsafe_returns) > -1e5
    assert all(float(r["allowed_agent0"]) == 5 for r in rows)


def test_a_nan_in_training_stops_with_a_named_error_and_keeps_the_last_checkpoint(
    tmp_path: Path,
) -> None:
    cfg = dataclasses.replace(
        SMALL, total_steps=4_000, mappo=dataclasses.replace(SMALL.mappo, lr=1e30)
    )
    with pytest.raises(NonFiniteError, match=r"(logits|loss|values|gradient).* became (NaN|inf)"):
        train(cfg, tmp_path)
    assert (
        not (tmp_path / "checkpoint.pt").exists()
        or torch.load(tmp_path / "checkpoint.pt", weights_only=True)["env_steps"] < 4_000
    )


def test_checkpoints_load_with_weights_only(tmp_path: Path) -> None:
    train(SMALL, tmp_path)
    data = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert data["format"] == "shieldkit.checkpoint/1" and data["finished"] is True


def test_the_shielded_trainer_samples_only_actions_its_shield_allows(tmp_path: Path) -> None:
    trainer = make_trainer(SMALL, tmp_path)
    for _ in range(50):
        actions, _, mask = trainer._act()
        allowed = trainer.shield.allowed(trainer.obs)
        assert np.array_equal(mask, allowed)
        assert mask[np.arange(len(actions))[:, None], np.arange(2)[None, :], actions].all()
        trainer._step()


def test_progress_bar_writes_a_handful_of_redraws_when_stderr_is_a_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A log file gets a line every 30 s (plus the first and the last), not one per step:
    with a clock that makes every step last a second, the return/unsafe postfix is updated
    at every step, and it must not force a redraw each time."""
    clock = itertools.count(0.0, 1.0)
    monkeypatch.setattr(
        "shieldkit.train.time", types.SimpleNamespace(perf_counter=lambda: next(clock))
    )
    config = dataclasses.replace(SMALL, progress=True)
    train(config, tmp_path / "run")
    err = capsys.readouterr().err
    assert "shielded gridworld/isr" in err
    assert err.count("\r") <= 4


def test_a_killed_and_resumed_cegis_run_writes_the_same_metrics_searches_and_weights(
    tmp_path: Path,
) -> None:
    train(CEGIS, tmp_path / "full")
    train(dataclasses.replace(CEGIS, stop_at_steps=1_000), tmp_path / "cut")
    with open(tmp_path / "cut" / "counterexamples.csv", "a") as fh:
        fh.write("999,9")  # a torn row
    resumed = train(CEGIS, tmp_path / "cut")
    assert resumed.resumed_from == 800 and resumed.finished
    for name in ("metrics.csv", "counterexamples.csv"):
        full = (tmp_path / "full" / name).read_bytes()
        assert full == (tmp_path / "cut" / name).read_bytes(), name
    searches = search_rows(tmp_path / "full")
    train_rounds = [int(r["shield_round"]) for r in searches if r["phase"] == "train"]
    assert train_rounds == [0, 2, 4]
    final = [r for r in searches if r["phase"] == "final"]
    assert 1 <= len(final) <= 2 and all(int(r["shield_round"]) >= 6 for r in final)
    assert max(int(r["store_rows"]) for r in searches) == 300  # the store filled up
    for name in ("policy.safetensors", "shield.safetensors"):
        a = load_file(str(tmp_path / "full" / name))
        b = load_file(str(tmp_path / "cut" / name))
        assert all(torch.equal(a[key], b[key]) for key in a), name
    data = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)
    assert "counterexamples" in data


def test_a_three_agent_cegis_run_targets_the_colliding_agents_in_its_replay_draws(
    tmp_path: Path,
) -> None:
    trainer = make_trainer(dataclasses.replace(CEGIS, agents=3, total_steps=600), tmp_path / "k3")
    assert cegis_schedule(trainer).replay_targets is not None
    k2 = make_trainer(CEGIS, tmp_path / "k2")
    assert cegis_schedule(k2).replay_targets is None  # K = 2: every agent collides
    k2.close()
    trainer.run()
    assert search_rows(tmp_path / "k3")


def test_a_killed_and_resumed_run_that_acts_with_clean_shields_resumes_identically(
    tmp_path: Path,
) -> None:
    items = ["counterexamples.certify_rounds=3", "counterexamples.act_with_clean=true"]
    cfg = apply_overrides(CEGIS, items)
    train(cfg, tmp_path / "full")
    train(dataclasses.replace(cfg, stop_at_steps=1_000), tmp_path / "cut")
    assert train(cfg, tmp_path / "cut").resumed_from == 800
    for name in ("metrics.csv", "counterexamples.csv"):
        assert (tmp_path / "full" / name).read_bytes() == (tmp_path / "cut" / name).read_bytes()
    phases = {r["phase"] for r in search_rows(tmp_path / "full")}
    assert "certify" in phases


def test_a_cegis_run_records_its_counterexample_config_and_refuses_another_on_resume(
    tmp_path: Path,
) -> None:
    train(dataclasses.replace(CEGIS, stop_at_steps=500), tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["method"] == "cegis"
    assert saved["counterexamples"] == {
        "every": 2,
        "fraction": 0.25,
        "capacity": 300,
        "window": 500,
        "liveness": True,
        "deadlocks": 0,
        "permissive": 100,
        "final_rounds": 2,
        "balanced": False,
        "certify_rounds": 0,
        "certify_deadlocks": False,
        "act_with_clean": False,
        "final_repair": 0,
        "pose_configurations": 0,
        "min_margin": 0.001,
    }
    with pytest.raises(ShieldkitError, match=r"counterexamples\.every"):
        train(apply_overrides(CEGIS, ["counterexamples.every=3"]), tmp_path)


def test_cegis_with_the_search_off_trains_exactly_as_shielded(tmp_path: Path) -> None:
    off_items = ["counterexamples.every=0", "counterexamples.final_rounds=0"]
    train(apply_overrides(CEGIS, off_items), tmp_path / "off")
    train(dataclasses.replace(CEGIS, method="shielded"), tmp_path / "shielded")
    off = (tmp_path / "off" / "metrics.csv").read_bytes()
    assert off == (tmp_path / "shielded" / "metrics.csv").read_bytes()
    assert search_rows(tmp_path / "off") == []


def test_the_cegis_policy_is_masked_and_trained_with_the_shield_that_masked_each_step(
    tmp_path: Path,
) -> None:
    trainer = make_trainer(apply_overrides(CEGIS, ["counterexamples.every=1"]), tmp_path)
    expected = []
    changed = False
    for step in range(60):
        before = trainer.shield.allowed(trainer.obs)
        trainer._step()
        assert np.array_equal(trainer.segment["mask"][-1], before)
        expected.append(before)
        if step % 10 == 9:  # a shield round (with a search) between two steps
            trainer._shield_round()
            changed |= not np.array_equal(trainer.shield.allowed(trainer.obs), before)
    assert len(cegis_schedule(trainer).store) > 0
    # The MAPPO round reads exactly the recorded masks (PPO-Delta, entropy and L^US).
    assert all(np.array_equal(a, b) for a, b in zip(trainer.segment["mask"], expected))
    assert changed, "the shield rounds should have changed some decision"


def test_an_overcooked_cegis_run_searches_its_replay_window_and_resumes_identically(
    tmp_path: Path,
) -> None:
    cfg = dataclasses.replace(CEGIS, env="overcooked", total_steps=800, checkpoint_every=400)
    train(cfg, tmp_path / "full")
    train(dataclasses.replace(cfg, stop_at_steps=600), tmp_path / "cut")
    assert train(cfg, tmp_path / "cut").resumed_from == 400
    for name in ("metrics.csv", "counterexamples.csv"):
        assert (tmp_path / "full" / name).read_bytes() == (tmp_path / "cut" / name).read_bytes()
    searches = search_rows(tmp_path / "full")
    assert searches and all(int(r["states_searched"]) <= 500 for r in searches)
    assert all(int(r["deadlocked_states"]) == 0 for r in searches)  # no liveness search


def test_an_overcooked_cegis_run_with_posed_configurations_resumes_identically(
    tmp_path: Path,
) -> None:
    cx = dataclasses.replace(CEGIS.counterexamples, pose_configurations=2)
    cfg = dataclasses.replace(
        CEGIS, env="overcooked", total_steps=800, checkpoint_every=400, counterexamples=cx
    )
    train(cfg, tmp_path / "full")
    train(dataclasses.replace(cfg, stop_at_steps=600), tmp_path / "cut")
    assert train(cfg, tmp_path / "cut").resumed_from == 400
    for name in ("metrics.csv", "counterexamples.csv"):
        assert (tmp_path / "full" / name).read_bytes() == (tmp_path / "cut" / name).read_bytes()
    plain = dataclasses.replace(cfg, counterexamples=CEGIS.counterexamples)
    train(plain, tmp_path / "plain")
    posed_rows = sum(int(r["unsafe_rows"]) for r in search_rows(tmp_path / "full"))
    plain_rows = sum(int(r["unsafe_rows"]) for r in search_rows(tmp_path / "plain"))
    assert posed_rows > plain_rows


def test_the_progress_bar_total_is_the_steps_rounded_up_to_whole_batches(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = dataclasses.replace(SMALL, total_steps=1_001, progress=True)
    trainer = make_trainer(config, tmp_path / "run")
    bar = trainer._progress()
    bar.close()
    trainer.close()
    batches = -(-1_001 // config.num_envs)
    assert bar.total == batches * config.num_envs > 1_001
    assert train(config, tmp_path / "run").env_steps == bar.total


def test_the_diagnostics_log_the_policy_logit_level_beside_the_shields(tmp_path: Path) -> None:
    from shieldkit.mappo import POLICY_LEVEL_COLUMNS
    from shieldkit.shield_losses import DIAGNOSTIC_COLUMNS

    train(SMALL, tmp_path)
    with open(tmp_path / "shield_diagnostics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and list(rows[0]) == [
        "env_steps",
        "shield_round",
        *DIAGNOSTIC_COLUMNS,
        *POLICY_LEVEL_COLUMNS,
    ]
    for row in rows:
        assert float(row["policy_level_p01"]) <= float(row["policy_level_p50"])


def test_a_diagnostics_log_begun_by_an_older_shieldkit_keeps_its_own_columns(
    tmp_path: Path,
) -> None:
    from shieldkit.train import open_diagnostics

    old = "env_steps,shield_round,unsafe_held,false_safe_held\n1008,0,3,1\n"
    path = tmp_path / "shield_diagnostics.csv"
    path.write_text(old)
    log, columns = open_diagnostics(path)
    log.write("2016,10,4,0.5\n")
    log.close()
    assert columns == ("env_steps", "shield_round", "unsafe_held", "false_safe_held")
    assert path.read_text() == old + "2016,10,4,0.5\n"
    path.write_text("step,loss\n1,2\n")
    with pytest.raises(ShieldkitError, match="not a shieldkit diagnostics log"):
        open_diagnostics(path)
