"""Grid maps for fleets: the MovingAI MAPF formats, and generated warehouse and random maps.

MovingAI ``.map``: four header lines ``type octile``, ``height H``, ``width W``, ``map``, then H
lines of W characters. ``.`` ``G`` ``S`` are passable; ``@`` ``O`` ``T`` (trees) ``W`` (water)
are obstacles; any other character is an error. Rows are lines, columns characters, (0, 0) is
the top-left, and positions here are ``(row, col)`` as in the gridworld.

MovingAI ``.scen``: a first line ``version 1`` (or ``version 1.0``), then one tab-separated
line per agent ``bucket map_file map_width map_height start_x start_y goal_x goal_y
optimal_length`` with x the column and y the row. The first N lines give an N-agent instance.

Reading is bounded: a file larger than ``MAX_FILE_BYTES`` or a map side above ``MAX_SIDE`` is
refused before anything is allocated for it. Every problem is a ``ValueError`` whose message
is one line naming the file and, where there is one, the line.

Generated maps (``warehouse_map``, ``random_map``) are plain ``GridMap`` values; ``load_map``
also builds them from their names (``warehouse-10-20-10-2-1``, ``random-64-64-30``), so a name
alone reproduces a map.
"""

from __future__ import annotations

import re
from collections import deque
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

MAX_FILE_BYTES = 64 * 1024 * 1024
"""Largest ``.map`` or ``.scen`` file read (64 MiB); larger files are refused unread."""
MAX_SIDE = 4096
"""Largest map height or width accepted (the largest MovingAI benchmark maps are 1024 cells)."""

PASSABLE = frozenset(".GS")
"""MovingAI characters of passable cells."""
OBSTACLES = frozenset("@OTW")
"""MovingAI characters of obstacles (``T`` trees and ``W`` water count as obstacles)."""

BUILTIN_MAPS = ("warehouse-10-20-10-2-1",)
"""Maps shipped as package data (``envs/layouts/NAME.map``); each equals its generated map."""

_WAREHOUSE = re.compile(r"^warehouse-(\d+)-(\d+)-(\d+)-(\d+)-(\d+)$")
_RANDOM = re.compile(r"^random-(\d+)-(\d+)-(\d+)(?:-s(\d+))?$")


@dataclass(frozen=True)
class GridMap:
    """A 4-connected grid of free cells and obstacles."""

    name: str
    """The map's name, or the path of the file it was read from."""
    walls: np.ndarray
    """bool ``[H, W]``, True on obstacles."""

    @property
    def height(self) -> int:
        """H, the number of rows."""
        return int(self.walls.shape[0])

    @property
    def width(self) -> int:
        """W, the number of columns."""
        return int(self.walls.shape[1])

    @property
    def free_cells(self) -> np.ndarray:
        """int ``[N_free, 2]``: every free cell ``(row, col)``, row-major."""
        return np.argwhere(~self.walls).astype(np.int64)

    @property
    def num_free(self) -> int:
        """The number of free cells."""
        return int((~self.walls).sum())

    def to_movingai(self) -> str:
        """The map in MovingAI ``.map`` text (``.`` free, ``@`` obstacle)."""
        rows = ["".join("@" if w else "." for w in row) for row in self.walls]
        return (
            f"type octile\nheight {self.height}\nwidth {self.width}\nmap\n" + "\n".join(rows) + "\n"
        )

    def to_text(self) -> str:
        """The grid alone, ``#`` obstacle and ``.`` free (the gridworld notation, no goals)."""
        return "\n".join("".join("#" if w else "." for w in row) for row in self.walls) + "\n"


@dataclass(frozen=True)
class Scenario:
    """An N-agent MAPF instance read from a ``.scen`` file."""

    name: str
    """The path of the file it was read from."""
    map_file: str
    """The map file named on the scenario's first agent line."""
    starts: np.ndarray
    """int ``[N, 2]``: start cell ``(row, col)`` of each agent."""
    goals: np.ndarray
    """int ``[N, 2]``: goal cell ``(row, col)`` of each agent."""
    optimal_lengths: np.ndarray
    """float ``[N]``: the optimal single-agent path length the file records."""

    @property
    def num_agents(self) -> int:
        """N, the number of agent lines read."""
        return int(self.starts.shape[0])


def _read_bounded(path: str | Path) -> str:
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise ValueError(f"{p}: cannot read ({exc.strerror or exc})") from None
    if not p.is_file():
        raise ValueError(f"{p}: not a file")
    if size > MAX_FILE_BYTES:
        raise ValueError(f"{p}: {size} bytes is over the limit of {MAX_FILE_BYTES} bytes")
    try:
        return p.read_bytes().decode("ascii")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{p}: not ASCII text (byte {exc.start})") from None


def _header_int(lines: list[str], index: int, key: str, name: str) -> int:
    line = lines[index].strip() if index < len(lines) else ""
    parts = line.split()
    if len(parts) != 2 or parts[0] != key or not parts[1].isdigit():
        raise ValueError(f"{name}: line {index + 1}: expected '{key} N', got {line[:40]!r}")
    value = int(parts[1])
    if not 1 <= value <= MAX_SIDE:
        raise ValueError(f"{name}: line {index + 1}: {key} {value} is outside 1..{MAX_SIDE}")
    return value


def parse_map(text: str, name: str = "<string>") -> GridMap:
    """Parse MovingAI ``.map`` text; ``ValueError`` naming the line of the first problem."""
    lines = text.replace("\r\n", "\n").split("\n")
    first = lines[0].strip() if lines else ""
    if first != "type octile":
        raise ValueError(f"{name}: line 1: expected 'type octile', got {first[:40]!r}")
    height = _header_int(lines, 1, "height", name)
    width = _header_int(lines, 2, "width", name)
    if len(lines) < 4 or lines[3].strip() != "map":
        got = lines[3].strip()[:40] if len(lines) > 3 else ""
        raise ValueError(f"{name}: line 4: expected 'map', got {got!r}")
    while lines and not lines[-1].strip():
        lines.pop()
    rows = lines[4 : 4 + height]
    if len(rows) < height:
        raise ValueError(f"{name}: {len(rows)} grid lines, the header says height {height}")
    if len(lines) > 4 + height:
        raise ValueError(f"{name}: line {5 + height}: text after the {height} grid lines")
    for r, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(
                f"{name}: line {r + 5}: {len(row)} characters, the header says width {width}"
            )
    chars = np.frombuffer("".join(rows).encode("ascii"), dtype=np.uint8).reshape(height, width)
    passable = np.isin(chars, np.frombuffer("".join(sorted(PASSABLE)).encode(), np.uint8))
    blocked = np.isin(chars, np.frombuffer("".join(sorted(OBSTACLES)).encode(), np.uint8))
    bad = ~(passable | blocked)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: line {r + 5}, column {c + 1}: bad character {chr(chars[r, c])!r} "
            "(passable: . G S; obstacles: @ O T W)"
        )
    return GridMap(name=name, walls=blocked)


def read_map(path: str | Path) -> GridMap:
    """Read a MovingAI ``.map`` file (at most ``MAX_FILE_BYTES``)."""
    return parse_map(_read_bounded(path), str(path))


def parse_scen(
    text: str, grid: GridMap, agents: int | None = None, name: str = "<string>"
) -> Scenario:
    """Parse MovingAI ``.scen`` text for ``grid``: the first ``agents`` lines (all when None).

    Checks every line read: nine tab-separated fields, the map size equal to ``grid``'s,
    starts and goals inside the map and on free cells, distinct starts and distinct goals.
    """
    lines = text.replace("\r\n", "\n").split("\n")
    first = lines[0].strip() if lines else ""
    if first not in ("version 1", "version 1.0"):
        raise ValueError(f"{name}: line 1: expected 'version 1', got {first[:40]!r}")
    body = [(i + 2, line) for i, line in enumerate(lines[1:]) if line.strip()]
    if agents is not None:
        if agents < 1:
            raise ValueError(f"{name}: agents must be at least 1, got {agents}")
        if len(body) < agents:
            raise ValueError(f"{name}: {len(body)} agent lines, {agents} agents asked for")
        body = body[:agents]
    if not body:
        raise ValueError(f"{name}: no agent lines")
    starts = np.empty((len(body), 2), np.int64)
    goals = np.empty((len(body), 2), np.int64)
    lengths = np.empty(len(body), np.float64)
    map_file = ""
    seen_start: dict[tuple[int, int], int] = {}
    seen_goal: dict[tuple[int, int], int] = {}
    for k, (lineno, line) in enumerate(body):
        fields = line.rstrip("\n").split("\t")
        if len(fields) != 9:
            raise ValueError(
                f"{name}: line {lineno}: {len(fields)} tab-separated fields, expected 9"
            )
        try:
            _bucket, width, height, sx, sy, gx, gy = (int(f) for f in fields[:1] + fields[2:8])
            lengths[k] = float(fields[8])
        except ValueError:
            raise ValueError(f"{name}: line {lineno}: a field is not a number") from None
        map_file = map_file or fields[1]
        if (height, width) != (grid.height, grid.width):
            raise ValueError(
                f"{name}: line {lineno}: map size {width}x{height} (width x height), "
                f"the map {grid.name} is {grid.width}x{grid.height}"
            )
        for what, x, y, seen in (("start", sx, sy, seen_start), ("goal", gx, gy, seen_goal)):
            if not (0 <= x < grid.width and 0 <= y < grid.height):
                raise ValueError(f"{name}: line {lineno}: {what} ({x}, {y}) is outside the map")
            if grid.walls[y, x]:
                raise ValueError(f"{name}: line {lineno}: {what} ({x}, {y}) is an obstacle")
            if (y, x) in seen:
                raise ValueError(
                    f"{name}: line {lineno}: {what} ({x}, {y}) repeats line {seen[(y, x)]}"
                )
            seen[(y, x)] = lineno
        starts[k] = (sy, sx)
        goals[k] = (gy, gx)
    return Scenario(
        name=name, map_file=map_file, starts=starts, goals=goals, optimal_lengths=lengths
    )


def read_scen(path: str | Path, grid: GridMap, agents: int | None = None) -> Scenario:
    """Read a MovingAI ``.scen`` file for ``grid`` (at most ``MAX_FILE_BYTES``)."""
    return parse_scen(_read_bounded(path), grid, agents, str(path))


def warehouse_map(
    block_length: int = 10,
    block_rows: int = 20,
    blocks_per_row: int = 10,
    block_height: int = 2,
    aisle: int = 1,
    side: int = 10,
    name: str | None = None,
) -> GridMap:
    """A warehouse-shaped map: a grid of shelf blocks between aisles, open areas at the sides.

    ``block_rows`` rows of ``blocks_per_row`` shelf blocks, each ``block_height`` x
    ``block_length`` cells, separated (and surrounded) by aisles ``aisle`` cells wide, with an
    open area ``side`` cells wide left and right (where the benchmark's docking stations are).
    Size: ``H = block_rows * (block_height + aisle) + aisle`` and
    ``W = 2 * side + blocks_per_row * (block_length + aisle) - aisle``. The defaults give 61 x
    129 with 3,869 free cells, all of them connected.

    The name follows ``warehouse-{block_length}-{block_rows}-{blocks_per_row}-{block_height}-
    {aisle}``, our reading of the MovingAI benchmark's ``warehouse-10-20-10-2-1`` (its real map
    is 63 x 161: the same shelves with wider open areas).
    """
    for key, value in (
        ("block_length", block_length),
        ("block_rows", block_rows),
        ("blocks_per_row", blocks_per_row),
        ("block_height", block_height),
        ("aisle", aisle),
    ):
        if value < 1:
            raise ValueError(f"warehouse {key} must be at least 1, got {value}")
    if side < 0:
        raise ValueError(f"warehouse side must be at least 0, got {side}")
    height = block_rows * (block_height + aisle) + aisle
    width = 2 * side + blocks_per_row * (block_length + aisle) - aisle
    if height > MAX_SIDE or width > MAX_SIDE:
        raise ValueError(f"warehouse map {height}x{width} is over {MAX_SIDE} cells a side")
    walls = np.zeros((height, width), dtype=bool)
    for r in range(block_rows):
        top = aisle + r * (block_height + aisle)
        for c in range(blocks_per_row):
            left = side + c * (block_length + aisle)
            walls[top : top + block_height, left : left + block_length] = True
    label = f"warehouse-{block_length}-{block_rows}-{blocks_per_row}-{block_height}-{aisle}"
    return GridMap(name=name or label, walls=walls)


def largest_component(walls: np.ndarray) -> np.ndarray:
    """bool ``[H, W]``: the free cells of the largest 4-connected free region."""
    height, width = walls.shape
    label = np.full(walls.shape, -1, dtype=np.int64)
    sizes: list[int] = []
    for start in map(tuple, np.argwhere(~walls)):
        if label[start] >= 0:
            continue
        comp = len(sizes)
        label[start] = comp
        queue, size = deque([start]), 0
        while queue:
            r, c = queue.popleft()
            size += 1
            for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                if 0 <= nr < height and 0 <= nc < width and not walls[nr, nc] and label[nr, nc] < 0:
                    label[nr, nc] = comp
                    queue.append((nr, nc))
        sizes.append(size)
    if not sizes:
        return np.zeros(walls.shape, dtype=bool)
    return label == int(np.argmax(sizes))


def random_map(
    height: int, width: int, density: float, seed: int = 0, connected: bool = True
) -> GridMap:
    """A map with each cell an obstacle with probability ``density`` (seeded).

    With ``connected`` the free cells outside the largest 4-connected region become obstacles,
    so that every goal is reachable from every start (POGEMA instead draws each agent's start
    and goal inside one component; the free-cell count is then a little below
    ``(1 - density) * H * W``).
    """
    if not (1 <= height <= MAX_SIDE and 1 <= width <= MAX_SIDE):
        raise ValueError(f"random map {height}x{width}: each side must be in 1..{MAX_SIDE}")
    if not 0.0 <= density < 1.0:
        raise ValueError(f"random map density must be in [0, 1), got {density}")
    walls = np.random.default_rng(seed).random((height, width)) < density
    if connected:
        walls = ~largest_component(walls)
    pct = round(density * 100)
    return GridMap(name=f"random-{height}-{width}-{pct}-s{seed}", walls=walls)


def load_map(spec: str | Path) -> GridMap:
    """A map by name or path.

    - a shipped map (``BUILTIN_MAPS``);
    - ``warehouse-L-R-N-h-a``: ``warehouse_map(L, R, N, h, a)``;
    - ``random-H-W-D`` or ``random-H-W-D-sSEED``: ``random_map(H, W, D / 100, SEED)``;
    - the path of a MovingAI ``.map`` file.
    """
    key = str(spec)
    if key in BUILTIN_MAPS:
        text = resources.files("shieldkit.envs").joinpath(f"layouts/{key}.map").read_text()
        return parse_map(text, key)
    m = _WAREHOUSE.match(key)
    if m:
        length, rows, per_row, block_h, aisle = (int(g) for g in m.groups())
        return warehouse_map(length, rows, per_row, block_h, aisle)
    m = _RANDOM.match(key)
    if m:
        h, w, d = (int(g) for g in m.groups()[:3])
        if d >= 100:
            raise ValueError(f"map {key!r}: density {d}% must be below 100")
        return random_map(h, w, d / 100.0, int(m.group(4) or 0))
    path = Path(key)
    if path.exists():
        return read_map(path)
    raise ValueError(
        f"unknown map {key!r}: known maps are {', '.join(BUILTIN_MAPS)}, "
        "warehouse-L-R-N-h-a, random-H-W-D[-sSEED], or the path of a MovingAI .map file"
    )


# -- distances -------------------------------------------------------------------------------
def distance_field(target: np.ndarray, goal: int) -> np.ndarray:
    """Shortest-path distance (in moves) of every cell to ``goal`` by breadth-first search over
    the wall-blocked moves ``target`` ``[H*W, A]`` (``envs.fleet.transition_tables``); cells
    that cannot reach it get ``H*W``. int64 ``[H*W]``. Moves are symmetric on a grid, so the
    distance from the goal is the distance to it."""
    n = target.shape[0]
    dist = np.full(n, n, dtype=np.int64)
    dist[goal] = 0
    frontier = np.array([goal], dtype=np.int64)
    d = 0
    while frontier.size:
        d += 1
        nxt = target[frontier, 1:].ravel()
        # Each new cell once: copies would multiply with the shortest paths in open areas.
        nxt = np.unique(nxt[dist[nxt] == n])
        dist[nxt] = d
        frontier = nxt
    return dist


class GoalDistances:
    """Distance fields per goal cell, computed once each (lifelong goals repeat)."""

    def __init__(self, target: np.ndarray) -> None:
        self.target = target
        """Wall-blocked moves ``[H*W, A]``."""
        self._cache: dict[int, np.ndarray] = {}

    def __call__(self, goal: int) -> np.ndarray:
        """The distance field of ``goal`` ``[H*W]``."""
        field_ = self._cache.get(goal)
        if field_ is None:
            field_ = self._cache[goal] = distance_field(self.target, goal)
        return field_
