"""Overcooked: the position-complete audit covers every chef placement; bounds are sound."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from shieldkit.cli import main
from shieldkit.envs.overcooked import collision_kind, encode_obs, make_overcooked
from shieldkit.errors import ShieldkitError
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig
from shieldkit.shield_io import save_shield
from shieldkit.verify.command import verify_shield
from shieldkit.verify.positions import (
    blocked_everywhere,
    observation_box,
    reachable_shield_poses,
    verify_positions,
)
from shieldkit.verify.sampled import collect_states
from tests.verify.test_sampled import FixedShield, overcooked_meta


def learned(seed: int = 0, north_bias: float | None = None) -> LearnedShield:
    torch.manual_seed(seed)
    shield = LearnedShield(
        overcooked_meta((16, 16)), ShieldConfig(network=ShieldNetConfig(hidden=(16, 16)))
    )
    if north_bias is not None:
        with torch.no_grad():
            shield.individual.layers[-1].bias[:, 0] = north_bias
    return shield


def test_the_reachable_shield_poses_include_every_visited_pose_and_the_start() -> None:
    shield = FixedShield([0, 1, 2, 3, 4, 5])
    positions, orientations = reachable_shield_poses(shield)
    env = make_overcooked("cramped_room", 2, 3, 0)
    visited, _ = collect_states(env, 3, None, 0)
    found = {tuple(r) for r in np.concatenate([positions.reshape(len(positions), -1),
                                               orientations], axis=1)}  # fmt: skip
    seen = np.concatenate([visited.positions.reshape(len(visited), -1), visited.orientations], 1)
    assert all(tuple(r) in found for r in seen)
    assert len({tuple(p.ravel()) for p in positions}) == len(
        [1 for i in range(len(env.layout.floor_cells)) for j in range(len(env.layout.floor_cells))
         if i != j]
    )  # fmt: skip


def test_every_reported_position_violation_is_a_collision_and_counts_add_up() -> None:
    result = verify_positions(FixedShield([0, 1, 2, 3, 4, 5]), episodes=2, configurations=3)
    audit = result.position_audit["audit"]  # type: ignore[index]
    pos = np.array([v.positions for v in result.violations])
    joints = np.array([v.joint_action for v in result.violations])
    assert (collision_kind(result.extra["overcooked_layout"], pos, None, joints) != 0).all()
    per_pair = sum(p["violations"] for p in audit["per_pose_pair"])
    assert per_pair == audit["violations"] == result.violations_total
    colliding = sum(p["colliding_joint_actions"] for p in audit["per_pose_pair"])
    assert result.violations_total == colliding * audit["configurations"]
    assert result.position_audit["ibp"] is None  # type: ignore[index]  # no networks to bound


def test_a_stay_only_shield_has_no_violation_on_any_placement() -> None:
    result = verify_positions(FixedShield([4]), episodes=2, configurations=4)
    assert result.constraint1_holds and result.holds
    assert result.position_audit["audit"]["violating_pose_pairs"] == 0  # type: ignore[index]


def test_an_action_bound_propagation_certifies_is_blocked_on_every_sampled_configuration() -> None:
    shield = learned(1, north_bias=-12.0)
    positions, orientations = reachable_shield_poses(shield)
    lo, hi = observation_box(shield, positions, orientations)
    blocked = blocked_everywhere(shield, lo, hi)  # [P, 2, A]
    assert blocked.any()
    env = make_overcooked("cramped_room", 2, 4, 0)
    visited, _ = collect_states(env, 4, None, 0)
    rng = np.random.default_rng(0)
    for s in rng.choice(len(visited), 30, replace=False):
        rows = visited[np.full(len(positions), s)]
        states = dataclasses.replace(rows, positions=positions.copy(),
                                     orientations=orientations.copy())  # fmt: skip
        obs = encode_obs(env.layout, states, config=env.config)
        assert ((obs >= lo) & (obs <= hi)).all()  # the box holds every configuration
        allowed = shield.allowed(obs)
        assert not (allowed & blocked).any()  # sound: certified actions are never allowed


def test_bound_propagation_reports_its_certified_fraction_honestly() -> None:
    result = verify_shield(learned(2, north_bias=-30.0), "ibp", episodes=1)
    ibp = result.position_audit["ibp"]  # type: ignore[index]
    assert 0 < ibp["certified"] <= ibp["total"] and "sound but incomplete" in ibp["note"]
    assert ibp["fraction"] == pytest.approx(ibp["certified"] / ibp["total"])
    assert result.holds == (ibp["uncertified"] == 0)


def test_exhaustive_on_an_overcooked_shield_is_refused_naming_the_other_methods(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = save_shield(learned(), tmp_path / "oc.safetensors")
    assert main(["verify", str(path), "--method", "exhaustive"]) == 2
    err = capsys.readouterr().err
    assert "--method sampled" in err and "--method position" in err and err.count("\n") == 1
    with pytest.raises(ShieldkitError, match="is for Overcooked shields"):
        from shieldkit.table import stay_only

        verify_shield(stay_only("isr", 2), "position")


def test_the_cli_runs_the_position_audit_and_writes_it_to_the_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    path = save_shield(learned(), tmp_path / "oc.safetensors")
    out = tmp_path / "v.json"
    code = main(["verify", str(path), "--method", "position", "--episodes", "2",
                 "--configurations", "4", "--json", str(out)])  # fmt: skip
    data = json.loads(out.read_text())
    assert code == (0 if data["constraint1"]["holds"] and data["constraint2"]["holds"] else 1)
    assert data["method"] == "position" and data["position_audit"]["audit"]["configurations"] == 4
    assert "reachable (positions, orientations)" in capsys.readouterr().out
