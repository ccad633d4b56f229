"""Local views (distance-2 window, 49-bit code) and the POGEMA-style square window."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.envs import views
from shieldkit.envs.maps import random_map
from shieldkit.envs.views import (
    AGENT,
    CODE_BITS,
    FROZEN,
    LOCAL_OFFSETS,
    LOWER_ID,
    WALL,
    LocalView,
    SquareWindow,
    decode_local,
    encode_local,
    goal_direction,
    local_view,
    manhattan_offsets,
    square_window,
)
from tests.strategies import SEEDS

# The picture legend: '#' wall, '.' empty, '@' me, 'a' an agent with a higher id than mine,
# 'b' one with a lower id; capitals are the same agents frozen on their goals.
LEGEND = {".": (0, 0, 0, 0), "#": (1, 0, 0, 0), "a": (0, 1, 0, 0), "b": (0, 1, 0, 1)}
LEGEND.update({"A": (0, 1, 1, 0), "B": (0, 1, 1, 1), "@": (0, 0, 0, 0)})


def _expected(picture: list[str]) -> np.ndarray:
    """bool ``[13, 4]`` read off a 5 x 5 picture centred on the agent."""
    return np.array([LEGEND[picture[2 + dr][2 + dc]] for dr, dc in LOCAL_OFFSETS], dtype=bool)


def _state(walls: np.ndarray, seed: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions ``[1, K, 2]`` on distinct free cells, frozen flags and ids of one state."""
    rng = np.random.default_rng(seed)
    free = np.argwhere(~walls)
    pos = free[rng.choice(len(free), k, replace=False)][None]
    return pos, rng.random((1, k)) < 0.4, rng.permutation(k)[None]


GRID = random_map(9, 11, 0.25, seed=3).walls


def test_the_offsets_are_the_own_cell_then_by_distance_then_row_then_column() -> None:
    assert LOCAL_OFFSETS[:5] == ((0, 0), (-1, 0), (0, -1), (0, 1), (1, 0))
    assert LOCAL_OFFSETS[5:] == (
        (-2, 0), (-1, -1), (-1, 1), (0, -2), (0, 2), (1, -1), (1, 1), (2, 0),
    )  # fmt: skip
    assert len(manhattan_offsets(3)) == 25
    assert CODE_BITS == 49


def test_a_hand_drawn_neighbourhood_gives_its_view() -> None:
    walls = np.zeros((5, 6), dtype=bool)
    walls[1, 1] = walls[3, 2] = True
    # Me (id 3) at (2, 2); id 5 at (0, 2); id 1 frozen at (3, 3); id 0 at (2, 4); id 2 at
    # (4, 5), outside the window; id 4 frozen at (1, 2).
    pos = np.array([[[2, 2], [0, 2], [3, 3], [2, 4], [4, 5], [1, 2]]])
    ids = np.array([[3, 5, 1, 0, 2, 4]])
    frozen = np.array([[False, False, True, False, False, True]])
    view = local_view(walls, pos, frozen, ids)
    picture = [
        "  a  ",
        " #A. ",
        "..@.b",
        " .#B ",
        "  .  ",
    ]
    assert np.array_equal(view.cells[0, 0], _expected(picture))
    assert not view.own_frozen[0, 0] and view.own_frozen[0, 2]


def test_cells_off_the_map_count_as_walls() -> None:
    walls = np.zeros((3, 3), dtype=bool)
    view = local_view(walls, np.array([[[0, 0]]]))
    picture = [
        "  #  ",
        " ### ",
        "##@..",
        " #.. ",
        "  .  ",
    ]
    assert np.array_equal(view.cells[0, 0], _expected(picture))


@given(SEEDS, st.integers(min_value=2, max_value=12))
def test_a_view_does_not_depend_on_agents_outside_its_window(seed: int, k: int) -> None:
    pos, frozen, ids = _state(GRID, seed, k)
    full = local_view(GRID, pos, frozen, ids)
    near = np.abs(pos[0] - pos[0, 0]).sum(axis=1) <= 2  # agent 0 and its neighbours
    sub = local_view(GRID, pos[:, near], frozen[:, near], ids[:, near])
    assert np.array_equal(sub.cells[0, 0], full.cells[0, 0])
    assert encode_local(sub)[0, 0] == encode_local(full)[0, 0]


@given(SEEDS, st.integers(min_value=2, max_value=12))
def test_renumbering_the_agents_changes_only_the_lower_id_channel(seed: int, k: int) -> None:
    pos, frozen, _ = _state(GRID, seed, k)
    perm = np.random.default_rng(seed + 1).permutation(k)
    before = local_view(GRID, pos, frozen)
    after = local_view(GRID, pos[:, perm], frozen[:, perm])
    # Agent perm[n] of the old numbering is agent n of the new one.
    old, new = before.cells[0, perm], after.cells[0]
    keep = [WALL, AGENT, FROZEN]
    assert np.array_equal(old[..., keep], new[..., keep])
    assert np.array_equal(before.own_frozen[0, perm], after.own_frozen[0])
    # With the old ids carried along as the priority order, nothing changes at all.
    same = local_view(GRID, pos[:, perm], frozen[:, perm], perm[None])
    assert np.array_equal(old, same.cells[0])


def test_renumbering_flips_the_lower_id_bit_of_a_neighbour() -> None:
    walls = np.zeros((3, 3), dtype=bool)
    pos = np.array([[[1, 1], [1, 2]]])
    first = local_view(walls, pos).cells[0, 1, LOCAL_OFFSETS.index((0, -1))]
    second = local_view(walls, pos[:, ::-1]).cells[0, 0, LOCAL_OFFSETS.index((0, -1))]
    assert first[LOWER_ID] and not second[LOWER_ID]


@given(SEEDS, st.integers(min_value=1, max_value=15))
def test_codes_round_trip_through_decode(seed: int, k: int) -> None:
    pos, frozen, ids = _state(GRID, seed, k)
    view = local_view(GRID, pos, frozen, ids)
    codes = encode_local(view)
    assert codes.dtype == np.int64 and codes.shape == (1, k)
    back = decode_local(codes)
    assert np.array_equal(back.cells, view.cells)
    assert np.array_equal(back.own_frozen, view.own_frozen)
    assert np.array_equal(encode_local(back), codes)


def test_each_bit_of_the_code_is_one_channel_of_one_cell() -> None:
    cells = np.zeros((13, 4), dtype=bool)
    cells[LOCAL_OFFSETS.index((0, 2)), AGENT] = True  # cell 9
    assert encode_local(LocalView(cells, np.array(True))) == 1 | (1 << (1 + 4 * 8 + AGENT))


@pytest.mark.parametrize(
    "code",
    [
        -1,
        1 << CODE_BITS,
        (1 << (1 + WALL)) | (1 << (1 + AGENT)),  # an agent on a wall
        1 << (1 + FROZEN),  # frozen with no agent
        1 << (1 + 4 * 3 + LOWER_ID),  # lower id with no agent
    ],
)
def test_a_code_no_map_produces_is_refused_by_decode(code: int) -> None:
    with pytest.raises(ValueError, match=f"not a local-view code: {code}"):
        decode_local(np.array([0, code]))


def test_encode_takes_only_distance_two_views() -> None:
    view = local_view(GRID, np.array([[[1, 1]]]), radius=1)
    with pytest.raises(ValueError, match="distance-2 views"):
        encode_local(view)


def test_bad_view_inputs_are_value_errors() -> None:
    with pytest.raises(ValueError, match="shape"):
        local_view(GRID, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="inside the 9x11 map"):
        local_view(GRID, np.array([[[9, 0]]]))
    with pytest.raises(ValueError, match="frozen must have shape"):
        local_view(GRID, np.array([[[0, 0]]]), frozen=np.zeros((1, 2), bool))
    with pytest.raises(ValueError, match="radius must be at least 0"):
        manhattan_offsets(-1)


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
def test_both_obstacle_paths_of_the_square_window_agree(seed: int, k: int, radius: int) -> None:
    pos, _, _ = _state(GRID, seed, k)
    goals, _, _ = _state(GRID, seed + 7, k)
    w = GRID.shape[1]
    cells, gcells = pos[..., 0] * w + pos[..., 1], goals[..., 0] * w + goals[..., 1]
    table = SquareWindow(GRID, radius)(cells, gcells)
    old = views.WALL_TABLE_BYTES
    try:
        views.WALL_TABLE_BYTES = 0
        strips = SquareWindow(GRID, radius)(cells, gcells)
    finally:
        views.WALL_TABLE_BYTES = old
    assert np.array_equal(table, strips)
    # The other-agent plane holds exactly the other agents within the window.
    side = 2 * radius + 1
    planes = table[0, :, side * side : 2 * side * side].reshape(k, side, side)
    for i in range(k):
        rel = pos[0] - pos[0, i]
        inside = (np.abs(rel) <= radius).all(axis=1) & (np.arange(k) != i)
        assert planes[i].sum() == inside.sum()
        assert planes[i][rel[inside, 0] + radius, rel[inside, 1] + radius].all()
