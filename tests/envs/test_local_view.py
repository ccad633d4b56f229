"""The safety view: encoding round trip, and what a view must not depend on."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.envs.gridworld import load_layout
from shieldkit.envs.local_view import (
    NUM_CELLS,
    OFFSETS,
    ViewSpec,
    decode,
    encode,
    free_moves,
    parse_picture,
    picture,
    views,
)
from tests.strategies import SEEDS

ISR = load_layout("isr")
SPECS = st.sampled_from([ViewSpec(()), ViewSpec(("frozen",)), ViewSpec(("frozen", "lower_id"))])


def random_state(seed: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """K agents on distinct ISR floor cells and random frozen flags: [1, K, 2], [1, K]."""
    rng = np.random.default_rng(seed)
    floor = ISR.floor_cells
    pos = floor[rng.choice(len(floor), size=k, replace=False)][None]
    return pos, rng.random((1, k)) < 0.5


def test_the_window_is_the_twelve_cells_at_distance_one_or_two_in_order() -> None:
    assert len(OFFSETS) == NUM_CELLS == 12
    assert all(1 <= abs(r) + abs(c) <= 2 for r, c in OFFSETS)
    keys = [(abs(r) + abs(c), r, c) for r, c in OFFSETS]
    assert keys == sorted(keys)
    assert OFFSETS == (
        (-1, 0), (0, -1), (0, 1), (1, 0),
        (-2, 0), (-1, -1), (-1, 1), (0, -2), (0, 2), (1, -1), (1, 1), (2, 0),
    )  # fmt: skip


BOTH = ViewSpec(("frozen", "lower_id"))


def test_a_hand_drawn_neighbourhood_gives_its_picture() -> None:
    walls = np.zeros((5, 6), dtype=bool)
    walls[1, 1] = walls[3, 2] = True
    # Me (id 3) at (2, 2); id 5 at (0, 2); id 1 frozen at (3, 3); id 0 at (2, 4); id 2 at
    # (4, 5), outside the window; id 4 frozen at (1, 2).
    pos = np.array([[[2, 2], [0, 2], [3, 3], [2, 4], [4, 5], [1, 2]]])
    ids = np.array([[3, 5, 1, 0, 2, 4]])
    frozen = np.array([[False, False, True, False, False, True]])
    codes = views(walls, pos, frozen, ids, BOTH)[0]
    assert picture(int(codes[0]), BOTH) == [
        "  A  ",
        " #F. ",
        "..@.a",
        " .#f ",
        "  .  ",
    ]
    assert picture(int(codes[2]), BOTH)[2][2] == "&"


def test_cells_off_the_map_count_as_walls() -> None:
    code = views(np.zeros((3, 3), dtype=bool), np.array([[[0, 0]]]))[0, 0]
    assert picture(int(code)) == ["  #  ", " ### ", "##@..", " #.. ", "  .  "]


def test_renumbering_flips_the_lower_id_bit_of_a_neighbour() -> None:
    walls = np.zeros((3, 3), dtype=bool)
    pos = np.array([[[1, 1], [1, 2]]])
    first = views(walls, pos, spec=BOTH)[0, 1]
    second = views(walls, pos[:, ::-1], spec=BOTH)[0, 0]
    assert picture(int(first), BOTH)[2][1] == "a"
    assert picture(int(second), BOTH)[2][1] == "A"


def test_each_window_cell_is_one_digit_of_the_code() -> None:
    spec = ViewSpec(("frozen",))
    values = np.zeros((1, NUM_CELLS), dtype=np.int64)
    values[0, OFFSETS.index((0, 2))] = 2  # an agent that is not frozen, cell 8
    assert encode(np.array([True]), values, spec)[0] == 1 + 2 * (2 * 4**8)


@pytest.mark.parametrize("code", [-1, ViewSpec().num_codes])
def test_a_code_outside_the_view_is_refused_by_decode(code: int) -> None:
    with pytest.raises(ValueError, match=f"not a view code of this view: {code}"):
        decode(np.array([0, code]))


@given(spec=SPECS, seed=SEEDS)
def test_decoding_a_code_gives_back_its_own_flag_and_cell_values(spec: ViewSpec, seed: int) -> None:
    rng = np.random.default_rng(seed)
    own = rng.integers(0, spec.own_values, 50).astype(bool)
    values = rng.integers(0, spec.radix, (50, NUM_CELLS))
    got_own, got_values = decode(encode(own, values, spec), spec)
    assert np.array_equal(got_values, values)
    assert np.array_equal(got_own, own if spec.own_values == 2 else np.zeros(50, bool))
    # The codes of real views round trip too.
    pos, frozen = random_state(seed, 6)
    codes = views(ISR.walls, pos, frozen, None, spec)[0]
    assert codes.dtype == np.int64
    assert np.array_equal(encode(*decode(codes, spec), spec), codes)


@settings(max_examples=40)
@given(spec=SPECS, seed=SEEDS, k=st.integers(2, 12))
def test_a_view_ignores_agents_outside_its_window_and_the_number_of_agents(
    spec: ViewSpec, seed: int, k: int
) -> None:
    pos, frozen = random_state(seed, k)
    full = views(ISR.walls, pos, frozen, None, spec)[0]
    for i in range(k):
        near = np.abs(pos[0] - pos[0, i]).sum(axis=1) <= 2
        keep = np.flatnonzero(near)  # i itself and every agent its window shows
        # ids keep their relative order, so lower_id bits are unchanged.
        sub = views(ISR.walls, pos[:, keep], frozen[:, keep], keep[None], spec)[0]
        assert sub[list(keep).index(i)] == full[i]


@settings(max_examples=40)
@given(spec=SPECS, seed=SEEDS, k=st.integers(2, 10))
def test_renumbering_the_agents_changes_only_the_lower_id_bits(
    spec: ViewSpec, seed: int, k: int
) -> None:
    pos, frozen = random_state(seed, k)
    perm = np.random.default_rng(seed + 1).permutation(k)
    before = views(ISR.walls, pos, frozen, None, spec)[0]
    after = views(ISR.walls, pos[:, perm], frozen[:, perm], None, spec)[0]
    own_b, val_b = decode(before[perm], spec)
    own_a, val_a = decode(after, spec)
    assert np.array_equal(own_a, own_b)
    lower = spec.bit("lower_id")
    assert np.array_equal(strip(val_a, lower), strip(val_b, lower))
    if not lower:
        assert np.array_equal(after, before[perm])


def strip(values: np.ndarray, bit: int) -> np.ndarray:
    """Cell values with the ``bit`` feature cleared on agent cells."""
    return np.where(values >= 2, 2 + ((values - 2) & ~bit), values)


def test_two_agents_on_one_cell_or_on_a_wall_are_refused() -> None:
    with pytest.raises(ValueError, match="two agents on one cell"):
        views(ISR.walls, np.array([[[1, 1], [1, 1]]]))
    with pytest.raises(ValueError, match="wall"):
        views(ISR.walls, np.array([[[0, 0], [1, 1]]]))
    with pytest.raises(ValueError, match="off the map"):
        views(ISR.walls, np.array([[[-1, 0]]]))
    with pytest.raises(ValueError, match="positions must have shape"):
        views(ISR.walls, np.zeros((2, 2), dtype=np.int64))
    with pytest.raises(ValueError, match="frozen and ids must have shape"):
        views(ISR.walls, np.array([[[1, 1]]]), frozen=np.zeros((1, 2), bool))


def test_a_pattern_names_the_row_and_column_of_a_bad_character() -> None:
    rows = ["  ?  ", " ?x? ", "??@??", " ??? ", "  ?  "]
    with pytest.raises(ValueError, match="row 2, column 3"):
        parse_picture(rows)
    with pytest.raises(ValueError, match="outside the window"):
        parse_picture(["? ?  ", " ??? ", "??@??", " ??? ", "  ?  "])
    with pytest.raises(ValueError, match="lower_id"):
        parse_picture(["  <  ", " ??? ", "??@??", " ??? ", "  ?  "])


@settings(max_examples=30, deadline=None)
@given(spec=SPECS, seed=SEEDS, k=st.integers(2, 40))
def test_free_moves_never_collide_whatever_the_other_agents_do(
    spec: ViewSpec, seed: int, k: int
) -> None:
    from shieldkit.envs.fleet import transition_tables, unsafe

    rng = np.random.default_rng(seed)
    pos, frozen = random_state(seed, k)
    if "frozen" not in spec.features:
        frozen[:] = False
    free = free_moves(views(ISR.walls, pos, frozen, None, spec)[0], spec)
    walls_target, _ = transition_tables(ISR.walls)
    cells = pos[..., 0] * ISR.width + pos[..., 1]
    # Agents with a free move take one; every other agent does anything at all.
    acts = rng.integers(0, 5, (1, k))
    pick = rng.random((k, 5)) * free
    mover = free.any(axis=1) & (rng.random(k) < 0.7) & ~frozen[0]
    acts[0, mover] = pick[mover].argmax(axis=1)
    result = unsafe(pos, acts, frozen, ISR.walls)
    colliding = result.colliding[0]
    # A free mover is never in a colliding pair (others may collide among themselves).
    assert not colliding[mover].any()
    assert (walls_target[cells[0, mover], acts[0, mover]] != cells[0, mover]).all()


def test_free_moves_are_exactly_the_moves_of_the_hand_written_yield_rule() -> None:
    from pathlib import Path

    from shieldkit.local_shield import load_local_table

    rule = load_local_table(
        Path(__file__).parents[2] / "examples" / "local_rules" / "yield_contested_cells.json"
    )
    codes = np.random.default_rng(0).integers(0, rule.spec.num_codes, 50_000)
    assert np.array_equal(free_moves(codes, rule.spec)[:, 1:], rule.allowed_for_views(codes)[:, 1:])
    assert not free_moves(codes, rule.spec)[:, 0].any()
