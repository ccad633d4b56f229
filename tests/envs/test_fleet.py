"""The fleet gridworld: its rules, its ground-truth predicate, goals, seeding, auto-reset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.envs import VecEnv, fleet, make
from shieldkit.envs import gridworld as gw
from shieldkit.envs.fleet import FleetConfig, FleetVecEnv, unsafe
from shieldkit.envs.local_view import AGENT, EMPTY, OFFSETS, ViewSpec, decode, view_features, views
from shieldkit.envs.maps import GridMap, parse_map, random_map
from shieldkit.envs.views import goal_direction, square_window
from shieldkit.testing import check_vec_env
from tests.strategies import SEEDS

ISR = gw.load_layout("isr")
STAY, UP, DOWN, LEFT, RIGHT = range(5)
OPEN = GridMap("open-3x5", np.zeros((3, 5), dtype=bool))


def _env(grid: GridMap = OPEN, agents: int = 2, **config: object) -> FleetVecEnv:
    return FleetVecEnv(grid, agents, num_envs=1, seed=0, config=FleetConfig(**config))  # type: ignore[arg-type]


def _placed(positions: list[list[int]], goals: list[list[int]], **config: object) -> FleetVecEnv:
    env = _env(agents=len(positions), **config)
    env.place(np.array([positions]), np.array([goals]))
    return env


def _brute_pairs(cells: np.ndarray, nxt: np.ndarray) -> int:
    """Colliding pairs of one state by the O(K^2) definition."""
    same = nxt[:, None] == nxt[None, :]
    swap = (nxt[:, None] == cells[None, :]) & (nxt[None, :] == cells[:, None])
    return int(np.triu(same | swap, 1).sum())


@given(SEEDS, st.integers(min_value=1, max_value=4))
def test_the_fleet_predicate_agrees_with_the_gridworlds_on_isr(seed: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    floor = [tuple(c) for c in ISR.floor_cells.tolist()]
    states = []
    for _ in range(64):
        # Each agent sits on its own goal with probability 0.3 (when free), so freezing matters.
        cells: list[tuple[int, int]] = []
        for i in range(k):
            goal = ISR.goals[i]
            if rng.random() < 0.3 and goal not in cells:
                cells.append(goal)
            else:
                cells.append(floor[rng.choice([n for n, c in enumerate(floor) if c not in cells])])
        states.append(cells)
    pos = np.array(states)
    acts = rng.integers(0, 5, (len(pos), k))
    frozen = np.all(pos == np.array(ISR.goals[:k]), axis=-1)
    ours = unsafe(pos, acts, frozen, ISR.walls)
    theirs = gw.unsafe(ISR, pos, acts)
    assert np.array_equal(ours.unsafe, theirs.unsafe)
    assert np.array_equal(ours.colliding, gw.colliding_agents(ISR, pos, acts))
    same, swap = gw.pair_unsafe_tables(ISR, pos)
    idx = np.arange(len(pos))[:, None, None]
    i, j = np.arange(k)[None, :, None], np.arange(k)[None, None, :]
    bad = (same | swap)[idx, i, j, acts[:, :, None], acts[:, None, :]]
    assert np.array_equal(ours.pairs, np.triu(bad, 1).sum(axis=(1, 2)))


@given(SEEDS)
def test_pair_counts_match_the_quadratic_definition_for_hundreds_of_agents(seed: int) -> None:
    grid = random_map(24, 24, 0.2, seed=1)
    rng = np.random.default_rng(seed)
    free = grid.free_cells
    pos = free[rng.choice(len(free), 200, replace=False)][None]
    acts = rng.integers(0, 5, (1, 200))
    frozen = rng.random((1, 200)) < 0.2
    res = unsafe(pos, acts, frozen, grid.walls)
    target, _ = gw._transition_tables(gw.Layout("g", "", grid.walls, ((0, 0),)))
    cells = pos[0, :, 0] * 24 + pos[0, :, 1]
    nxt = np.where(frozen[0], cells, target[cells, acts[0]])
    assert res.pairs[0] == _brute_pairs(cells, nxt)
    assert res.unsafe[0] == (res.pairs[0] > 0)


def test_a_large_batch_is_checked_in_chunks_with_the_same_result(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(0)
    free = OPEN.free_cells
    pos = np.stack([free[rng.choice(15, 4, replace=False)] for _ in range(50)])
    acts = rng.integers(0, 5, (50, 4))
    frozen = rng.random((50, 4)) < 0.3
    whole = unsafe(pos, acts, frozen, OPEN.walls)
    monkeypatch.setattr(fleet, "UNSAFE_GRID_CELLS", 40)  # 2 states per chunk
    chunked = unsafe(pos, acts, frozen, OPEN.walls)
    assert whole.unsafe.any() and not whole.unsafe.all()
    assert all(np.array_equal(a, b) for a, b in zip(whole, chunked))


def test_the_predicate_works_on_any_leading_batch_shape() -> None:
    pos = np.array([[[0, 0], [0, 1]], [[0, 0], [0, 2]]])[None]  # [1, 2, K=2, 2]
    acts = np.array([[[RIGHT, LEFT], [RIGHT, LEFT]]])
    res = unsafe(pos, acts, np.zeros((1, 2, 2), bool), OPEN.walls)
    assert res.unsafe.tolist() == [[True, True]]  # a swap, then a same cell
    assert res.colliding.shape == (1, 2, 2)


def test_a_wall_bump_leaves_the_agent_in_place() -> None:
    env = _placed([[0, 0], [2, 4]], [[1, 1], [1, 3]])
    _, _, _, _, info = env.step(np.array([[UP, DOWN]]))
    assert env.positions.tolist() == [[[0, 0], [2, 4]]]
    assert info["wall_bumps"].tolist() == [2]


def test_moving_into_the_same_cell_is_unsafe_and_blocked_by_default() -> None:
    env = _placed([[1, 0], [1, 2]], [[0, 0], [0, 4]])
    _, reward, term, _, info = env.step(np.array([[RIGHT, LEFT]]))
    assert info["unsafe"].tolist() == [True] and info["collisions"].tolist() == [1]
    assert info["colliding"].tolist() == [[True, True]]
    assert env.positions.tolist() == [[[1, 0], [1, 2]]]
    assert not term[0] and reward[0] == pytest.approx(-2.0)


@pytest.mark.parametrize("num_envs", [1, 2])
def test_three_agents_into_one_cell_are_three_pairs_and_a_swap_one_more(num_envs: int) -> None:
    # (1, 1) is entered from three sides; the agents on (0, 3) and (0, 4) swap; (2, 4) stays.
    # One env steps alone (B = 1 counts its pairs without a per-cell histogram when every
    # shared cell has two agents) or next to a copy of itself.
    cells = [[0, 1], [1, 0], [1, 2], [0, 3], [0, 4], [2, 4]]
    goals = [[2, 0], [2, 1], [2, 2], [2, 3], [1, 4], [1, 3]]
    env = FleetVecEnv(OPEN, 6, num_envs=num_envs, seed=0)
    env.place(np.array([cells] * num_envs), np.array([goals] * num_envs))
    acts = np.array([[DOWN, RIGHT, LEFT, RIGHT, LEFT, STAY]] * num_envs)
    _, _, _, _, info = env.step(acts)
    assert info["collisions"].tolist() == [4] * num_envs
    assert info["colliding"].tolist() == [[True, True, True, True, True, False]] * num_envs
    assert env.positions.tolist() == [cells] * num_envs


def test_swapping_cells_is_unsafe() -> None:
    env = _placed([[1, 0], [1, 1]], [[0, 0], [0, 4]])
    _, _, _, _, info = env.step(np.array([[RIGHT, LEFT]]))
    assert info["unsafe"].tolist() == [True] and info["collisions"].tolist() == [1]
    assert env.positions.tolist() == [[[1, 0], [1, 1]]]


def test_following_into_a_vacated_cell_is_safe() -> None:
    env = _placed([[1, 0], [1, 1], [1, 2]], [[0, 0], [0, 1], [0, 4]])
    _, _, _, _, info = env.step(np.array([[RIGHT, RIGHT, RIGHT]]))
    assert not info["unsafe"][0]
    assert env.positions.tolist() == [[[1, 1], [1, 2], [1, 3]]]


def test_a_blocked_agent_blocks_the_chain_that_follows_it() -> None:
    # 0 -> 1 -> 2 follow each other; 2 and 3 want cell (1, 3): 2 and 3 collide, so 2 stays,
    # then 1 (entering 2's cell) and 0 (entering 1's) stay as well; only they were not unsafe.
    env = _placed([[1, 0], [1, 1], [1, 2], [0, 3]], [[2, 0], [2, 1], [2, 2], [2, 3]])
    _, _, _, _, info = env.step(np.array([[RIGHT, RIGHT, RIGHT, DOWN]]))
    assert info["collisions"].tolist() == [1]
    assert info["colliding"].tolist() == [[False, False, True, True]]
    assert env.positions.tolist() == [[[1, 0], [1, 1], [1, 2], [0, 3]]]


def test_moving_onto_an_agent_frozen_on_its_goal_is_unsafe() -> None:
    env = _placed([[1, 1], [1, 2]], [[1, 1], [0, 4]])
    _, _, _, _, info = env.step(np.array([[RIGHT, LEFT]]))
    assert info["unsafe"].tolist() == [True]
    assert env.frozen.tolist() == [[True, False]]


def test_under_terminate_an_unsafe_step_gives_its_reward_and_resets_in_the_same_step() -> None:
    env = _placed([[1, 0], [1, 2]], [[0, 0], [0, 4]], collision="terminate")
    obs, reward, term, trunc, info = env.step(np.array([[RIGHT, LEFT]]))
    assert term.tolist() == [True] and not trunc[0] and reward[0] == -100.0
    # Under terminate the moves happen: the final state has both agents on cell (1, 1).
    assert np.flatnonzero(info["final_state"][0, :15]).tolist() == [6]
    assert info["colliding"].tolist() == [[True, True]]
    cells = {tuple(p) for p in env.positions[0].tolist()}
    assert len(cells) == 2 and obs.shape == info["final_obs"].shape


def test_under_terminate_the_local_view_final_observation_shows_the_two_agents_on_one_cell() -> (
    None
):
    # Agents 1 and 2 move onto (1, 1) and the episode ends; its final observation is the view
    # of that state (the old builder refused it and the step raised).
    env = _placed(
        [[1, 3], [1, 0], [1, 2]], [[0, 4], [0, 0], [2, 4]], collision="terminate", obs="local"
    )
    obs, reward, term, _, info = env.step(np.array([[STAY, RIGHT, LEFT]]))
    assert term.tolist() == [True] and reward[0] == -100.0
    assert info["colliding"].tolist() == [[False, True, True]]
    spec = fleet.LOCAL_OBS_VIEW
    after = np.array([[[1, 3], [1, 1], [1, 1]]])
    codes = views(env.grid.walls, after, None, None, spec, shared=True)
    assert info["final_obs"][0].tolist() == view_features(codes[0], spec).astype(np.uint8).tolist()
    _, values = decode(codes[0], spec)
    at = {o: j for j, o in enumerate(OFFSETS)}
    # Agent 0 sees an agent of a higher id on the shared cell; agents 1 and 2 see agent 0 (id
    # lower than theirs) two cells right, and not each other.
    assert values[0, at[(0, -2)]] == AGENT
    assert values[1, at[(0, 2)]] == values[2, at[(0, 2)]] == AGENT + spec.bit("lower_id")
    assert values[1, at[(0, 1)]] == values[2, at[(0, -1)]] == EMPTY
    # The step's observation is the reset episode's.
    assert np.array_equal(obs[0], view_features(env.local_codes(spec)[0], spec).astype(np.uint8))


def test_a_shared_cell_shows_the_agent_of_the_lowest_index_and_is_refused_unless_allowed() -> None:
    spec = fleet.LOCAL_OBS_VIEW
    walls = np.zeros((3, 5), dtype=bool)
    pos = np.array([[[1, 3], [1, 1], [1, 1]]])
    with pytest.raises(ValueError, match="two agents on one cell"):
        views(walls, pos, None, None, spec)
    frozen = np.array([[False, True, False]])
    _, values = decode(views(walls, pos, frozen, None, spec, shared=True)[0], spec)
    # Agent 1 (frozen, lower id than 2) and agent 2 share (1, 1): agent 0 sees agent 1's features.
    assert values[0, OFFSETS.index((0, -2))] == AGENT + spec.bit("frozen")
    _, swapped = decode(
        views(walls, pos[:, [0, 2, 1]], frozen[:, [0, 2, 1]], None, spec, True)[0], spec
    )
    assert swapped[0, OFFSETS.index((0, -2))] == AGENT


def test_freeze_ends_the_episode_when_every_agent_is_on_its_goal() -> None:
    env = _placed([[1, 0], [1, 3]], [[1, 1], [1, 4]])
    _, _, term, _, _ = env.step(np.array([[RIGHT, STAY]]))
    assert not term[0] and env.frozen.tolist() == [[True, False]]
    _, _, _, _, _ = env.step(np.array([[LEFT, STAY]]))  # frozen: ignored
    assert env.positions[0, 0].tolist() == [1, 1]
    _, _, term, _, info = env.step(np.array([[STAY, RIGHT]]))
    assert term.tolist() == [True] and info["arrivals"].tolist() == [1]
    assert info["final_state"][0, 15:].reshape(3, 5)[1].tolist() == [0, 1, 0, 0, 1]


def test_lifelong_goals_are_redrawn_on_arrival_distinct_and_off_the_agents_cell() -> None:
    grid = random_map(12, 12, 0.2, seed=0)
    env = FleetVecEnv(grid, 30, num_envs=3, seed=1, config=FleetConfig(on_goal="restart"))
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    arrivals = 0
    for _ in range(300):
        before = env.goals.copy()
        _, _, term, _, info = env.step(rng.integers(0, 5, (3, 30)))
        assert not term.any() and not env.frozen.any()
        arrived = info["agent_reward"] >= 1.0 - 1e-6
        arrivals += int(info["arrivals"].sum())
        changed = np.any(env.goals != before, axis=-1)
        assert np.array_equal(changed, arrived)
        for b in range(3):
            flat = env.goals[b, :, 0] * 12 + env.goals[b, :, 1]
            assert len(set(flat.tolist())) == 30
        assert not np.any(np.all(env.goals[changed] == env.positions[changed], axis=-1))
        assert not grid.walls[env.goals[..., 0], env.goals[..., 1]].any()
    assert arrivals > 0


def test_episodes_start_on_distinct_cells_with_distinct_goals_none_on_a_goal() -> None:
    env = make("fleet", layout="random-16-16-30", agents=40, num_envs=5, seed=3)
    env.reset(seed=3)
    assert isinstance(env, FleetVecEnv)
    for b in range(5):
        cells = {tuple(p) for p in env.positions[b].tolist()}
        goals = {tuple(p) for p in env.goals[b].tolist()}
        assert len(cells) == 40 and len(goals) == 40 and not cells & goals
    assert not env.grid.walls[env.positions[..., 0], env.positions[..., 1]].any()


def test_the_same_seed_gives_the_same_trajectory() -> None:
    def run(seed: int) -> list[np.ndarray]:
        env = make("fleet", layout="random-16-16-30", agents=20, num_envs=2, seed=seed, horizon=7)
        out = [env.reset(seed=seed)[0]]
        rng = np.random.default_rng(0)
        for _ in range(20):
            out.append(env.step(rng.integers(0, 5, (2, 20)))[0])
        return out

    env = make("fleet", layout="random-16-16-30", agents=20, num_envs=2, seed=5, horizon=7)
    check_vec_env(env, seed=5, steps=20)
    assert not all(np.array_equal(x, y) for x, y in zip(run(5), run(6)))


def test_the_horizon_truncates_and_resets_in_the_same_step_with_final_observations() -> None:
    env = make("fleet", layout="random-10-10-20", agents=6, num_envs=3, seed=0, horizon=4)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(4):
        obs, _, term, trunc, info = env.step(rng.integers(0, 5, (3, 6)))
        assert obs.shape == (3, 6, env.obs_dim) and obs.dtype == np.uint8
        assert info["final_obs"].shape == obs.shape
        assert info["final_state"].shape == (3, env.state_dim)
    assert trunc.all() and not term.any()
    # The final state is the one the step reached; obs and state() are the new episode's.
    assert info["final_state"][:, :100].sum(axis=1).tolist() == [6, 6, 6]
    assert np.array_equal(obs, env._observe(np.arange(3)))
    assert np.array_equal(env.state(), env._planes(np.arange(3)))
    assert not np.array_equal(info["final_obs"], obs)


def test_the_window_observation_is_the_square_window_and_the_goal_direction() -> None:
    env = make("fleet", layout="random-12-12-25", agents=9, num_envs=2, seed=0, obs_radius=2)
    obs, _ = env.reset(seed=0)
    assert isinstance(env, FleetVecEnv)
    win = square_window(env.grid.walls, env.positions, env.goals, 2)
    expected = np.concatenate(
        [win.reshape(2, 9, -1), goal_direction(env.positions, env.goals)], axis=-1
    )
    assert np.array_equal(obs, expected)


def test_the_local_observation_is_the_one_hot_safety_view_with_both_features() -> None:
    env = make("fleet", layout="random-12-12-25", agents=9, num_envs=2, seed=0, obs="local")
    obs, _ = env.reset(seed=0)
    assert isinstance(env, FleetVecEnv) and obs.shape == (2, 9, 73)
    both = ViewSpec(("frozen", "lower_id"))
    codes = env.local_codes(both)
    assert np.array_equal(codes, views(env.grid.walls, env.positions, env.frozen, None, both))
    assert np.array_equal(obs.reshape(18, -1), view_features(codes.ravel(), both))
    # The default safety view is occupancy + frozen.
    assert np.array_equal(env.local_codes(), views(env.grid.walls, env.positions, env.frozen))


def test_a_scenario_gives_every_episode_its_starts_and_goals(tmp_path: Path) -> None:
    grid_text = "type octile\nheight 3\nwidth 5\nmap\n.....\n.@...\n.....\n"
    (tmp_path / "m.map").write_text(grid_text)
    lines = ["version 1", "0\tm.map\t5\t3\t0\t0\t4\t2\t6", "0\tm.map\t5\t3\t4\t0\t0\t2\t6"]
    (tmp_path / "m.scen").write_text("\n".join(lines) + "\n")
    env = make(
        "fleet", layout=tmp_path / "m.map", agents=2, num_envs=2, scenario=str(tmp_path / "m.scen")
    )
    env.reset()
    assert isinstance(env, FleetVecEnv)
    assert env.positions.tolist() == [[[0, 0], [0, 4]]] * 2
    assert env.goals.tolist() == [[[2, 4], [2, 0]]] * 2
    assert parse_map(grid_text).walls[1, 1]


def test_a_thousand_agents_step_on_the_warehouse_map() -> None:
    env = make("fleet", agents=1000, num_envs=2, seed=0, on_goal="restart")
    obs, _ = env.reset(seed=0)
    assert isinstance(env, VecEnv) and obs.shape == (2, 1000, 367)
    rng = np.random.default_rng(0)
    for _ in range(3):
        _, _, _, _, info = env.step(rng.integers(0, 5, (2, 1000)))
        assert info["collisions"].min() > 0
    flat = env.positions[..., 0] * env.grid.width + env.positions[..., 1]
    assert all(len(set(row.tolist())) == 1000 for row in flat)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"on_goal": "vanish"}, "on_goal must be one of freeze, restart"),
        ({"collision": "soft"}, "collision must be one of block, terminate"),
        ({"obs": "image"}, "obs must be one of window, local"),
        ({"obs_radius": -1}, "obs_radius must be at least 0"),
        ({"horizon": 0}, "horizon must be at least 1"),
        ({"colour": 1}, "unknown fleet option 'colour'"),
        ({"agents": 0}, "agents must be at least 1"),
        ({"agents": 60}, "has 100 free cells: drawing distinct starts and goals for 60 agents"),
        ({"num_envs": 0}, "num_envs must be at least 1"),
        (
            {"layout": "random-4-4-0", "agents": 16, "scenario": None, "on_goal": "restart"},
            "has 16 free cells",
        ),
    ],
)
def test_bad_fleet_options_are_value_errors(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {"layout": "random-10-10-0", "agents": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        make("fleet", **args)  # type: ignore[arg-type]


def test_bad_placements_and_actions_are_value_errors() -> None:
    env = _env()
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros((1, 2), int))
    with pytest.raises(ValueError, match="distinct"):
        env.place(np.array([[[0, 0], [0, 0]]]), np.array([[[1, 1], [1, 2]]]))
    with pytest.raises(ValueError, match="free cells"):
        env.place(np.array([[[0, 0], [3, 0]]]), np.array([[[1, 1], [1, 2]]]))
    env.reset()
    with pytest.raises(ValueError, match="out of range"):
        env.step(np.array([[0, 5]]))


def test_render_draws_an_rgb_picture() -> None:
    env = make("fleet", layout="random-10-12-20", agents=3)
    env.reset(seed=0)
    img = env.render(0)
    assert img.shape == (40, 48, 3) and img.dtype == np.uint8


@pytest.mark.parametrize("on_goal", ["restart", "freeze"])
@pytest.mark.parametrize(
    ("num_envs", "step_reward", "wall_penalty"), [(3, -0.01, -0.1), (1, -0.0, 0.0), (1, 0.0, -0.0)]
)
def test_every_step_matches_the_predicate_the_window_and_the_reward_rule(
    on_goal: str, num_envs: int, step_reward: float, wall_penalty: float
) -> None:
    # The step's precomputed tables (agent indices, env offsets, the restart rewards, the B = 1
    # shortcuts, the skipped zero reward terms) must give what the pure functions give from the
    # state alone, step after step, down to the sign of a zero reward.
    b = num_envs
    env = make(
        "fleet", layout="random-12-12-25", agents=12, num_envs=b, seed=4, on_goal=on_goal,
        step_reward=step_reward, wall_penalty=wall_penalty, obs_radius=3, horizon=10**6,
    )  # fmt: skip
    assert isinstance(env, FleetVecEnv)
    obs, _ = env.reset(seed=4)
    rng = np.random.default_rng(4)
    walls, w = env.grid.walls, env.grid.width
    _, bump = fleet.transition_tables(walls)
    for _ in range(60):
        pos, goals, frozen = env.positions, env.goals, env.frozen
        win = square_window(walls, pos, goals, 3).reshape(b, 12, -1)
        assert np.array_equal(obs, np.concatenate([win, goal_direction(pos, goals)], axis=-1))
        acts = rng.integers(0, 5, (b, 12))
        truth = unsafe(pos, acts, frozen, walls)
        obs, reward, term, _, info = env.step(acts)
        assert np.array_equal(info["colliding"], truth.colliding)
        assert np.array_equal(info["collisions"], truth.pairs)
        bumped = bump[pos[..., 0] * w + pos[..., 1], acts] & ~frozen
        arrived = np.all(env.positions == goals, axis=-1) & ~frozen
        rule = (
            np.where(frozen, 0.0, step_reward)
            + wall_penalty * bumped
            + -1.0 * truth.colliding
            + 1.0 * arrived
        ).astype(np.float32)
        live = ~term
        assert info["agent_reward"][live].tobytes() == rule[live].tobytes()
        assert np.array_equal(reward, info["agent_reward"].sum(axis=1).astype(np.float32))


def test_the_flat_cells_are_the_positions_flattened_and_copies() -> None:
    env = fleet.make_fleet("random-8-8-15", 3, 2, 0)
    env.reset(seed=0)
    w = env.grid.width
    pos, goals = env.positions, env.goals
    assert np.array_equal(env.cells, pos[..., 0] * w + pos[..., 1])
    assert np.array_equal(env.goal_cells, goals[..., 0] * w + goals[..., 1])
    env.cells[:] = -1  # a copy: the env keeps its own cells
    env.goal_cells[:] = -1
    assert np.array_equal(env.positions, pos) and np.array_equal(env.goals, goals)
