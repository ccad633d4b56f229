"""Local-view shields on the fleet env: the batched mask, the wrappers, and the rule's record."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shieldkit.cli import main
from shieldkit.envs import make, parallel_env
from shieldkit.envs.fleet import DEFAULT_MAP, FleetVecEnv
from shieldkit.envs.gridworld import encode_obs, load_layout
from shieldkit.envs.local_view import ViewSpec, views
from shieldkit.envs.maps import GridMap
from shieldkit.errors import ShieldkitError
from shieldkit.local_shield import (
    LearnedLocalShield,
    LocalShield,
    LocalTableShield,
    fleet_allowed,
    load_local_table,
    local_table_from_dict,
)
from shieldkit.masking import ShieldedParallelEnv
from shieldkit.vector import ShieldedVecEnv

RULE_FILE = Path(__file__).parents[2] / "examples" / "local_rules" / "yield_contested_cells.json"
SMALL_WAREHOUSE = "warehouse-3-2-2-2-1"
ISR = load_layout("isr")


def rule() -> LocalShield:
    return load_local_table(RULE_FILE)


def planted() -> LocalTableShield:
    """The rule without 'an agent two cells to my right / left': two agents two cells apart
    in a row may both step into the cell between them."""
    raw = json.loads(RULE_FILE.read_text())
    raw["rules"] = [r for r in raw["rules"] if r["pattern"][2] not in ("????A", "A????")]
    return local_table_from_dict(raw, "planted")


def shielded_random_steps(
    env: FleetVecEnv, shield: LocalShield, steps: int, seed: int
) -> tuple[int, int]:
    """Step ``env`` with uniformly random allowed actions: (colliding pairs, agent moves)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    pairs = moves = 0
    for _ in range(steps):
        allowed = fleet_allowed(env, shield)
        actions = np.argmax(rng.random(allowed.shape) * allowed, axis=-1)
        before = env.positions
        _, _, _, _, info = env.step(actions)
        pairs += int(info["collisions"].sum())
        moves += int((env.positions != before).any(axis=-1).sum())
    return pairs, moves


@pytest.mark.parametrize("agents", [100, 1000])
def test_random_robots_under_the_rule_never_collide_on_the_warehouse_floor(agents: int) -> None:
    env = make("fleet", agents=agents, num_envs=1, seed=0)
    assert isinstance(env, FleetVecEnv)
    pairs, moves = shielded_random_steps(env, rule(), steps=25, seed=agents)
    assert pairs == 0
    assert moves > agents  # the rule lets the fleet move, it does not just hold it


def test_the_planted_rule_lets_random_robots_collide() -> None:
    env = make("fleet", agents=1000, num_envs=1, seed=0)
    assert isinstance(env, FleetVecEnv)
    pairs, _ = shielded_random_steps(env, planted(), steps=25, seed=1)
    assert pairs > 0


def test_the_fleet_mask_agrees_with_the_gridworld_mask_on_isr() -> None:
    shield = LearnedLocalShield(ViewSpec(("frozen", "lower_id")), (16,), seed=3, layout=ISR)
    grid_env = FleetVecEnv(GridMap("isr", ISR.walls), agents=4, num_envs=3, seed=0)
    grid_env.reset(seed=0)
    goals = np.broadcast_to(np.array(ISR.goals[:4]), (3, 4, 2))
    # Agent 1 stands on its goal, so it is frozen in both.
    pos = grid_env.positions.copy()
    pos[:, 1] = ISR.goals[1]
    pos[:, [0, 2, 3]] = [c for c in ISR.floor_cells.tolist() if tuple(c) != ISR.goals[1]][:3]
    grid_env.place(pos, goals)
    bound = shield.bind(ISR, 4)
    expected = bound.allowed(encode_obs(ISR, pos))
    assert np.array_equal(fleet_allowed(grid_env, shield), expected)
    assert grid_env.frozen[:, 1].all()


def test_the_pettingzoo_wrapper_masks_a_fleet_with_a_local_shield() -> None:
    env = ShieldedParallelEnv(
        parallel_env("fleet", layout=SMALL_WAREHOUSE, agents=12), rule(), enforce=True
    )
    obs, _ = env.reset(seed=0)
    vec = env.env.vec_env
    rng = np.random.default_rng(0)
    for _ in range(20):
        masks = env.action_masks()
        assert np.array_equal(masks, fleet_allowed(vec, rule())[0])
        assert all(np.array_equal(obs[a]["action_mask"], masks[i]) for i, a in enumerate(obs))
        actions = {a: int(rng.integers(0, 5)) for a in env.agents}
        obs, _, _, _, infos = env.step(actions)
        assert not any(info["unsafe"] for info in infos.values())
        if not env.agents:
            obs, _ = env.reset()


def test_the_vector_env_masks_every_fleet_slot_with_one_pass() -> None:
    venv = ShieldedVecEnv("fleet", rule(), num_envs=3, seed=0, layout=SMALL_WAREHOUSE, agents=10)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        masks = venv.action_masks()
        assert masks.shape == (30, 5)
        assert np.array_equal(masks, fleet_allowed(venv.vec_env, rule()).reshape(30, 5))
        actions = np.argmax(rng.random(masks.shape) * masks, axis=-1)
        _, _, _, _, info = venv.step(actions)
        assert not info["unsafe"].any()


def test_a_fleet_bound_shield_refuses_observations_of_another_batch() -> None:
    env = make("fleet", layout=SMALL_WAREHOUSE, agents=5, num_envs=2, seed=0)
    obs, _ = env.reset(seed=0)
    bound = rule().bind_env(env)
    assert bound.allowed(obs).shape == (2, 5, 5)
    with pytest.raises(ShieldkitError, match="current observations \\[2, 5, 367\\]"):
        bound.safety(obs[:1])


def test_views_of_the_fleet_are_the_safety_views_of_its_state() -> None:
    env = make("fleet", layout=SMALL_WAREHOUSE, agents=8, num_envs=2, seed=0)
    env.reset(seed=0)
    assert isinstance(env, FleetVecEnv)
    codes = views(env.grid.walls, env.positions, env.frozen)
    assert np.array_equal(
        fleet_allowed(env, rule()), rule().allowed_for_views(codes.ravel()).reshape(2, 8, 5)
    )


SHELVES = "type octile\nheight 4\nwidth 7\nmap\n.......\n.@@.@@.\n.@@.@@.\n.......\n"
"""A MovingAI map of two shelf pairs between aisles (few window classes: a fast check)."""


@pytest.mark.parametrize(("table", "code"), [(RULE_FILE, 0), (None, 1)])
def test_verify_checks_a_local_shield_on_a_movingai_map(
    table: Path | None, code: int, tmp_path: Path
) -> None:
    path = table
    if path is None:
        path = tmp_path / "planted.json"
        planted().save(path)
    (tmp_path / "shelves.map").write_text(SHELVES)
    out = tmp_path / "result.json"
    args = [
        "verify", str(path), "--layout", str(tmp_path / "shelves.map"), "--json", str(out),
        "--certificate-out", str(tmp_path / "cert.json"), "--max-violations", "3",
    ]  # fmt: skip
    assert main(args) == code
    result = json.loads(out.read_text())
    assert result["constraint1"]["holds"] is (code == 0)
    assert result["floor_cells"] == 20
    assert (tmp_path / "cert.json").exists() is (code == 0)


@pytest.mark.slow
def test_the_rule_certifies_for_any_k_on_the_warehouse_map(tmp_path: Path) -> None:
    from shieldkit.verify.compositional import layout_for, verify_compositional

    shield = rule()
    result = verify_compositional(shield, layout_for(shield, DEFAULT_MAP), max_listed=3)
    assert result.certified and result.floor_cells == 3869


def test_an_unknown_layout_names_both_kinds_of_map(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["verify", str(RULE_FILE), "--layout", "nowhere-9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown gridworld layout" in err[0] and "fleet map" in err[0]


def test_a_broken_movingai_map_is_exit_two_naming_its_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "bad.map").write_text(SHELVES.replace("height 4", "height 5"))
    assert main(["verify", str(RULE_FILE), "--layout", str(tmp_path / "bad.map")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.map" in err[0] and "octile" not in err[0].split(":")[0]


def test_a_local_shield_refuses_an_environment_without_a_grid_map() -> None:
    from shieldkit.errors import ShieldFileError

    with pytest.raises(ShieldFileError, match="gridworld or fleet env"):
        ShieldedParallelEnv(parallel_env("overcooked", layout="cramped_room"), rule())
