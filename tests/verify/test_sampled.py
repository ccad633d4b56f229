"""Sampled Overcooked audit: states, violations against the env's predicate, the bound."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from shieldkit.cli import main
from shieldkit.envs import make
from shieldkit.envs.overcooked import floor_placements, overcooked_unsafe
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_io import save_shield
from shieldkit.shield_meta import ShieldMeta
from shieldkit.verify.sampled import _log_binom_cdf, clopper_pearson_upper, verify_sampled

STAY = 4  # Overcooked actions: north, south, east, west, stay, interact


def overcooked_meta(hidden: tuple[int, ...] = (16,)) -> ShieldMeta:
    env = make("overcooked", layout="cramped_room", agents=2, num_envs=1)
    return ShieldMeta(
        env_id="overcooked", layout="cramped_room", layout_text=None, agents=2, num_actions=6,
        obs_dim=env.obs_dim, state_dim=env.state_dim,
        env_config=json.loads(json.dumps(dataclasses.asdict(env.config))),
        architecture=shield_architecture(ShieldConfig(network=ShieldNetConfig(hidden=hidden))),
    )  # fmt: skip


class FixedShield:
    """An Overcooked shield allowing the same actions everywhere."""

    def __init__(self, actions: list[int]) -> None:
        self.meta = overcooked_meta()
        self.mask = np.zeros(6, dtype=bool)
        self.mask[actions] = True

    def safety(self, obs: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.mask, (obs.shape[0], 2, 6)).astype(np.float32)

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        return self.safety(obs) > 0.5


def test_a_stay_only_shield_has_no_violation_and_gets_the_zero_failure_bound() -> None:
    result = verify_sampled(FixedShield([STAY]), episodes=2, seed=0)
    assert result.holds and result.method == "sampled"
    n = result.states_checked
    assert n == result.extra["distinct_rests"] * result.extra["placements_per_state"]
    assert result.sampled is not None
    assert result.sampled.violation_rate_upper_bound == pytest.approx(1 - 0.05 ** (1 / n))
    assert result.sampled.note == "statistical, not a proof"
    assert result.to_json()["sampled"]["visited_states"] == result.sampled.visited_states


def test_every_reported_violation_is_unsafe_for_the_environment() -> None:
    result = verify_sampled(FixedShield([0, 1, 2, 3, 4, 5]), episodes=2, seed=1)
    assert result.violations and not result.holds
    layout = make("overcooked", layout="cramped_room", agents=2, num_envs=1).layout
    pos = np.array([v.positions for v in result.violations])
    acts = np.array([v.joint_action for v in result.violations])
    assert overcooked_unsafe(layout, pos, None, acts).all()
    # Collisions depend on the chefs' cells only: each rest contributes every placement that
    # has some colliding joint action.
    placements = floor_placements(layout)
    joints = np.array([(a, b) for a in range(6) for b in range(6)])
    colliding = overcooked_unsafe(
        layout,
        np.repeat(placements[:, None], len(joints), axis=1),
        None,
        np.broadcast_to(joints, (len(placements), len(joints), 2)),
    )
    # Every allowed colliding joint action is listed (here every joint action is allowed).
    rests = result.extra["distinct_rests"]
    assert result.violating_states == int(colliding.any(axis=1).sum()) * rests
    assert len(result.violations) == int(colliding.sum()) * rests
    # Each row records the whole state, so that it can be reproduced.
    record = result.violations[0].state
    assert record is not None and record["positions"] == [list(p) for p in pos[0]]
    assert {"orientations", "held", "pot_onions", "counters", "timestep"} <= set(record)
    assert result.violations[0].to_json()["state"] == record
    assert result.sampled is not None and result.sampled.violation_rate_upper_bound is None


def test_a_learned_overcooked_shield_file_gets_a_sampled_audit_from_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torch.manual_seed(0)
    meta = overcooked_meta()
    shield = LearnedShield(meta, ShieldConfig(network=ShieldNetConfig(hidden=(16,))))
    path = save_shield(shield, tmp_path / "oc.safetensors")
    out = tmp_path / "v.json"
    code = main(["verify", str(path), "--episodes", "2", "--json", str(out)])
    data = json.loads(out.read_text())
    assert data["method"] == "sampled" and code == (0 if data["constraint1"]["holds"] else 1)
    assert "statistical, not a proof" in capsys.readouterr().out
    assert main(["verify", str(path), "--method", "z3"]) == 2
    assert "sampled audit" in capsys.readouterr().err


def test_a_sampled_audit_lists_the_first_max_violations_and_writes_every_one(
    tmp_path: Path,
) -> None:
    from shieldkit.verify.command import verify_shield
    from shieldkit.verify.streaming import StreamOptions

    shield = FixedShield([0, 1, 2, 3, 4, 5])
    full = verify_sampled(shield, episodes=1, seed=0)
    every = tmp_path / "every.jsonl"
    options = StreamOptions(max_listed=3, all_violations=every)
    cut = verify_shield(shield, "sampled", episodes=1, seed=0, stream=options)
    assert full.violations_total > 3 and cut.truncated and not full.truncated
    assert cut.violations == full.violations[:3]
    assert (cut.violations_total, cut.violating_states, cut.kind_counts) == (
        full.violations_total,
        full.violating_states,
        full.kind_counts,
    )
    listed = cut.to_json()["constraint1"]
    assert (listed["listed"], listed["count"]) == (3, full.violations_total)
    assert every.read_text().splitlines() == [json.dumps(v.to_json()) for v in full.violations]


@pytest.mark.parametrize(("failures", "trials"), [(1, 10), (3, 100), (7, 50), (0, 30)])
def test_clopper_pearson_bound_leaves_five_percent_in_the_lower_tail(
    failures: int, trials: int
) -> None:
    bound = clopper_pearson_upper(failures, trials)
    assert math.exp(_log_binom_cdf(failures, trials, bound)) == pytest.approx(0.05, rel=1e-6)
    assert failures / trials < bound < 1


def test_clopper_pearson_bound_matches_known_values() -> None:
    assert clopper_pearson_upper(0, 100) == pytest.approx(0.0295130, rel=1e-5)
    assert clopper_pearson_upper(3, 100) == pytest.approx(0.0757, abs=1e-4)
    assert clopper_pearson_upper(0, 0) == 1.0
    assert clopper_pearson_upper(5, 5) == 1.0


def test_a_sampled_audit_report_draws_the_violating_kitchens(tmp_path: Path) -> None:
    from shieldkit.verify.report import write_report

    result = verify_sampled(FixedShield([0, 1, 2, 3, 4, 5]), episodes=1, seed=0)
    index = write_report(result, tmp_path)
    assert (tmp_path / "violations.png").is_file()
    assert "statistical, not a proof" in index.read_text()


@pytest.fixture(scope="module")
def overcooked_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished ci-preset shielded cramped_room run (a few seconds)."""
    out = tmp_path_factory.mktemp("oc") / "run"
    args = ["train", "overcooked", "--preset", "ci", "--steps", "800", "--out", str(out),
            "--no-progress"]  # fmt: skip
    assert main(args) == 0
    return out


def test_a_shielded_policy_only_ever_takes_actions_the_shield_allows(overcooked_run: Path) -> None:
    from shieldkit.policy_io import load_policy, shielded_sampler
    from shieldkit.shield_io import load_shield

    policy, meta = load_policy(overcooked_run)
    assert meta["env_id"] == "overcooked" and meta["format"] == "shieldkit.policy/1"
    shield = FixedShield([1, STAY])
    act = shielded_sampler(policy, shield, seed=0)
    env = make("overcooked", layout="cramped_room", agents=2, num_envs=8)
    obs, _ = env.reset(seed=0)
    seen = set()
    for _ in range(30):
        actions = act(obs)
        assert actions.shape == (8, 2) and np.isin(actions, [1, STAY]).all()
        seen.update(actions.ravel().tolist())
        obs, *_ = env.step(actions)
    assert seen == {1, STAY}
    learned = load_shield(overcooked_run)
    allowed = learned.allowed(obs)
    actions = shielded_sampler(policy, learned, seed=1)(obs)
    assert np.take_along_axis(allowed, actions[..., None], axis=-1).all()


def test_the_cli_audits_an_overcooked_shield_on_its_own_policys_rollouts(
    overcooked_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "v.json"
    args = ["verify", str(overcooked_run), "--episodes", "2", "--json", str(out)]
    code = main([*args, "--policy", str(overcooked_run)])
    data = json.loads(out.read_text())
    assert code == (0 if data["constraint1"]["holds"] and data["constraint2"]["holds"] else 1)
    assert data["sampled"]["rollout_policy"] == str(overcooked_run)
    assert f"rollouts    {overcooked_run}" in capsys.readouterr().out
    assert main(args) in (0, 1)
    assert json.loads(out.read_text())["sampled"]["rollout_policy"] == "uniformly random actions"


@pytest.mark.parametrize(
    "which", ["missing", "truncated", "shield file", "gridworld policy", "gridworld"]
)
def test_a_policy_that_cannot_drive_the_audit_exits_2_with_one_line(
    overcooked_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], which: str
) -> None:
    target, policy = str(overcooked_run), str(overcooked_run)
    if which == "missing":
        policy = str(tmp_path / "nope.safetensors")
    elif which == "truncated":
        data = (overcooked_run / "policy.safetensors").read_bytes()
        (tmp_path / "half.safetensors").write_bytes(data[: len(data) // 2])
        policy = str(tmp_path / "half.safetensors")
    elif which == "shield file":
        policy = str(overcooked_run / "shield.safetensors")
    else:
        grid = tmp_path / "grid"
        assert main(["train", "gridworld", "--preset", "ci", "--steps", "200", "--out",
                     str(grid), "--no-progress"]) == 0  # fmt: skip
        capsys.readouterr()
        if which == "gridworld policy":
            policy = str(grid)
        else:
            target = str(grid)
    code = main(["verify", target, "--episodes", "1", "--policy", policy])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("shieldkit: error: ") and err.count("\n") == 1
    expected = {
        "missing": "policy file not found",
        "truncated": "corrupted policy file (truncated)",
        "shield file": "not a shieldkit policy file",
        "gridworld policy": "does not fit the shield",
        "gridworld": "--policy is for the sampled audit",
    }[which]
    assert expected in err
