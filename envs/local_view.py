"""The safety view: what an agent sees of the cells where a collision with it is possible.

In the gridworld rules a collision (same next cell, or a swap) involves two agents whose
current cells are within Manhattan distance 2, so a shield that reads the 12 cells at distance
1 or 2 of its agent sees every agent it could collide with. The view of agent i is

- its own frozen flag (when the view has the ``frozen`` feature), and
- for each window cell, in the order of ``OFFSETS`` (sorted by (distance, d_row, d_col)):
  wall (off the map counts as wall), empty floor, or another agent with that agent's features:
  ``frozen`` (it stands frozen on its goal) and ``lower_id`` (its id is lower than agent i's; a
  relative priority, never an absolute id).

A view is one int64 code, mixed radix: ``code = own + n_own * sum_j v_j * R**j`` where ``own``
is the own frozen flag (``n_own`` = 2 with the ``frozen`` feature, else 1 and own = 0) and
``v_j`` the value of window cell j: 0 wall, 1 empty, ``2 + bits`` an agent, bit 0 the first
feature, bit 1 the second (in ``ViewSpec.features`` order), so ``R = 2 + 2**len(features)``.
``views`` computes the codes of every agent of a batch with occupancy-grid lookups, O(B * K)
(never the K^2 agent pairs), and never reads K or an absolute id.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

RADIUS = 2
"""Manhattan radius of the window: every cell where a collision partner can stand."""

OFFSETS: tuple[tuple[int, int], ...] = tuple(
    sorted(
        ((dr, dc) for dr in range(-2, 3) for dc in range(-2, 3) if 1 <= abs(dr) + abs(dc) <= 2),
        key=lambda o: (abs(o[0]) + abs(o[1]), o[0], o[1]),
    )
)
"""The 12 window offsets ``(d_row, d_col)``, sorted by (distance, d_row, d_col)."""

NUM_CELLS = len(OFFSETS)
FEATURES = ("frozen", "lower_id")
"""The agent features a view may record, in this order."""
DEFAULT_FEATURES: tuple[str, ...] = ("frozen",)
"""Occupancy + frozen: the view that matches freeze_on_goal gridworlds."""

WALL = 0
EMPTY = 1
AGENT = 2
"""Cell values: wall, empty floor; an agent is ``AGENT + feature bits``."""

_OFFSET_INDEX = {o: j for j, o in enumerate(OFFSETS)}


@dataclass(frozen=True)
class ViewSpec:
    """The definition of a safety view (recorded in every local shield file)."""

    features: tuple[str, ...] = DEFAULT_FEATURES
    """Agent features per window cell, a subsequence of ``FEATURES`` (``frozen``, ``lower_id``)."""

    def __post_init__(self) -> None:
        unknown = [f for f in self.features if f not in FEATURES]
        if unknown or len(set(self.features)) != len(self.features):
            raise ValueError(
                f"view features must be distinct names from {list(FEATURES)}, "
                f"got {list(self.features)}"
            )
        if list(self.features) != [f for f in FEATURES if f in self.features]:
            raise ValueError(f"view features must be in the order {list(FEATURES)}")

    @property
    def radix(self) -> int:
        """R, the number of values of one window cell."""
        return AGENT + (1 << len(self.features))

    @property
    def own_values(self) -> int:
        """The values of the own frozen flag: 2 with the ``frozen`` feature, else 1."""
        return 2 if "frozen" in self.features else 1

    @property
    def num_codes(self) -> int:
        """How many codes there are (an upper bound of every code, exclusive)."""
        return int(self.own_values * self.radix**NUM_CELLS)

    def bit(self, feature: str) -> int:
        """The value bit of ``feature`` in an agent cell (0 when the view lacks it)."""
        return 1 << self.features.index(feature) if feature in self.features else 0

    def to_json(self) -> dict[str, Any]:
        """The view definition as a shield file records it."""
        return {
            "radius": RADIUS,
            "offsets": [list(o) for o in OFFSETS],
            "features": list(self.features),
            "encoding": "own + n_own * sum_j v_j * R**j; v: 0 wall, 1 empty, 2 + feature bits",
        }

    @classmethod
    def from_json(cls, raw: Any) -> ViewSpec:
        """Read a recorded view; ValueError unless it is this module's window and features."""
        if not isinstance(raw, dict):
            raise ValueError("view must be a JSON object with radius, offsets and features")
        if raw.get("radius", RADIUS) != RADIUS:
            raise ValueError(f"view radius {raw.get('radius')!r}: only {RADIUS} is supported")
        offsets = raw.get("offsets")
        if offsets is not None and [tuple(o) for o in offsets] != list(OFFSETS):
            raise ValueError("view offsets differ from the safety view's window order")
        features = raw.get("features", list(DEFAULT_FEATURES))
        if not isinstance(features, list) or not all(isinstance(f, str) for f in features):
            raise ValueError("view features must be a list of names")
        return cls(tuple(features))


def frozen_flags(
    goals: np.ndarray, positions: np.ndarray, freeze_on_goal: bool = True
) -> np.ndarray:
    """Which agents stand frozen on their goals: ``goals`` int ``[K, 2]`` (agent k's goal),
    ``positions`` int ``[B, K, 2]`` -> bool ``[B, K]`` (all False without freeze_on_goal)."""
    positions = np.asarray(positions, dtype=np.int64)
    if not freeze_on_goal:
        return np.zeros(positions.shape[:2], dtype=bool)
    return np.all(positions == np.asarray(goals, dtype=np.int64)[None], axis=-1)


def views(
    walls: np.ndarray,
    positions: np.ndarray,
    frozen: np.ndarray | None = None,
    ids: np.ndarray | None = None,
    spec: ViewSpec = ViewSpec(),
    shared: bool = False,
) -> np.ndarray:
    """The view code of every agent: int64 ``[B, K]``.

    ``walls`` bool ``[H, W]``; ``positions`` int ``[B, K, 2]`` on distinct floor cells;
    ``frozen`` bool ``[B, K]`` (None: nobody); ``ids`` int ``[B, K]`` priorities, only compared
    with each other (None: the agent index). ValueError for an agent off the map, on a wall, or
    on another agent's cell, unless ``shared``: then agents may share a cell (the state right
    after a collision, which only a terminating step leaves), and a shared cell shows the agent
    of the lowest index there to the agents around it (an agent never sees its own cell, so the
    agents that share one do not see each other).
    """
    walls = np.asarray(walls, dtype=bool)
    pos = np.asarray(positions, dtype=np.int64)
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"positions must have shape [B, K, 2], got {list(pos.shape)}")
    b, k = pos.shape[:2]
    h, w = walls.shape
    fro = np.zeros((b, k), dtype=bool) if frozen is None else np.asarray(frozen, dtype=bool)
    pri = (
        np.broadcast_to(np.arange(k, dtype=np.int64), (b, k))
        if ids is None
        else np.asarray(ids, dtype=np.int64)
    )
    if fro.shape != (b, k) or pri.shape != (b, k):
        raise ValueError(f"frozen and ids must have shape [B, K] = [{b}, {k}]")
    r, c = pos[..., 0], pos[..., 1]
    if ((r < 0) | (r >= h) | (c < 0) | (c >= w)).any():
        raise ValueError("an agent position is off the map")
    if walls[r, c].any():
        raise ValueError("an agent position is on a wall")
    pad = np.ones((h + 2 * RADIUS, w + 2 * RADIUS), dtype=bool)
    pad[RADIUS : RADIUS + h, RADIUS : RADIUS + w] = walls
    occ = np.full((b, h + 2 * RADIUS, w + 2 * RADIUS), -1, dtype=np.int64)
    rows = np.broadcast_to(np.arange(b)[:, None], (b, k))
    agent = np.broadcast_to(np.arange(k)[None, :], (b, k))
    if shared:
        # The lowest index wins a shared cell: ufunc.at is unbuffered and order-free, where
        # an assignment's winner among repeated indices is unspecified.
        occ.fill(k)
        np.minimum.at(occ, (rows, r + RADIUS, c + RADIUS), agent)
        occ[occ == k] = -1
    else:
        occ[rows, r + RADIUS, c + RADIUS] = agent
        if (occ[rows, r + RADIUS, c + RADIUS] != agent).any():
            raise ValueError("two agents on one cell")
    # All 12 window cells of every agent at once: [B, K, 12] gathers.
    off = np.asarray(OFFSETS, dtype=np.int64)
    nr = (r + RADIUS)[..., None] + off[:, 0]
    nc = (c + RADIUS)[..., None] + off[:, 1]
    env = np.broadcast_to(np.arange(b)[:, None, None], nr.shape)
    other = occ[env, nr, nc]
    there = other >= 0
    safe = np.where(there, other, 0)
    bits = np.zeros(nr.shape, dtype=np.int64)
    f_bit, l_bit = spec.bit("frozen"), spec.bit("lower_id")
    if f_bit:
        bits |= np.where(fro[env, safe], f_bit, 0)
    if l_bit:
        bits |= np.where(pri[env, safe] < pri[..., None], l_bit, 0)
    value = np.where(there, AGENT + bits, np.where(pad[nr, nc], WALL, EMPTY))
    powers = spec.own_values * spec.radix ** np.arange(NUM_CELLS, dtype=np.int64)
    own = fro.astype(np.int64) if spec.own_values == 2 else np.zeros((b, k), dtype=np.int64)
    return np.asarray(own + (value * powers).sum(axis=-1), dtype=np.int64)


def decode(codes: np.ndarray, spec: ViewSpec = ViewSpec()) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of the encoding: int64 ``[N]`` -> (own frozen bool ``[N]``, values int ``[N, 12]``);
    ValueError for a code outside ``[0, spec.num_codes)``."""
    codes = np.asarray(codes, dtype=np.int64)
    if codes.size and (codes.min() < 0 or codes.max() >= spec.num_codes):
        bad = codes[(codes < 0) | (codes >= spec.num_codes)]
        raise ValueError(f"not a view code of this view: {int(bad.flat[0])}")
    own = (codes % spec.own_values).astype(bool)
    rest = codes // spec.own_values
    powers = spec.radix ** np.arange(NUM_CELLS, dtype=np.int64)
    values = (rest[..., None] // powers) % spec.radix
    return own, values


def encode(own: np.ndarray, values: np.ndarray, spec: ViewSpec = ViewSpec()) -> np.ndarray:
    """Codes of (own frozen ``[N]``, cell values ``[N, 12]``): the inverse of ``decode``."""
    powers = spec.radix ** np.arange(NUM_CELLS, dtype=np.int64)
    rest = (np.asarray(values, dtype=np.int64) * powers).sum(axis=-1)
    own_v = np.asarray(own, dtype=np.int64) if spec.own_values == 2 else 0
    return np.asarray(own_v + spec.own_values * rest, dtype=np.int64)


def view_features(codes: np.ndarray, spec: ViewSpec = ViewSpec()) -> np.ndarray:
    """The fixed feature vector of each view: float32 ``[N, 12 * R + (n_own - 1)]``, the one-hot
    value of every window cell, then the own frozen flag (with the ``frozen`` feature)."""
    own, values = decode(codes, spec)
    n = len(values)
    onehot = np.zeros((n, NUM_CELLS, spec.radix), dtype=np.float32)
    onehot[np.arange(n)[:, None], np.arange(NUM_CELLS)[None, :], values] = 1.0
    flat = onehot.reshape(n, NUM_CELLS * spec.radix)
    if spec.own_values == 2:
        flat = np.concatenate([flat, own[:, None].astype(np.float32)], axis=1)
    return flat


STEPS: tuple[tuple[int, int], ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))
"""The displacement of actions 1-4 (up, down, left, right; action 0 stays), as the
gridworld's ``MOVES``."""


def free_moves(codes: np.ndarray, spec: ViewSpec = ViewSpec()) -> np.ndarray:
    """The moves no other agent can make unsafe: bool ``[N, A]`` of view codes ``[N]``.

    Action a (1-4) is free in a view when its target cell is empty floor and none of the
    target's other three neighbours holds an agent that can move (an agent not marked frozen;
    without the ``frozen`` feature every agent can). All four neighbours of the target lie
    within distance 2, so the view decides it. A free move is safe whatever the others do:
    only an agent next to the target could also enter it, none is there but the mover, and an
    empty target rules out a swap. So adding free moves to any shield's sets keeps (1) and (2)
    (``verify.compositional`` re-checks it anyway). Column 0 (stay) is False.
    """
    _, values = decode(codes, spec)
    out = np.zeros((len(values), 1 + len(STEPS)), dtype=bool)
    still = spec.bit("frozen")
    for a, (dr, dc) in enumerate(STEPS, start=1):
        ok = values[:, _OFFSET_INDEX[dr, dc]] == EMPTY
        for nr, nc in STEPS:
            cell = (dr + nr, dc + nc)
            if cell == (0, 0):
                continue
            v = values[:, _OFFSET_INDEX[cell]]
            mover = v >= AGENT
            if still:
                mover &= ((v - AGENT) & still) == 0
            ok &= ~mover
        out[:, a] = ok
    return out


def feature_dim(spec: ViewSpec = ViewSpec()) -> int:
    """Length of ``view_features``'s vectors."""
    return NUM_CELLS * spec.radix + spec.own_values - 1


def wall_pattern(walls: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Which window cells are walls around each cell: ``cells`` int ``[N, 2]`` -> bool ``[N, 12]``."""
    walls = np.asarray(walls, dtype=bool)
    h, w = walls.shape
    pad = np.ones((h + 2 * RADIUS, w + 2 * RADIUS), dtype=bool)
    pad[RADIUS : RADIUS + h, RADIUS : RADIUS + w] = walls
    cells = np.asarray(cells, dtype=np.int64)
    off = np.asarray(OFFSETS, dtype=np.int64)
    rr = cells[:, None, 0] + RADIUS + off[None, :, 0]
    cc = cells[:, None, 1] + RADIUS + off[None, :, 1]
    return pad[rr, cc]


def all_views(pattern: np.ndarray, spec: ViewSpec = ViewSpec(), frozen: bool = True) -> np.ndarray:
    """Every view of an agent whose window has walls ``pattern`` bool ``[12]``: int64 codes,
    each floor cell empty or holding an agent with any features, and either own flag.
    ``frozen`` False leaves out every view with a frozen agent (nobody freezes without
    freeze_on_goal)."""
    f_bit = spec.bit("frozen")
    allow_f = frozen or not f_bit
    codes = np.arange(spec.own_values if allow_f else 1, dtype=np.int64)
    scale = spec.own_values
    floor_values = np.array(
        [
            v
            for v in range(EMPTY, spec.radix)
            if allow_f or not (v >= AGENT and (v - AGENT) & f_bit)
        ],
        dtype=np.int64,
    )
    for j in range(NUM_CELLS):
        if not pattern[j]:
            codes = (codes[:, None] + floor_values[None, :] * scale).ravel()
        scale *= spec.radix
    return codes


# -- pictures ----------------------------------------------------------------------------------
SIZE = 2 * RADIUS + 1
_CELL_CHARS = "#.AF*_?<>af"
_CENTER_CHARS = "@&?"


def picture(code: int, spec: ViewSpec = ViewSpec()) -> list[str]:
    """A view as a 5x5 picture: ``@`` me (``&`` when frozen), ``#`` wall, ``.`` empty, ``A`` an
    agent (``F`` frozen; lower case when its id is lower than mine), space outside the window."""
    own, values = decode(np.array([code]), spec)
    grid = [[" "] * SIZE for _ in range(SIZE)]
    grid[RADIUS][RADIUS] = "&" if own[0] else "@"
    f_bit, l_bit = spec.bit("frozen"), spec.bit("lower_id")
    for (dr, dc), v in zip(OFFSETS, values[0].tolist()):
        if v == WALL:
            ch = "#"
        elif v == EMPTY:
            ch = "."
        else:
            bits = v - AGENT
            ch = "F" if f_bit and bits & f_bit else "A"
            if l_bit and bits & l_bit:
                ch = ch.lower()
        grid[RADIUS + dr][RADIUS + dc] = ch
    return ["".join(row) for row in grid]


def _cell_char_values(ch: str, spec: ViewSpec) -> np.ndarray:
    """The values of one window cell a pattern character admits: bool ``[R]``."""
    f_bit, l_bit = spec.bit("frozen"), spec.bit("lower_id")
    agents = np.arange(AGENT, spec.radix)
    bits = agents - AGENT
    frozen = (bits & f_bit) != 0 if f_bit else np.zeros(len(bits), dtype=bool)
    lower = (bits & l_bit) != 0 if l_bit else np.zeros(len(bits), dtype=bool)
    out = np.zeros(spec.radix, dtype=bool)
    if ch in "Ff" and not f_bit:
        raise ValueError(f"pattern character {ch!r} needs the view feature 'frozen'")
    if ch in "af<>" and not l_bit:
        raise ValueError(f"pattern character {ch!r} needs the view feature 'lower_id'")
    pick = {
        "#": None,
        ".": None,
        "_": None,
        "?": None,
        "*": np.ones(len(bits), dtype=bool),
        "A": ~frozen,
        "F": frozen,
        "a": ~frozen & lower,
        "f": frozen & lower,
        "<": lower,
        ">": ~lower,
    }[ch]
    if ch in "#_?":
        out[WALL] = True
    if ch in "._?":
        out[EMPTY] = True
    if ch == "?":
        out[AGENT:] = True
    if pick is not None:
        out[agents[pick]] = True
    return out


def parse_picture(rows: Any, spec: ViewSpec = ViewSpec()) -> tuple[np.ndarray, np.ndarray]:
    """A 5x5 pattern -> (own flags it admits bool ``[n_own]``, cell values bool ``[12, R]``).

    Window cells: ``#`` wall, ``.`` empty, ``_`` no agent (wall or empty), ``A`` an agent that
    is not frozen, ``F`` a frozen one, ``*`` any agent, ``?`` anything; with ``lower_id``: ``a``
    / ``f`` (not frozen / frozen, id lower than mine), ``<`` any lower id, ``>`` any higher id.
    Centre: ``@`` me not frozen, ``&`` me frozen, ``?`` either (without the ``frozen`` feature
    ``@`` and ``?`` both mean me). Cells outside the window must be spaces. ValueError naming
    the row and column of a problem.
    """
    if (
        not isinstance(rows, list)
        or len(rows) != SIZE
        or not all(isinstance(s, str) and len(s) == SIZE for s in rows)
    ):
        raise ValueError(f"a pattern is a list of {SIZE} strings of {SIZE} characters")
    cells = np.zeros((NUM_CELLS, spec.radix), dtype=bool)
    own = np.zeros(spec.own_values, dtype=bool)
    for r, c in itertools.product(range(SIZE), range(SIZE)):
        ch = rows[r][c]
        where = f"row {r + 1}, column {c + 1}"
        off = (r - RADIUS, c - RADIUS)
        if off == (0, 0):
            if ch not in _CENTER_CHARS:
                raise ValueError(f"{where}: the centre is me: '@', '&' (frozen) or '?'")
            if ch == "&" and spec.own_values == 1:
                raise ValueError(f"{where}: '&' needs the view feature 'frozen'")
            if spec.own_values == 1 or ch == "?":
                own[:] = True
            else:
                own[1 if ch == "&" else 0] = True
        elif off in _OFFSET_INDEX:
            if ch not in _CELL_CHARS:
                raise ValueError(
                    f"{where}: {ch!r} is not a window cell character (one of {_CELL_CHARS!r})"
                )
            try:
                cells[_OFFSET_INDEX[off]] = _cell_char_values(ch, spec)
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
        elif ch != " ":
            raise ValueError(f"{where}: outside the window (distance > 2), must be a space")
    return own, cells


def matches(
    flags: np.ndarray, values: np.ndarray, own: np.ndarray, cells: np.ndarray, spec: ViewSpec
) -> np.ndarray:
    """Which decoded views (``decode``'s own flags ``[N]`` and values ``[N, 12]``; one decode
    serves many patterns) a parsed pattern admits -> bool ``[N]``."""
    ok = own[flags.astype(np.int64)] if spec.own_values == 2 else np.ones(len(values), bool)
    return np.asarray(ok & cells[np.arange(NUM_CELLS), values].all(axis=-1))
