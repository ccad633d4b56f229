"""The POGEMA-style square window (the safety view's tests are in test_local_view.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.envs import views
from shieldkit.envs.maps import random_map
from shieldkit.envs.views import SquareWindow, goal_direction, square_window
from tests.strategies import SEEDS


def _state(walls: np.ndarray, seed: int, k: int) -> np.ndarray:
    """Positions ``[1, K, 2]`` on distinct free cells."""
    rng = np.random.default_rng(seed)
    free = np.argwhere(~walls)
    return free[rng.choice(len(free), k, replace=False)][None]


GRID = random_map(9, 11, 0.25, seed=3).walls


def test_the_square_window_shows_obstacles_agents_and_the_goal_on_its_border() -> None:
    walls = np.zeros((4, 6), dtype=bool)
    walls[1, 3] = True
    pos = np.array([[[1, 2], [2, 1], [3, 5]]])
    goals = np.array([[[0, 5], [3, 0], [0, 0]]])
    win = square_window(walls, pos, goals, radius=1)
    assert win.shape == (1, 3, 3, 3, 3)
    assert win[0, 0, 0].tolist() == [[0, 0, 0], [0, 0, 1], [0, 0, 0]]
    assert win[0, 0, 1].tolist() == [[0, 0, 0], [0, 0, 0], [1, 0, 0]]
    # Goal (0, 5) is up 1 and right 3: clipped to the top-right corner.
    assert win[0, 0, 2].tolist() == [[0, 0, 1], [0, 0, 0], [0, 0, 0]]
    # Agent 2 in the bottom-right corner: the map's edge is an obstacle.
    assert win[0, 2, 0].tolist() == [[0, 0, 1], [0, 0, 1], [1, 1, 1]]
    assert goal_direction(pos, goals)[0].tolist() == [[1, 0, 0, 1], [0, 1, 1, 0], [1, 0, 1, 0]]


@given(SEEDS, st.integers(min_value=1, max_value=10), st.integers(min_value=0, max_value=4))
def test_both_obstacle_paths_and_both_joins_of_the_square_window_agree(
    seed: int, k: int, radius: int
) -> None:
    pos = _state(GRID, seed, k)
    goals = _state(GRID, seed + 7, k)
    w = GRID.shape[1]
    cells, gcells = pos[..., 0] * w + pos[..., 1], goals[..., 0] * w + goals[..., 1]
    # Two envs per batch (the second one's agents on the first one's goals), so that the env
    # offsets of the strip table are exercised too.
    both = np.concatenate([cells, gcells]), np.concatenate([gcells, cells])
    table = SquareWindow(GRID, radius)(cells, gcells)
    old_bytes, old_join = views.WALL_TABLE_BYTES, views.JOIN_AGENTS
    try:
        outs = []
        for wall_bytes, join in ((old_bytes, old_join), (0, old_join), (old_bytes, 0), (0, 0)):
            views.WALL_TABLE_BYTES, views.JOIN_AGENTS = wall_bytes, join
            outs.append(SquareWindow(GRID, radius)(*both))
    finally:
        views.WALL_TABLE_BYTES, views.JOIN_AGENTS = old_bytes, old_join
    for out in outs:
        assert np.array_equal(out[:1], table) and np.array_equal(out, outs[0])
    # The other-agent plane holds exactly the other agents within the window.
    side = 2 * radius + 1
    planes = table[0, :, side * side : 2 * side * side].reshape(k, side, side)
    for i in range(k):
        rel = pos[0] - pos[0, i]
        inside = (np.abs(rel) <= radius).all(axis=1) & (np.arange(k) != i)
        assert planes[i].sum() == inside.sum()
        assert planes[i][rel[inside, 0] + radius, rel[inside, 1] + radius].all()
