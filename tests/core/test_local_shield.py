"""Local-view shields (``shieldkit.local_shield``): the exception lookup, the local table file
and its refusals, the saved learned shield, and on the fleet env the batched mask, the wrappers
and the rule's record."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
    exception_lookup,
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


@pytest.mark.slow
def test_the_rule_certifies_for_any_k_on_the_warehouse_map(tmp_path: Path) -> None:
    from shieldkit.verify.compositional import layout_for, verify_compositional

    shield = rule()
    result = verify_compositional(shield, layout_for(shield, DEFAULT_MAP), max_listed=3)
    assert result.certified and result.floor_cells == 3869


def test_a_local_shield_refuses_an_environment_without_a_grid_map() -> None:
    from shieldkit.errors import ShieldFileError

    with pytest.raises(ShieldFileError, match="gridworld or fleet env"):
        ShieldedParallelEnv(parallel_env("overcooked", layout="cramped_room"), rule())


# -- the exception table, the table file and its refusals ----------------------------------
@given(
    st.dictionaries(st.integers(0, 10**9), st.integers(0, 31), max_size=30),
    st.lists(st.integers(0, 10**9), max_size=40),
)
def test_the_exception_lookup_finds_exactly_the_listed_codes_and_their_masks(
    table: dict[int, int], extra: list[int]
) -> None:
    codes = np.array([*extra, *table][::-1], dtype=np.int64)
    hit, masks = exception_lookup(table, codes)
    assert hit.tolist() == [int(c) in table for c in codes]
    assert masks.tolist() == [table[int(c)] for c in codes if int(c) in table]


def test_a_saved_rule_table_loads_with_the_same_masks_on_every_view(tmp_path: Path) -> None:
    shield = rule()
    assert isinstance(shield, LocalTableShield)
    back = load_local_table(shield.save(tmp_path / "again.json"))
    codes = np.random.default_rng(0).integers(0, shield.spec.num_codes, 5000)
    assert np.array_equal(back.masks_for_views(codes), shield.masks_for_views(codes))
    assert back.to_json() == shield.to_json()


@settings(max_examples=25, deadline=None)
@given(st.dictionaries(st.integers(0, 10**6), st.integers(0, 31), min_size=1, max_size=10))
def test_exceptions_replace_the_rules_set_in_the_views_they_list_and_nowhere_else(
    table: dict[int, int],
) -> None:
    base = rule()
    assert isinstance(base, LocalTableShield)
    listed = {c % base.spec.num_codes: m for c, m in table.items()}
    patched = LocalTableShield(base.spec, base.default, base.rules, exceptions=listed)
    codes = np.array(sorted(listed) + [c + 1 for c in listed], dtype=np.int64)
    codes = codes[codes < base.spec.num_codes]
    expected = [listed.get(int(c), int(m)) for c, m in zip(codes, base.masks_for_views(codes))]
    assert patched.masks_for_views(codes).tolist() == expected
    assert patched.architecture()["exceptions"] == len(listed)


def _raw() -> dict[str, object]:
    raw: dict[str, object] = json.loads(RULE_FILE.read_text())
    return raw


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda r: r.update(format="shieldkit.table/1"), "expected 'shieldkit.local-table/1'"),
        (lambda r: r.pop("rules"), "missing field 'rules'"),
        (lambda r: r.pop("default"), "missing field 'default'"),
        (lambda r: r.update(default=[0, 7]), 'default: must be "all", "none" or a list'),
        (lambda r: r.update(default=[True]), 'default: must be "all", "none" or a list'),
        (lambda r: r.update(rules={"a": 1}), "rules must be a list"),
        (lambda r: r["rules"].append({"pattern": []}), 'needs "pattern" and "allowed"'),
        (lambda r: r["rules"][0].update(allowed="some"), "rule 0: allowed: must be"),
        (lambda r: r.update(layout=3), "layout must be a layout name or a path"),
        (lambda r: r.update(env_config={"freeze_on_goal": 1}), "freeze_on_goal must be true"),
        (lambda r: r.update(view={"features": ["smell"]}), "local table: view: "),
    ],
)
def test_a_bad_local_table_is_one_shield_file_error_naming_the_problem(
    change: object, needle: str
) -> None:
    from shieldkit.errors import ShieldFileError

    raw = _raw()
    change(raw)  # type: ignore[operator]
    with pytest.raises(ShieldFileError) as info:
        local_table_from_dict(raw)
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_a_local_table_that_is_not_json_or_not_an_object_is_refused(tmp_path: Path) -> None:
    from shieldkit.errors import ShieldFileError

    with pytest.raises(ShieldFileError, match="invalid JSON"):
        load_local_table(tmp_path / "x.json", data=b"{nope")
    with pytest.raises(ShieldFileError, match="must be a JSON object"):
        local_table_from_dict([1, 2])
    with pytest.raises(ShieldFileError, match="cannot read"):
        load_local_table(tmp_path / "missing.json")


def test_a_saved_learned_local_shield_keeps_its_safety_on_every_view(tmp_path: Path) -> None:
    from shieldkit.shield_io import load_shield

    shield = LearnedLocalShield(ViewSpec(("frozen",)), (8,), seed=2, layout=ISR)
    back = load_shield(shield.save(tmp_path / "local.safetensors"))
    assert isinstance(back, LearnedLocalShield)
    codes = np.arange(min(shield.spec.num_codes, 4096), dtype=np.int64)
    assert np.array_equal(back.safety_for_views(codes), shield.safety_for_views(codes))


def test_free_moves_widen_a_learned_shields_sets_and_survive_its_file(tmp_path: Path) -> None:
    from shieldkit.envs.local_view import free_moves
    from shieldkit.shield_io import load_shield

    shield = LearnedLocalShield(ViewSpec(("frozen",)), (8,), seed=2, layout=ISR)
    codes = np.random.default_rng(1).integers(0, shield.spec.num_codes, 4096)
    before = shield.allowed_for_views(codes)
    shield.free_moves = True
    after = shield.allowed_for_views(codes)
    assert np.array_equal(after, before | free_moves(codes, shield.spec))
    assert shield.architecture()["free_moves"] is True
    back = load_shield(shield.save(tmp_path / "free.safetensors"))
    assert isinstance(back, LearnedLocalShield) and back.free_moves
    assert np.array_equal(back.allowed_for_views(codes), after)


def test_a_learned_shield_with_free_moves_passes_the_check_its_base_passes() -> None:
    from shieldkit.local_learning import repair_exceptions
    from shieldkit.verify.compositional import map_layout, verify_compositional

    layout = map_layout("random-8-8-15")
    shield = LearnedLocalShield(ViewSpec(()), (8,), seed=4, layout=layout)
    repair_exceptions(shield, [layout], True)
    base = verify_compositional(shield, layout, freeze_on_goal=True)
    shield.free_moves = True
    widened = verify_compositional(shield, layout, freeze_on_goal=True)
    assert base.certified and widened.certified


def test_a_free_moves_field_that_is_not_a_boolean_is_refused(tmp_path: Path) -> None:
    import struct

    from shieldkit.errors import ShieldFileError
    from shieldkit.shield_io import load_shield

    path = LearnedLocalShield(ViewSpec(()), (4,), seed=0).save(tmp_path / "s.safetensors")
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    meta = json.loads(header["__metadata__"]["shieldkit.local-shield"])
    meta["free_moves"] = "yes"
    header["__metadata__"]["shieldkit.local-shield"] = json.dumps(meta)
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + data[8 + n :])
    with pytest.raises(ShieldFileError, match="free_moves"):
        load_shield(path)
