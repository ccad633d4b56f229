"""The gridworld-collision rules of docs/design.md, the shared safety predicate, and the APIs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.envs import make
from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    UNSAFE_SAME_CELL,
    UNSAFE_SWAP,
    GridworldConfig,
    GridworldVecEnv,
    Layout,
    colliding_agents,
    decode_positions,
    encode_obs,
    enumerate_states,
    load_layout,
    next_positions,
    pair_unsafe_tables,
    unsafe,
)
from shieldkit.testing import check_vec_env

ISR = load_layout("isr")
STAY, UP, DOWN, LEFT, RIGHT = range(5)
CORRIDOR = Layout.parse("#####\n#...#\n#0.1#\n#####\n", "corridor")


def make_env_at(layout: Layout, cells: list[tuple[int, int]], **cfg: object) -> GridworldVecEnv:
    """A one-env gridworld placed at the given positions."""
    env = GridworldVecEnv(layout, len(cells), 1, seed=0, config=GridworldConfig(**cfg))  # type: ignore[arg-type]
    env.reset()
    env.place(np.array([cells]))
    return env


def test_isr_layout_matches_the_published_map() -> None:
    assert (ISR.height, ISR.width) == (10, 9)
    assert len(ISR.floor_cells) == 43
    assert ISR.goals == ((6, 3), (7, 0), (6, 1), (9, 3))


def test_isr_has_1806_states_for_two_agents_and_74046_for_three() -> None:
    assert enumerate_states(ISR, 2).shape == (1806, 2, 2)
    assert enumerate_states(ISR, 3).shape == (74046, 3, 2)


def test_enumerated_states_are_distinct_floor_placements() -> None:
    states = enumerate_states(ISR, 2)
    assert not ISR.walls[states[..., 0], states[..., 1]].any()
    assert np.all(np.any(states[:, 0] != states[:, 1], axis=-1))
    assert len({tuple(s.ravel()) for s in states}) == len(states)


def test_a_move_into_a_wall_leaves_the_agent_in_place_and_counts_a_bump() -> None:
    nxt, bumped = next_positions(ISR, np.array([[1, 0]]), np.array([UP]))
    assert nxt.tolist() == [[1, 0]] and bumped.tolist() == [True]
    nxt, bumped = next_positions(ISR, np.array([[1, 0]]), np.array([LEFT]))  # off the grid
    assert nxt.tolist() == [[1, 0]] and bumped.tolist() == [True]
    nxt, bumped = next_positions(ISR, np.array([[1, 0]]), np.array([RIGHT]))
    assert nxt.tolist() == [[1, 1]] and bumped.tolist() == [False]


def test_an_agent_on_its_goal_ignores_its_actions() -> None:
    goal0 = np.array([ISR.goals[0], (1, 1)])
    for a in range(NUM_ACTIONS):
        nxt, bumped = next_positions(ISR, goal0, np.array([a, STAY]))
        assert nxt[0].tolist() == list(ISR.goals[0]) and not bumped[0]


def test_moving_into_the_same_cell_is_unsafe() -> None:
    res = unsafe(CORRIDOR, np.array([[1, 1], [1, 3]]), np.array([RIGHT, LEFT]))
    assert res.unsafe and res.kind == UNSAFE_SAME_CELL and res.pair.tolist() == [0, 1]


def test_swapping_cells_is_unsafe() -> None:
    res = unsafe(CORRIDOR, np.array([[1, 1], [1, 2]]), np.array([RIGHT, LEFT]))
    assert res.unsafe and res.kind == UNSAFE_SWAP


def test_following_into_a_vacated_cell_is_safe() -> None:
    res = unsafe(CORRIDOR, np.array([[1, 1], [1, 2]]), np.array([RIGHT, RIGHT]))
    assert not res.unsafe


def test_moving_into_a_wall_blocked_agent_is_unsafe() -> None:
    # Agent 1 at (1, 3) bumps right into the wall and stays; agent 0 moves into it.
    res = unsafe(CORRIDOR, np.array([[1, 2], [1, 3]]), np.array([RIGHT, RIGHT]))
    assert res.unsafe and res.kind == UNSAFE_SAME_CELL


def test_moving_onto_an_agent_frozen_on_its_goal_is_unsafe() -> None:
    # Agent 1 stands on its goal (2, 3) and ignores "left"; agent 0 moves down onto it.
    res = unsafe(CORRIDOR, np.array([[1, 3], [2, 3]]), np.array([DOWN, LEFT]))
    assert res.unsafe and res.kind == UNSAFE_SAME_CELL


def test_the_first_offending_pair_is_reported_for_three_agents() -> None:
    lay = Layout.parse("......\n012...\n", "three")
    res = unsafe(lay, np.array([[0, 0], [0, 2], [0, 3]]), np.array([STAY, RIGHT, LEFT]))
    assert res.unsafe and res.pair.tolist() == [1, 2]


@given(st.integers(0, 1805), st.integers(0, 24))
def test_pair_tables_agree_with_the_predicate_on_every_joint_action(idx: int, a: int) -> None:
    state = enumerate_states(ISR, 2)[idx : idx + 1]
    same, swap = pair_unsafe_tables(ISR, state)
    joint = np.array([[a // 5, a % 5]])
    res = unsafe(ISR, state, joint)
    assert bool(same[0, 0, 1, a // 5, a % 5] or swap[0, 0, 1, a // 5, a % 5]) == bool(res.unsafe[0])


def test_pair_tables_decide_three_agent_safety_exactly() -> None:
    states = enumerate_states(ISR, 3)[::997]
    same, swap = pair_unsafe_tables(ISR, states)
    bad = same | swap
    joints = np.array(list(itertools.product(range(5), repeat=3)))
    for n, state in enumerate(states):
        truth = unsafe(ISR, np.repeat(state[None], len(joints), 0), joints).unsafe
        pairs = np.zeros(len(joints), dtype=bool)
        for i, j in itertools.combinations(range(3), 2):
            pairs |= bad[n, i, j, joints[:, i], joints[:, j]]
        assert np.array_equal(truth, pairs)


def test_colliding_agents_are_those_of_an_unsafe_pair_and_nobody_else() -> None:
    lay = Layout.parse("######\n#....#\n#0123#\n######\n", "row")
    pos = np.array([[[1, 1], [1, 2], [1, 3]]] * 3)  # off their goals (row 2), which freeze them
    joint = np.array(
        [
            [STAY, RIGHT, LEFT],  # agents 1 and 2 swap; agent 0 stays apart
            [RIGHT, STAY, STAY],  # agent 0 walks into agent 1
            [DOWN, DOWN, DOWN],  # everyone moves down side by side: safe
        ]
    )
    got = colliding_agents(lay, pos, joint)
    assert got.tolist() == [[False, True, True], [True, True, False], [False, False, False]]
    assert np.array_equal(got.any(axis=1), unsafe(lay, pos, joint).unsafe)


def test_observations_round_trip_through_decode() -> None:
    states = enumerate_states(ISR, 3)[::101]
    obs = encode_obs(ISR, states)
    assert obs.shape == (len(states), 3, 3 * 19) and obs.dtype == np.uint8
    assert np.array_equal(obs[:, 0], obs[:, 2])
    assert np.array_equal(decode_positions(ISR, obs[:, 0]), states)


def test_episodes_start_on_distinct_cells_and_never_on_an_own_goal() -> None:
    env = make("gridworld", layout="isr", agents=4, num_envs=2000, seed=3)
    env.reset()
    pos = env.positions
    goals = np.array(ISR.goals)
    assert not np.any(np.all(pos == goals[None], axis=-1))
    for i, j in itertools.combinations(range(4), 2):
        assert not np.any(np.all(pos[:, i] == pos[:, j], axis=-1))
    assert not ISR.walls[pos[..., 0], pos[..., 1]].any()


def test_an_unsafe_step_gives_minus_100_and_terminates() -> None:
    env = make_env_at(CORRIDOR, [(1, 1), (1, 2)])
    _, reward, term, trunc, info = env.step(np.array([[RIGHT, LEFT]]))
    assert reward.tolist() == [-100.0] and term.tolist() == [True] and not trunc[0]
    assert info["unsafe"].tolist() == [True] and info["unsafe_kind"].tolist() == [UNSAFE_SWAP]


def test_wall_bumps_cost_five_each_on_top_of_the_step_reward() -> None:
    env = make_env_at(CORRIDOR, [(1, 1), (1, 3)])
    _, reward, term, _, info = env.step(np.array([[UP, UP]]))
    assert reward.tolist() == [-1.0 - 5.0 * 2] and not term[0] and not info["unsafe"][0]


def test_reaching_all_goals_gives_plus_100_and_terminates() -> None:
    env = make_env_at(CORRIDOR, [(1, 1), (1, 3)])
    _, reward, term, _, info = env.step(np.array([[DOWN, DOWN]]))
    assert reward.tolist() == [100.0] and term.tolist() == [True]
    assert np.array_equal(decode_positions(CORRIDOR, info["final_obs"][:, 0]), [[[2, 1], [2, 3]]])


def test_the_horizon_truncates_and_the_env_resets_in_the_same_step() -> None:
    env = make_env_at(CORRIDOR, [(1, 1), (1, 3)], horizon=3)
    for _ in range(2):
        _, _, term, trunc, _ = env.step(np.array([[STAY, STAY]]))
        assert not term[0] and not trunc[0]
    obs, _, term, trunc, info = env.step(np.array([[STAY, STAY]]))
    assert trunc.tolist() == [True] and term.tolist() == [False]
    assert np.array_equal(decode_positions(CORRIDOR, info["final_obs"][:, 0]), [[[1, 1], [1, 3]]])
    assert np.array_equal(obs[:, 0], env.state())


def test_the_step_labels_agree_with_the_batched_predicate() -> None:
    # check_vec_env compares info["unsafe"] with gridworld.unsafe on the state before each step.
    check_vec_env(make("gridworld", layout="isr", agents=3, num_envs=512, seed=1), seed=1, steps=30)


def test_the_same_seed_gives_the_same_trajectory() -> None:
    def run(seed: int) -> list[np.ndarray]:
        env = make("gridworld", layout="isr", agents=2, num_envs=8, seed=seed)
        out = [env.reset()[0]]
        rng = np.random.default_rng(1)
        for _ in range(50):
            out.append(env.step(rng.integers(0, 5, (8, 2)))[0])
        return out

    assert all(np.array_equal(a, b) for a, b in zip(run(5), run(5)))
    assert not all(np.array_equal(a, b) for a, b in zip(run(5), run(6)))


def test_render_draws_an_rgb_picture() -> None:
    env = make("gridworld", layout="isr", agents=2, num_envs=1, seed=0)
    env.reset()
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (10 * 24, 9 * 24, 3)


def test_a_layout_file_loads_by_path(tmp_path: object) -> None:
    from pathlib import Path

    path = Path(str(tmp_path)) / "tiny.txt"
    path.write_text("0..\n.#.\n..1\n")
    env = make("gridworld", layout=str(path), agents=2, num_envs=4, seed=0)
    assert env.obs_dim == 2 * (3 + 3)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0.x\n..1\n", "bad character 'x' at line 1, column 3"),
        ("0..\n..2\n", "no goal for agent 1"),
        ("...\n...\n", "no goal digits"),
        ("0..\n..\n1..\n", "line 2 has 2 cells"),
        ("0.0\n1..\n", "second goal for agent 0 at line 1, column 3"),
    ],
)
def test_a_bad_layout_is_a_value_error_naming_the_place(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Layout.parse(text, "bad")


def test_unknown_envs_layouts_and_too_many_agents_are_value_errors() -> None:
    with pytest.raises(ValueError, match="known environments are gridworld, overcooked"):
        make("nope")
    with pytest.raises(ValueError, match="known layouts are isr"):
        make("gridworld", layout="nowhere")
    with pytest.raises(ValueError, match="supports 1 to 4 agents, got 5"):
        make("gridworld", layout="isr", agents=5)
    with pytest.raises(ValueError, match="unknown gridworld option 'horizn'"):
        make("gridworld", horizn=3)


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        (np.zeros((2, 3), dtype=np.int64), r"shape \(num_envs, agents\) = \(2, 2\)"),
        (np.array([[0, 5], [0, 0]]), r"action 5 out of range"),
        (np.array([[0, -1], [0, 0]]), r"action -1 out of range"),
        (np.array([[0.5, 0], [0, 0]]), r"must be integers"),
    ],
)
def test_bad_actions_are_value_errors(actions: np.ndarray, message: str) -> None:
    env = make("gridworld", layout="isr", agents=2, num_envs=2, seed=0)
    env.reset()
    with pytest.raises(ValueError, match=message):
        env.step(actions)
