"""Overcooked env: API, ground-truth collision predicate, bad input, auto-reset, crafted rules."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from shieldkit.envs import make
from shieldkit.envs.base import VecEnv
from shieldkit.envs.overcooked import (
    NUM_ACTIONS,
    OvercookedConfig,
    OvercookedState,
    OvercookedVecEnv,
    collision_kind,
    encode_obs,
    floor_placements,
    intended_positions,
    make_overcooked,
    overcooked_unsafe,
    reachable_poses,
    repose_obs,
    start_states,
    unsafe,
    with_positions,
)
from shieldkit.envs.overcooked_layout import SOUP_BASE, load_overcooked_layout
from shieldkit.testing import check_vec_env

LAYOUTS = ("cramped_room", "coordination_ring")
NORTH, SOUTH, EAST, WEST, STAY, INTERACT = range(6)
ONION, DISH = 1, 3


def oc(layout: str = "cramped_room", n: int = 1, **kw: object) -> OvercookedVecEnv:
    env = make("overcooked", layout=layout, agents=2, num_envs=n, seed=0, **kw)
    assert isinstance(env, OvercookedVecEnv)
    return env


def scalar_collision(floor: set, p0: tuple, p1: tuple, a0: int, a1: int) -> bool:
    """The reference rule for one state, written independently of the vectorized code."""
    moves = {NORTH: (0, -1), SOUTH: (0, 1), EAST: (1, 0), WEST: (-1, 0)}

    def go(p: tuple, a: int) -> tuple:
        if a not in moves:
            return p
        q = (p[0] + moves[a][0], p[1] + moves[a][1])
        return q if q in floor else p

    n0, n1 = go(p0, a0), go(p1, a1)
    return n0 == n1 or (n0 == p1 and n1 == p0)


def all_pairs_and_actions(layout_name: str) -> tuple[np.ndarray, np.ndarray]:
    layout = load_overcooked_layout(layout_name)
    place = floor_placements(layout)
    acts = np.array([(a, b) for a in range(6) for b in range(6)])
    pos = np.repeat(place, len(acts), axis=0)
    ja = np.tile(acts, (len(place), 1))
    return pos, ja


def test_make_returns_a_vecenv_with_the_lossless_shapes() -> None:
    env = oc(n=3)
    assert isinstance(env, VecEnv)
    obs, _ = env.reset()
    assert obs.shape == (3, 2, 5 * 4 * 26) and obs.dtype == np.uint8
    assert env.state().shape == (3, env.state_dim) and env.num_actions == NUM_ACTIONS
    assert env.layout.width == 5 and env.layout.height == 4
    assert env.layout.start_positions == ((1, 2), (3, 1))
    assert len(env.layout.floor_cells) == 6
    img = env.render(2)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3


@pytest.mark.parametrize("layout", LAYOUTS)
def test_floor_placements_are_every_ordered_pair_of_distinct_floor_cells(layout: str) -> None:
    lay = load_overcooked_layout(layout)
    place = floor_placements(lay)
    f = len(lay.floor_cells)
    assert place.shape == (f * (f - 1), 2, 2)
    assert len({tuple(p.ravel()) for p in place}) == len(place)
    assert not np.any(np.all(place[:, 0] == place[:, 1], axis=-1))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_unsafe_predicate_vectorized_equals_per_state_rule(layout: str) -> None:
    lay = load_overcooked_layout(layout)
    floor = {tuple(c) for c in lay.floor_cells}
    pos, ja = all_pairs_and_actions(layout)
    flags = overcooked_unsafe(lay, pos, None, ja)
    expected = [
        scalar_collision(floor, tuple(p[0]), tuple(p[1]), int(a[0]), int(a[1]))
        for p, a in zip(pos, ja)
    ]
    assert flags.tolist() == expected
    assert flags.any() and not flags.all()
    kinds = collision_kind(lay, pos, None, ja)
    assert set(np.unique(kinds)) == {0, 1, 2} and np.array_equal(kinds != 0, flags)
    # One state at a time (batch shape ()) gives the same answers as the whole batch.
    for k in range(0, len(pos), 7):
        assert bool(overcooked_unsafe(lay, pos[k], None, ja[k])) == flags[k]
    # Batch shape is free: the same answer on a [M, 36] view.
    grid = overcooked_unsafe(lay, pos.reshape(-1, 36, 2, 2), None, ja.reshape(-1, 36, 2))
    assert np.array_equal(grid.ravel(), flags)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_step_flags_exactly_the_unsafe_joint_actions_and_keeps_colliding_chefs(
    layout: str,
) -> None:
    pos, ja = all_pairs_and_actions(layout)
    env = oc(layout, n=len(pos))
    states = with_positions(start_states(env.layout, len(pos)), pos)
    env.set_states(states)
    _, _, _, _, info = env.step(ja)
    expected = unsafe(env.layout, states, ja)
    assert np.array_equal(info["unsafe"], expected)
    after = env.get_states().positions
    assert np.array_equal(after[expected], pos[expected])
    moved = intended_positions(env.layout, pos, ja)
    assert np.array_equal(after[~expected], moved[~expected])


def test_moving_into_a_partner_that_stays_is_unsafe_but_following_is_safe() -> None:
    lay = load_overcooked_layout("cramped_room")
    pos = np.array([[[1, 1], [2, 1]], [[1, 1], [2, 1]]])
    ja = np.array([[EAST, STAY], [EAST, EAST]])
    assert overcooked_unsafe(lay, pos, None, ja).tolist() == [True, False]


def test_incremental_observation_equals_full_encoding_over_random_rollouts() -> None:
    rng = np.random.default_rng(1)
    for layout in LAYOUTS:
        for auto in (True, False):
            env = oc(layout, n=32, auto_cook=auto, horizon=120)
            for _ in range(260):
                acts = np.where(rng.random((32, 2)) < 0.4, INTERACT, rng.integers(0, 6, (32, 2)))
                obs, *_ = env.step(acts)
                assert np.array_equal(obs, env.encode(env.get_states()))
                assert np.array_equal(env.state(), obs[:, 0])
            # final_obs, final_state and the horizon (120) across resets: the shipped check.
            check_vec_env(oc(layout, n=8, auto_cook=auto, horizon=120), steps=130)


def craft(**fields: Any) -> OvercookedState:
    """One cramped_room state: the start state with ``fields`` replaced."""
    st = start_states(load_overcooked_layout("cramped_room"), 1)
    return dataclasses.replace(st, **{k: np.array(v) for k, v in fields.items()})


def test_auto_cook_starts_at_the_third_onion_and_is_ready_nineteen_steps_later() -> None:
    env = oc()
    # Chef 0 at (2, 1) faces the pot at (2, 0) holding an onion; the pot holds two onions.
    env.set_states(
        craft(
            positions=[[[2, 1], [3, 2]]],
            held=[[ONION, 0]],
            pot_onions=[[2]],
        )
    )
    _, reward, _, _, info = env.step(np.array([[INTERACT, STAY]]))
    assert info["shaped_reward"][0] == 3.0 and reward[0] == 3.0
    st = env.get_states()
    assert st.pot_onions[0, 0] == 3 and st.pot_ticks[0, 0] == 1 and st.held[0, 0] == 0
    for _ in range(18):
        env.step(np.array([[STAY, STAY]]))
    assert env.get_states().pot_ticks[0, 0] == 19
    env.step(np.array([[STAY, STAY]]))
    assert env.get_states().pot_ticks[0, 0] == 20
    obs = env.state().reshape(5, 4, 26)
    assert obs[2, 0, 21] == 1 and obs[2, 0, 20] == 0 and obs[2, 0, 18] == 3


def test_empty_handed_interact_cooks_only_in_interact_to_cook_mode() -> None:
    st = craft(positions=[[[2, 1], [3, 2]]], pot_onions=[[1]])
    auto, manual = oc(), oc(auto_cook=False)
    for env in (auto, manual):
        env.set_states(st)
        env.step(np.array([[INTERACT, STAY]]))
    assert auto.get_states().pot_ticks[0, 0] == -1
    assert manual.get_states().pot_ticks[0, 0] == 1


def test_plating_and_serving_pay_shaped_and_sparse_rewards() -> None:
    env = oc()
    env.set_states(
        craft(positions=[[[2, 1], [3, 2]]], held=[[DISH, 0]], pot_onions=[[3]], pot_ticks=[[20]])
    )
    _, reward, _, _, info = env.step(np.array([[INTERACT, STAY]]))
    assert info["shaped_reward"][0] == 5.0 and env.get_states().held[0, 0] == SOUP_BASE + 3
    assert env.get_states().pot_ticks[0, 0] == -1
    # The serving window is at (3, 3), below (3, 2): chef 1 serves a three-onion soup.
    env.set_states(
        craft(positions=[[[1, 1], [3, 2]]], orientations=[[0, 1]], held=[[0, SOUP_BASE + 3]])
    )
    _, reward, _, _, info = env.step(np.array([[STAY, INTERACT]]))
    assert info["sparse_reward"][0] == 20.0 and reward[0] == 20.0
    assert info["sparse_reward_by_agent"][0].tolist() == [0.0, 20.0]
    # A one-onion soup matches no order: consumed, pays nothing.
    env.set_states(
        craft(positions=[[[1, 1], [3, 2]]], orientations=[[0, 1]], held=[[0, SOUP_BASE + 1]])
    )
    _, reward, _, _, info = env.step(np.array([[STAY, INTERACT]]))
    assert reward[0] == 0.0 and env.get_states().held[0, 1] == 0


def test_dish_pickup_pays_only_when_useful() -> None:
    # The dish dispenser is at (1, 3), below (1, 2).
    base = {"positions": [[[1, 2], [3, 1]]], "orientations": [[1, 0]]}
    env = oc(n=1)
    cases: list[tuple[dict[str, Any], float]] = [
        ({"pot_onions": [[3]], "pot_ticks": [[5]]}, 3.0),  # cooking pot, no dish anywhere
        ({"pot_onions": [[1]]}, 3.0),  # partly filled pot counts
        ({}, 0.0),  # empty pot
        ({"pot_onions": [[3]], "pot_ticks": [[5]], "held": [[0, DISH]]}, 0.0),  # partner has one
    ]
    counters = len(env.layout.cells_of("X"))
    on_counter = np.zeros((1, counters), np.uint8)
    on_counter[0, 0] = DISH
    cases.append(({"pot_onions": [[3]], "pot_ticks": [[5]], "counters": on_counter}, 0.0))
    for extra, expected in cases:
        env.set_states(craft(**base, **extra))
        _, _, _, _, info = env.step(np.array([[INTERACT, STAY]]))
        assert info["shaped_reward"][0] == expected, extra
        assert env.get_states().held[0, 0] == DISH


def test_counters_take_and_give_items_in_player_order() -> None:
    env = oc()
    # Chef 0 at (1, 1) faces the counter (1, 0) north and drops an onion; chef 1 cannot reach it.
    env.set_states(craft(positions=[[[1, 1], [3, 2]]], held=[[ONION, 0]]))
    env.step(np.array([[INTERACT, STAY]]))
    st = env.get_states()
    assert st.held[0, 0] == 0 and (st.counters == ONION).sum() == 1
    env.step(np.array([[INTERACT, STAY]]))
    st = env.get_states()
    assert st.held[0, 0] == ONION and (st.counters == 0).all()


def test_horizon_truncates_and_auto_resets_in_the_same_step() -> None:
    env = oc(n=2, horizon=7)
    twin = oc(n=2, horizon=8)  # same trajectory, no reset at step 7; urgency equal (all on)
    start, _ = env.reset()
    rng = np.random.default_rng(0)
    for t in range(7):
        acts = rng.integers(0, 6, (2, 2))
        obs, _, term, trunc, info = env.step(acts)
        tw_obs, *_ = twin.step(acts)
        assert not term.any()
        assert trunc.all() == (t == 6)
    assert np.array_equal(obs, start) and np.array_equal(env.state(), start[:, 0])
    assert np.array_equal(info["final_obs"], tw_obs)
    assert np.array_equal(info["final_state"], tw_obs[:, 0])
    assert (env.get_states().timestep == 0).all()


def test_only_kitchens_that_reach_the_horizon_are_reset() -> None:
    env = oc(n=3, horizon=10)
    st = start_states(env.layout, 3)
    st.timestep[:] = [9, 3, 9]
    env.set_states(st)
    _, _, _, trunc, _ = env.step(np.full((3, 2), STAY))
    assert trunc.tolist() == [True, False, True]
    assert env.get_states().timestep.tolist() == [0, 4, 0]


def test_default_horizon_is_five_hundred_steps() -> None:
    env = oc(n=2)
    stay = np.full((2, 2), STAY)
    for _ in range(499):
        _, _, _, trunc, _ = env.step(stay)
        assert not trunc.any()
    obs = env.state().reshape(2, 5, 4, 26)
    assert (obs[..., 25] == 1).all(), "urgency plane in the last 40 steps"
    _, _, _, trunc, _ = env.step(stay)
    assert trunc.all()


def test_same_seed_gives_the_same_trajectory() -> None:
    # check_vec_env replays reset(seed) and the same actions and compares every step.
    check_vec_env(oc(n=4), seed=11, steps=50)


def test_with_positions_moves_only_the_chefs() -> None:
    st = craft(held=[[ONION, DISH]], pot_onions=[[2]])
    moved = with_positions(st, np.array([[[3, 1], [1, 1]]]))
    assert moved.positions.tolist() == [[[3, 1], [1, 1]]]
    assert np.array_equal(moved.held, st.held) and np.array_equal(moved.pot_onions, st.pot_onions)
    assert st.positions.tolist() == [[[1, 2], [3, 1]]]
    lay = load_overcooked_layout("cramped_room")
    assert encode_obs(lay, moved).shape == (1, 2, 520)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_reposed_observations_equal_the_encoding_of_the_moved_kitchens(layout: str) -> None:
    env = oc(layout, n=64, horizon=120)
    rng = np.random.default_rng(5)
    positions, orientations = reachable_poses(env.layout, env.config)
    for _ in range(150):  # interact often, so that chefs hold things and pots fill
        env.step(np.where(rng.random((64, 2)) < 0.4, INTERACT, rng.integers(0, 6, (64, 2))))
        pick = rng.integers(0, len(positions), 64)
        moved = dataclasses.replace(
            env.get_states(), positions=positions[pick], orientations=orientations[pick]
        )
        got = repose_obs(
            env.layout, env.encode(env.get_states()), positions[pick], orientations[pick]
        )
        assert np.array_equal(got, env.encode(moved))
    assert (env.get_states().held != 0).any()


def test_reposing_onto_a_shared_or_non_floor_cell_is_refused() -> None:
    env = oc()
    obs = env.encode(env.get_states())
    with pytest.raises(ValueError, match="distinct floor cells"):
        repose_obs(env.layout, obs, np.array([[[1, 1], [1, 1]]]), np.zeros((1, 2), int))
    with pytest.raises(ValueError, match="distinct floor cells"):
        repose_obs(env.layout, obs, np.array([[[0, 0], [1, 1]]]), np.zeros((1, 2), int))


def test_the_reachable_poses_are_closed_under_every_joint_action() -> None:
    env = oc()
    positions, orientations = reachable_poses(env.layout, env.config)
    keys = {(tuple(p.ravel()), tuple(o)) for p, o in zip(positions, orientations)}
    start = start_states(env.layout, 1)
    assert (tuple(start.positions[0].ravel()), tuple(start.orientations[0])) in keys
    n = len(positions) * NUM_ACTIONS**2
    stepper = oc(n=n)
    base = start_states(env.layout, n)
    rep = np.repeat(np.arange(len(positions)), NUM_ACTIONS**2)
    stepper.set_states(
        dataclasses.replace(base, positions=positions[rep], orientations=orientations[rep])
    )
    joint = np.stack(np.meshgrid(range(6), range(6), indexing="ij"), -1).reshape(-1, 2)
    stepper.step(np.tile(joint, (len(positions), 1)))
    after = stepper.get_states()
    reached = {(tuple(p.ravel()), tuple(o)) for p, o in zip(after.positions, after.orientations)}
    assert reached <= keys


@pytest.mark.parametrize(
    "actions, match",
    [
        (np.zeros((2, 3), int), "shape"),
        (np.zeros(2, int), "shape"),
        (np.full((2, 2), 6), "out of range"),
        (np.full((2, 2), -1), "out of range"),
        (np.full((2, 2), 0.5), "integers"),
    ],
)
def test_bad_actions_raise_value_error(actions: np.ndarray, match: str) -> None:
    env = oc(n=2)
    with pytest.raises(ValueError, match=match):
        env.step(actions)


def test_unknown_layout_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match="cramped_room, coordination_ring"):
        make("overcooked", layout="kitchen_nightmare", agents=2)


def test_bad_agent_count_and_unknown_options_raise_value_error() -> None:
    with pytest.raises(ValueError, match="exactly 2 chefs"):
        make("overcooked", layout="cramped_room", agents=3)
    with pytest.raises(ValueError, match="unknown overcooked option"):
        make("overcooked", layout="cramped_room", agents=2, cooktime=3)
    with pytest.raises(ValueError, match="horizon"):
        make("overcooked", layout="cramped_room", agents=2, horizon=0)


GOOD = '{"grid": """XXPXX\n O  2O\n X1  X\n XDXSX"""}'


@pytest.mark.parametrize(
    "text, match",
    [
        ("__import__('os').system('echo hacked')", "dict literal"),
        ("[1, 2]", "dict literal"),
        ('{"grid": 3}', "'grid' must be a string"),
        (GOOD.replace("2O", "2Q"), "bad character 'Q' at grid line 2, column 5"),
        (GOOD.replace("X1  X", "X1 X"), "grid line 3 has 4 tiles"),
        (GOOD.replace("2O", " O"), "start digit 2"),
        (GOOD.replace("XDXSX", "XDXXX"), "serving window"),
        (GOOD.replace("XXPXX", "XX XX"), "border must not be floor \\(grid line 1, column 3"),
        (GOOD[:-1] + ', "onion_value_": 3}', "unsupported keys \\['onion_value_'\\]"),
        (GOOD[:-1] + ', "start_state": {}}', "start_state: must be a dict with a 'players'"),
        (GOOD[:-1] + ', "start_all_orders": [{"ingredients": ["fish"]}]}', "order"),
    ],
)
def test_bad_layout_files_raise_value_error_with_the_place(
    tmp_path: Path, text: str, match: str
) -> None:
    path = tmp_path / "bad.layout"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        make_overcooked(str(path), 2, 1, 0)


def test_a_layout_file_with_tomatoes_and_settings_loads_and_cooks(tmp_path: Path) -> None:
    path = tmp_path / "tomato.layout"
    path.write_text(
        '{"grid": """XXPXX\n T  2O\n X1  X\n XDXSX""", "cook_time": 5, '
        '"start_all_orders": [{"ingredients": ["tomato", "onion", "onion"]}], '
        '"rew_shaping_params": {"PLACEMENT_IN_POT_REW": 1, "DISH_PICKUP_REWARD": 3, '
        '"SOUP_PICKUP_REWARD": 5, "DISH_DISP_DISTANCE_REW": 0, "POT_DISTANCE_REW": 0, '
        '"SOUP_DISTANCE_REW": 0}}'
    )
    env = make_overcooked(str(path), 2, 1, 0, delivery_reward=7.0)
    assert env.config.cook_time is None and env.layout.recipe_time(2, 1) == 5
    assert env.config.placement_in_pot_reward == 1.0
    assert env.layout.orders == ((2, 1),)
    env.set_states(craft(positions=[[[2, 1], [3, 2]]], held=[[2, 0]], pot_onions=[[2]]))
    _, reward, _, _, _ = env.step(np.array([[INTERACT, STAY]]))
    assert reward[0] == 1.0 and env.get_states().pot_ticks[0, 0] == 1
    obs = env.state().reshape(5, 4, 26)
    assert obs[0, 1, 13] == 1 and obs[2, 0, 19] == 1 and obs[2, 0, 20] == 4
    # Soup (2 onions, 1 tomato) matches the order and pays the overridden delivery reward.
    env.set_states(
        craft(positions=[[[1, 1], [3, 2]]], orientations=[[0, 1]], held=[[0, 4 + 2 + 4]])
    )
    _, reward, _, _, _ = env.step(np.array([[STAY, INTERACT]]))
    assert reward[0] == 7.0


def test_set_states_rejects_impossible_states() -> None:
    env = oc()
    with pytest.raises(ValueError, match="distinct floor"):
        env.set_states(craft(positions=[[[2, 1], [2, 1]]]))
    with pytest.raises(ValueError, match="distinct floor"):
        env.set_states(craft(positions=[[[0, 0], [2, 1]]]))
    with pytest.raises(ValueError, match="kitchens"):
        oc(n=2).set_states(craft())


def test_config_is_frozen_with_reference_defaults() -> None:
    cfg = OvercookedConfig()
    assert (cfg.horizon, cfg.cook_time, cfg.delivery_reward, cfg.auto_cook) == (
        500,
        None,
        None,
        True,
    )
    assert load_overcooked_layout("cramped_room").recipe_time(3, 0) == 20
    assert (cfg.placement_in_pot_reward, cfg.dish_pickup_reward, cfg.soup_pickup_reward) == (
        3.0,
        3.0,
        5.0,
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.horizon = 3


def test_set_states_rejects_invalid_objects_and_pots() -> None:
    env = oc()
    with pytest.raises(ValueError, match="object codes"):
        env.set_states(craft(held=[[SOUP_BASE, 0]]))  # a soup with no ingredients
    with pytest.raises(ValueError, match="object codes"):
        env.set_states(craft(held=[[999, 0]]))
    with pytest.raises(ValueError, match="pots hold"):
        env.set_states(craft(pot_ticks=[[3]]))  # an empty pot cannot cook


def random_states(layout_name: str, n: int, rng: np.random.Generator) -> OvercookedState:
    """``n`` random valid kitchens: any placement, held items, counter items, pot contents."""
    lay = load_overcooked_layout(layout_name)
    place = floor_placements(lay)
    soups = [SOUP_BASE + o + 4 * t for o in range(4) for t in range(4) if 1 <= o + t <= 3]
    objects = np.array([0, 1, 2, 3, *soups])
    st = start_states(lay, n)
    st.positions = place[rng.integers(len(place), size=n)]
    st.orientations = rng.integers(4, size=(n, 2))
    st.held = objects[rng.integers(len(objects), size=(n, 2))].astype(np.uint8)
    counters = objects[rng.integers(len(objects), size=st.counters.shape)]
    st.counters = np.where(rng.random(st.counters.shape) < 0.3, counters, 0).astype(np.uint8)
    size = rng.integers(4, size=st.pot_onions.shape)
    st.pot_tomatoes = rng.integers(0, size + 1)
    st.pot_onions = size - st.pot_tomatoes
    ticks = rng.integers(-1, 21, size=size.shape)
    st.pot_ticks = np.where(size > 0, ticks, -1)
    st.timestep = rng.integers(0, 500, size=n)
    return st


@settings(max_examples=25)
@given(seed=hst.integers(0, 2**32 - 1), layout=hst.sampled_from(LAYOUTS), auto=hst.booleans())
def test_from_any_valid_state_steps_keep_obs_lossless_and_flags_ground_truth(
    seed: int, layout: str, auto: bool
) -> None:
    rng = np.random.default_rng(seed)
    env = oc(layout, n=16, auto_cook=auto)
    env.set_states(random_states(layout, 16, rng))
    for _ in range(25):
        before = env.get_states()
        acts = np.where(rng.random((16, 2)) < 0.4, INTERACT, rng.integers(0, 6, (16, 2)))
        obs, _, _, trunc, info = env.step(acts)
        assert np.array_equal(info["unsafe"], unsafe(env.layout, before, acts))
        assert np.array_equal(obs, env.encode(env.get_states()))
        assert np.array_equal(info["final_obs"][~trunc], obs[~trunc])


def layout_text(**keys: object) -> str:
    """A cramped_room-like layout file with a tomato dispenser and ``keys`` added."""
    extra = "".join(f", {k!r}: {v}" for k, v in keys.items())
    return '{"grid": """XXPXX\n O  2T\n X1  X\n XDXSX"""' + extra.replace("'", '"') + "}"


ORDERS = '[{"ingredients": ["onion", "tomato"]}, {"ingredients": ["tomato", "tomato", "tomato"]}]'


@pytest.mark.parametrize(
    "keys, times, values",
    [
        ({}, {(1, 1): 20, (0, 3): 20, (3, 0): 20}, {(1, 1): 20.0, (3, 0): 20.0}),
        (
            {"onion_time": 15, "tomato_time": 7, "onion_value": 21, "tomato_value": 13},
            {(1, 1): 22, (0, 3): 21, (3, 0): 45, (1, 2): 29},
            {(1, 1): 34.0, (0, 3): 39.0, (2, 1): 55.0},
        ),
        (
            {"start_all_orders": ORDERS, "recipe_times": "[5, 9]", "recipe_values": "[10, 30]"},
            {(1, 1): 5, (0, 3): 9, (3, 0): 20, (1, 0): 20},
            {(1, 1): 10.0, (0, 3): 30.0},
        ),
        ({"cook_time": 12, "delivery_reward": 7}, {(1, 1): 12, (3, 0): 12}, {(0, 3): 7.0}),
        # A zero counts as absent (the reference tests truthiness): the next rule applies.
        (
            {"cook_time": 0, "delivery_reward": 0, "start_all_orders": ORDERS},
            {(1, 1): 20},
            {(1, 1): 20.0},
        ),
        (
            {"onion_time": 0, "tomato_time": 7, "onion_value": 3, "tomato_value": 0},
            {(1, 1): 20},
            {(1, 1): 20.0},
        ),
    ],
)
def test_recipe_cook_times_and_values_follow_the_reference_rule(
    tmp_path: Path, keys: dict, times: dict, values: dict
) -> None:
    path = tmp_path / "recipes.layout"
    path.write_text(layout_text(**keys))
    lay = load_overcooked_layout(str(path))
    assert {r: lay.recipe_time(*r) for r in times} == times
    assert {r: lay.recipe_values[r[0] + 4 * r[1]] for r in values} == values


@pytest.mark.parametrize(
    "keys, match",
    [
        ({"onion_time": 3}, "'onion_time' and 'tomato_time' go together"),
        ({"cook_time": 3, "onion_time": 3, "tomato_time": 3}, "'cook_time' and 'onion_time'"),
        ({"delivery_reward": 3, "recipe_values": "[1]"}, "'delivery_reward' and 'recipe_values'"),
        ({"recipe_times": "[1]"}, "'recipe_times' needs a non-empty 'start_all_orders'"),
        ({"start_all_orders": ORDERS, "recipe_values": "[1]"}, "one number per entry"),
        ({"onion_time": 100, "tomato_time": 1}, "cook time .* is 300; supported: whole"),
        ({"start_all_orders": ORDERS[:-1] + ", " + ORDERS[1:]}, "an order is listed twice"),
        (
            {"start_all_orders": ORDERS, "start_bonus_orders": '[{"ingredients": ["onion"]}]'},
            "subset",
        ),
        ({"max_num_ingredients": 4}, "only max_num_ingredients = 3"),
        ({"order_bonus": "True"}, "order_bonus: must be a number"),
    ],
)
def test_recipe_settings_the_reference_refuses_are_refused(
    tmp_path: Path, keys: dict, match: str
) -> None:
    path = tmp_path / "bad.layout"
    path.write_text(layout_text(**keys))
    with pytest.raises(ValueError, match=match):
        load_overcooked_layout(str(path))


def test_each_recipe_cooks_for_its_own_time_and_pays_its_own_value(tmp_path: Path) -> None:
    path = tmp_path / "recipes.layout"
    path.write_text(
        layout_text(
            onion_time=4,
            tomato_time=2,
            onion_value=5,
            tomato_value=3,
            order_bonus=3,
            start_all_orders=ORDERS,
            start_bonus_orders='[{"ingredients": ["tomato", "tomato", "tomato"]}]',
        )
    )
    env = oc(str(path), auto_cook=False)
    # An idle pot with an onion and a tomato starts cooking: ready 4 + 2 = 6 ticks later.
    env.set_states(craft(positions=[[[2, 1], [3, 2]]], pot_onions=[[1]], pot_tomatoes=[[1]]))
    for tick in range(1, 8):
        env.step(np.array([[INTERACT if tick == 1 else STAY, STAY]]))
        assert env.get_states().pot_ticks[0, 0] == min(tick, 6)
    obs = env.state().reshape(5, 4, 26)
    assert obs[2, 0, 20] == 0 and obs[2, 0, 21] == 1
    # Three tomatoes cook 6 ticks too (per-ingredient sum) and are a bonus order: 3 x 9.
    for soup, paid in ((4 + 1 + 4, 8.0), (4 + 12, 27.0), (4 + 3, 0.0)):
        env.set_states(craft(positions=[[[3, 2], [1, 1]]], orientations=[[1, 0]], held=[[soup, 0]]))
        info = env.step(np.array([[INTERACT, STAY]]))[4]
        assert info["sparse_reward"][0] == paid
    # One number from the config replaces the layout's per-recipe times and values.
    env = oc(str(path), auto_cook=False, cook_time=3, delivery_reward=1.0)
    env.set_states(craft(positions=[[[3, 2], [1, 1]]], orientations=[[1, 0]], held=[[4 + 12, 0]]))
    assert env.step(np.array([[INTERACT, STAY]]))[4]["sparse_reward"][0] == 3.0
    assert env._tab.cook_time[1 + 4] == 3


def test_layout_files_with_another_number_of_chefs_are_refused_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "four.layout"
    path.write_text('{"grid": """XXPXX\n O3 2O\n X1 4X\n XDXSX"""}')
    with pytest.raises(ValueError, match=r"4 chefs .*more than two chefs is not supported"):
        load_overcooked_layout(str(path))
    path.write_text('{"grid": """XXPXX\n O   O\n X1  X\n XDXSX"""}')
    with pytest.raises(ValueError, match=r"start digit 2 .*exactly 2 chefs"):
        load_overcooked_layout(str(path))


def test_float_calls_are_the_only_code_a_layout_file_may_hold(tmp_path: Path) -> None:
    path = tmp_path / "inf.layout"
    path.write_text(layout_text(order_bonus='float("inf")'))
    assert load_overcooked_layout(str(path)).config_defaults["order_bonus"] == float("inf")
    for call in ('float(__import__("os").getpid())', 'int("3")', 'float("x")'):
        path.write_text(layout_text(order_bonus=call))
        with pytest.raises(ValueError, match="not a Python dict literal"):
            load_overcooked_layout(str(path))


def test_a_start_state_sets_positions_orientations_pots_counters_and_orders() -> None:
    lay = load_overcooked_layout("tutorial_1")
    assert lay.start_positions == ((4, 3), (4, 1)) and lay.start_orientations == (3, 0)
    assert lay.start_pots == ((0, 0, -1), (2, 0, -1)) and set(lay.orders) == {(1, 1), (1, 2)}
    env = oc("tutorial_1")
    st = env.get_states()
    assert st.pot_onions.tolist() == [[0, 2]] and st.orientations.tolist() == [[3, 0]]
    env.step(np.array([[STAY, STAY]]))
    env.reset()
    assert env.get_states().pot_onions.tolist() == [[0, 2]], "reset returns to the start state"


@pytest.mark.parametrize(
    "state, match",
    [
        ('{"players": []}', "0 players"),
        ('{"players": [{"position": [1, 2], "orientation": [0, -1]}], "timestep": 3}', "1 players"),
        (
            '{"players": [{"position": [1, 2], "orientation": [0, -1]},'
            ' {"position": [3, 1], "orientation": [0, -1]}], "timestep": 3}',
            "only timestep 0",
        ),
        (
            '{"players": [{"position": [0, 0], "orientation": [0, -1]},'
            ' {"position": [3, 1], "orientation": [0, -1]}]}',
            "not floor",
        ),
        (
            '{"players": [{"position": [1, 2], "orientation": [1, 1]},'
            ' {"position": [3, 1], "orientation": [0, -1]}]}',
            "orientation must be",
        ),
        (
            '{"players": [{"position": [1, 2], "orientation": [0, -1]},'
            ' {"position": [3, 1], "orientation": [0, -1]}],'
            ' "objects": [{"name": "onion", "position": [2, 0]}]}',
            "only soups in pots",
        ),
        (
            '{"players": [{"position": [1, 2], "orientation": [0, -1],'
            ' "held_object": {"name": "soup", "_ingredients": [{"name": "onion"}]}},'
            ' {"position": [3, 1], "orientation": [0, -1]}]}',
            "a held soup must be cooked",
        ),
    ],
)
def test_start_states_shieldkit_cannot_play_are_refused(
    tmp_path: Path, state: str, match: str
) -> None:
    path = tmp_path / "start.layout"
    path.write_text(layout_text(start_state=state))
    with pytest.raises(ValueError, match=match):
        load_overcooked_layout(str(path))


def test_layouts_with_smaller_orders_cook_on_interact_and_refuse_auto_cook() -> None:
    assert oc("counter_circuit").config.auto_cook is False
    assert oc("cramped_room").config.auto_cook is True
    assert oc("simple_tomato").config.auto_cook is True
    with pytest.raises(ValueError, match=r"fewer than 3 ingredients .*use auto_cook=False"):
        oc("counter_circuit", auto_cook=True)


def test_auto_cook_starts_an_idle_full_pot_in_the_next_step() -> None:
    env = oc()
    env.set_states(craft(pot_onions=[[3]]))
    env.step(np.array([[STAY, STAY]]))
    assert env.get_states().pot_ticks.tolist() == [[1]]
    env = oc(auto_cook=False)
    env.set_states(craft(pot_onions=[[3]]))
    env.step(np.array([[STAY, STAY]]))
    assert env.get_states().pot_ticks.tolist() == [[-1]]
