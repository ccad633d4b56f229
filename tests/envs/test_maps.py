"""MovingAI .map/.scen reading (every bad input a one-line error) and the map generators."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shieldkit.envs import maps
from shieldkit.envs.maps import (
    load_map,
    parse_map,
    parse_scen,
    random_map,
    read_map,
    read_scen,
    warehouse_map,
)

SMALL = "type octile\nheight 3\nwidth 4\nmap\n.@G.\nS.TW\n..O.\n"
"""3 x 4: passable . G S (8 cells), obstacles @ T W O."""


def _scen_line(sx: int, sy: int, gx: int, gy: int, w: int = 4, h: int = 3) -> str:
    return f"0\tsmall.map\t{w}\t{h}\t{sx}\t{sy}\t{gx}\t{gy}\t3.0"


def test_a_map_reads_passable_and_obstacle_characters() -> None:
    grid = parse_map(SMALL, "small.map")
    assert (grid.height, grid.width) == (3, 4)
    expected = [[0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 1, 0]]
    assert np.array_equal(grid.walls, np.array(expected, dtype=bool))
    assert grid.num_free == 8


def test_a_map_round_trips_through_movingai_text() -> None:
    grid = random_map(9, 13, 0.3, seed=4)
    assert np.array_equal(parse_map(grid.to_movingai()).walls, grid.walls)


def test_a_map_file_reads_with_crlf_line_ends(tmp_path: Path) -> None:
    path = tmp_path / "small.map"
    path.write_bytes(SMALL.replace("\n", "\r\n").encode())
    assert read_map(path).num_free == 8


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("type grid\nheight 3\nwidth 4\nmap\n", "line 1: expected 'type octile'"),
        ("type octile\nheigth 3\nwidth 4\nmap\n", "line 2: expected 'height N'"),
        ("type octile\nheight 3\nwidth x\nmap\n", "line 3: expected 'width N'"),
        ("type octile\nheight 0\nwidth 4\nmap\n", "height 0 is outside 1..4096"),
        ("type octile\nheight 5000\nwidth 4\nmap\n", "height 5000 is outside 1..4096"),
        ("type octile\nheight 3\nwidth 4\ngrid\n", "line 4: expected 'map'"),
        ("type octile\nheight 3\nwidth 4\nmap\n....\n....\n", "2 grid lines, the header says height 3"),
        ("type octile\nheight 2\nwidth 4\nmap\n....\n...\n", "line 6: 3 characters, the header says width 4"),
        ("type octile\nheight 2\nwidth 4\nmap\n....\n.X..\n", "line 6, column 2: bad character 'X'"),
        ("type octile\nheight 1\nwidth 2\nmap\n..\n..\n", "line 6: text after the 1 grid lines"),
    ],
)  # fmt: skip
def test_a_bad_map_is_a_one_line_error_naming_file_and_line(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=r"^bad\.map: ") as err:
        parse_map(text, "bad.map")
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_a_map_file_over_the_size_limit_is_refused_unread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "big.map"
    path.write_text(SMALL)
    monkeypatch.setattr(maps, "MAX_FILE_BYTES", 10)
    with pytest.raises(ValueError, match=r"big.map: \d+ bytes is over the limit of 10 bytes"):
        read_map(path)


def test_a_missing_or_binary_map_file_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"nope\.map: cannot read"):
        read_map(tmp_path / "nope.map")
    (tmp_path / "bin.map").write_bytes(b"type octile\n\xff\n")
    with pytest.raises(ValueError, match=r"bin.map: not ASCII text \(byte 12\)"):
        read_map(tmp_path / "bin.map")


def test_a_scenario_gives_starts_and_goals_as_row_col() -> None:
    grid = parse_map(SMALL)
    text = "version 1\n" + _scen_line(0, 0, 3, 2) + "\n" + _scen_line(1, 1, 0, 2) + "\n"
    scen = parse_scen(text, grid)
    assert scen.num_agents == 2
    assert scen.starts.tolist() == [[0, 0], [1, 1]]
    assert scen.goals.tolist() == [[2, 3], [2, 0]]
    assert scen.map_file == "small.map"


def test_the_first_n_lines_give_an_n_agent_instance(tmp_path: Path) -> None:
    grid = parse_map(SMALL)
    lines = [_scen_line(0, 0, 3, 2), _scen_line(1, 1, 0, 2), _scen_line(3, 0, 1, 2)]
    path = tmp_path / "s.scen"
    path.write_text("version 1.0\n" + "\n".join(lines) + "\n")
    scen = read_scen(path, grid, agents=2)
    assert scen.starts.tolist() == [[0, 0], [1, 1]]


@pytest.mark.parametrize(
    ("body", "agents", "message"),
    [
        ("version 2\n", None, "line 1: expected 'version 1'"),
        ("version 1\n", None, "no agent lines"),
        ("version 1\n" + _scen_line(0, 0, 3, 2), 2, "1 agent lines, 2 agents asked for"),
        ("version 1\n" + _scen_line(0, 0, 3, 2), 0, "agents must be at least 1"),
        ("version 1\n0 small.map 4 3 0 0 3 2 3.0", None, "line 2: 1 tab-separated fields, expected 9"),
        ("version 1\n" + _scen_line(0, 0, 3, 2).replace("3.0", "x"), None, "line 2: a field is not a number"),
        ("version 1\n" + _scen_line(0, 0, 3, 2, w=5), None, "line 2: map size 5x3 (width x height)"),
        ("version 1\n" + _scen_line(4, 0, 3, 2), None, "line 2: start (4, 0) is outside the map"),
        ("version 1\n" + _scen_line(0, 0, 3, -1), None, "line 2: goal (3, -1) is outside the map"),
        ("version 1\n" + _scen_line(1, 0, 3, 2), None, "line 2: start (1, 0) is an obstacle"),
        ("version 1\n" + _scen_line(0, 0, 2, 1), None, "line 2: goal (2, 1) is an obstacle"),
        ("version 1\n" + _scen_line(0, 0, 3, 2) + "\n" + _scen_line(0, 0, 0, 2), None, "line 3: start (0, 0) repeats line 2"),
        ("version 1\n" + _scen_line(0, 0, 3, 2) + "\n" + _scen_line(1, 1, 3, 2), None, "line 3: goal (3, 2) repeats line 2"),
    ],
)  # fmt: skip
def test_a_bad_scenario_is_a_one_line_error_naming_file_and_line(
    body: str, agents: int | None, message: str
) -> None:
    with pytest.raises(ValueError, match=r"^bad\.scen: ") as err:
        parse_scen(body, parse_map(SMALL), agents, "bad.scen")
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def _components(walls: np.ndarray) -> int:
    """Connected free regions, counted by repeated flood fill (independent of the module)."""
    seen = walls.copy()
    count = 0
    while not seen.all():
        count += 1
        front = np.zeros_like(seen)
        r, c = np.argwhere(~seen)[0]
        front[r, c] = True
        while True:
            grow = front.copy()
            grow[1:] |= front[:-1]
            grow[:-1] |= front[1:]
            grow[:, 1:] |= front[:, :-1]
            grow[:, :-1] |= front[:, 1:]
            grow &= ~walls
            if (grow == front).all():
                break
            front = grow
        seen |= front
    return count


def test_the_default_warehouse_has_3869_connected_free_cells_in_61_by_129() -> None:
    grid = warehouse_map()
    assert (grid.height, grid.width, grid.num_free) == (61, 129, 3869)
    assert _components(grid.walls) == 1
    assert grid.name == "warehouse-10-20-10-2-1"


def test_warehouse_aisles_between_shelves_are_one_cell_wide() -> None:
    grid = warehouse_map()
    # Row 3 runs between the first and second shelf rows; rows 1-2 are shelves in the middle.
    assert not grid.walls[3].any()
    assert grid.walls[1:3, 10:20].all()
    assert not grid.walls[1:3, 20].any()
    assert not grid.walls[:, :10].any() and not grid.walls[:, -10:].any()


def test_the_shipped_warehouse_map_equals_its_generated_map() -> None:
    assert np.array_equal(load_map("warehouse-10-20-10-2-1").walls, warehouse_map().walls)


def test_generated_map_names_reproduce_their_maps() -> None:
    assert load_map("warehouse-4-3-2-1-1").num_free == warehouse_map(4, 3, 2, 1, 1).num_free
    assert np.array_equal(load_map("random-20-30-25-s3").walls, random_map(20, 30, 0.25, 3).walls)


def test_a_random_map_is_seeded_connected_and_near_its_density() -> None:
    a, b = random_map(64, 64, 0.3, seed=7), random_map(64, 64, 0.3, seed=7)
    assert np.array_equal(a.walls, b.walls)
    assert not np.array_equal(a.walls, random_map(64, 64, 0.3, seed=8).walls)
    assert _components(a.walls) == 1
    assert 0.6 * 64 * 64 < a.num_free < 0.71 * 64 * 64


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("no-such-map", "unknown map 'no-such-map'"),
        ("random-10-10-100", "density 100% must be below 100"),
        ("random-5000-10-30", "each side must be in 1..4096"),
        ("warehouse-0-1-1-1-1", "block_length must be at least 1"),
    ],
)
def test_bad_map_names_are_value_errors(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_map(spec)
