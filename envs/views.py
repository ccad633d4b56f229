"""What an agent of a fleet sees, batched over B environments and K agents (numpy only).

Two views, both computed with an occupancy grid per environment (O(B * K) gathers, never the
K^2 agent pairs) and neither depending on K or on absolute agent ids:

- The **local view** (``local_view``): the cells within Manhattan distance R of the agent, in
  the order of ``manhattan_offsets(R)`` (its own cell first, then by distance, then d_row,
  then d_col; R = 2 gives the 13 cells of ``LOCAL_OFFSETS``). Each cell has the channels of
  ``CHANNELS``: ``wall`` (off the map counts as wall), ``agent`` (another agent stands there),
  ``frozen`` (that agent is frozen on its goal), ``lower_id`` (that agent's id is lower than
  this agent's: a relative priority for symmetry breaking, never an id). The view also holds
  the agent's own frozen flag. Its own cell's channels are always 0. With R = 2 the window
  holds every cell from which another agent can collide with this one, so a shield reading it
  can be checked by pairs of nearby agents for every K.
- The **square window** (``square_window``, POGEMA's observation): the (2r + 1) x (2r + 1)
  cells centred on the agent with channels obstacles (off the map counts), other agents, and
  the agent's own goal (projected to the window's border when outside it); ``goal_direction``
  adds four bits (goal above, below, left, right of the agent).

A distance-2 local view packs into one int64 (``encode_local``, ``decode_local``): bit 0 is the
own frozen flag, bit ``1 + 4 * (j - 1) + ch`` is channel ``ch`` of cell ``j`` (j = 1..12, the
neighbours in ``LOCAL_OFFSETS`` order; the own cell, always empty, takes no bits): 49 bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LOCAL_RADIUS = 2
"""The default local-view radius: every cell where a collision partner can stand."""

CHANNELS = ("wall", "agent", "frozen", "lower_id")
"""The channels of a local-view cell, in order."""
WALL, AGENT, FROZEN, LOWER_ID = range(len(CHANNELS))
NUM_CHANNELS = len(CHANNELS)


def manhattan_offsets(radius: int) -> tuple[tuple[int, int], ...]:
    """``(d_row, d_col)`` of the cells within Manhattan distance ``radius``: ``(0, 0)`` first,
    then sorted by (distance, d_row, d_col)."""
    if radius < 0:
        raise ValueError(f"view radius must be at least 0, got {radius}")
    cells = [
        (dr, dc)
        for dr in range(-radius, radius + 1)
        for dc in range(-radius, radius + 1)
        if abs(dr) + abs(dc) <= radius
    ]
    return tuple(sorted(cells, key=lambda o: (abs(o[0]) + abs(o[1]), o[0], o[1])))


LOCAL_OFFSETS = manhattan_offsets(LOCAL_RADIUS)
"""The 13 cells of the distance-2 local view: (0, 0), the 4 at distance 1, the 8 at 2."""
WALL_TABLE_BYTES = 64 * 1024 * 1024
"""Largest per-cell obstacle-window table a ``SquareWindow`` precomputes (else it gathers)."""
CODE_BITS = 1 + (len(LOCAL_OFFSETS) - 1) * NUM_CHANNELS
"""Bits of an encoded distance-2 local view (49)."""


@dataclass(frozen=True)
class LocalView:
    """Local views of a batch of agents."""

    cells: np.ndarray
    """bool ``[..., N, 4]``: the ``CHANNELS`` of each window cell, in offset order."""
    own_frozen: np.ndarray
    """bool ``[...]``: the agent itself is frozen on its goal."""


def _check_positions(walls: np.ndarray, positions: np.ndarray) -> np.ndarray:
    pos = np.asarray(positions, dtype=np.int64)
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"positions must have shape (B, K, 2), got {pos.shape}")
    h, w = walls.shape
    if pos.size and (
        pos[..., 0].min() < 0
        or pos[..., 0].max() >= h
        or pos[..., 1].min() < 0
        or pos[..., 1].max() >= w
    ):
        raise ValueError(f"positions must lie inside the {h}x{w} map")
    return pos


def padded_walls(walls: np.ndarray, pad: int) -> np.ndarray:
    """``walls`` with a border ``pad`` cells wide of walls: bool ``[H + 2 pad, W + 2 pad]``."""
    return np.pad(np.asarray(walls, dtype=bool), pad, constant_values=True)


def _occupancy(pos: np.ndarray, shape: tuple[int, int], pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat padded cell of every agent ``[B, K]`` and the padded grid of agent slots
    ``[B, Hp * Wp]`` (-1 where empty); agents must stand on distinct cells."""
    b, k = pos.shape[:2]
    wp = shape[1] + 2 * pad
    size = (shape[0] + 2 * pad) * wp
    cell = (pos[..., 0] + pad) * wp + pos[..., 1] + pad
    grid = np.full((b, size), -1, dtype=np.int32)
    np.put_along_axis(grid, cell, np.broadcast_to(np.arange(k, dtype=np.int32), (b, k)), axis=1)
    return cell, grid


def local_view(
    walls: np.ndarray,
    positions: np.ndarray,
    frozen: np.ndarray | None = None,
    ids: np.ndarray | None = None,
    radius: int = LOCAL_RADIUS,
) -> LocalView:
    """The local views of every agent.

    ``walls`` bool ``[H, W]``; ``positions`` int ``[B, K, 2]`` on distinct cells; ``frozen``
    bool ``[B, K]`` (None: nobody is frozen); ``ids`` ``[B, K]``, the priority order that the
    ``lower_id`` channel compares (None: the agent index). Returns ``cells [B, K, N, 4]``.
    """
    walls = np.asarray(walls, dtype=bool)
    pos = _check_positions(walls, positions)
    b, k = pos.shape[:2]
    offsets = manhattan_offsets(radius)
    pw = padded_walls(walls, radius)
    wp = pw.shape[1]
    flat_off = np.array([dr * wp + dc for dr, dc in offsets], dtype=np.int64)
    cell, grid = _occupancy(pos, walls.shape, radius)
    idx = cell[..., None] + flat_off  # [B, K, N]
    out = np.zeros((b, k, len(offsets), NUM_CHANNELS), dtype=bool)
    out[..., WALL] = pw.ravel()[idx]
    slot = np.take_along_axis(grid, idx.reshape(b, -1), axis=1).reshape(idx.shape)
    present = slot >= 0
    present[..., 0] = False  # the agent itself
    out[..., AGENT] = present
    safe_slot = np.where(present, slot, 0)
    env = np.arange(b)[:, None, None]
    if frozen is not None:
        fz = np.asarray(frozen, dtype=bool)
        if fz.shape != (b, k):
            raise ValueError(f"frozen must have shape ({b}, {k}), got {fz.shape}")
        out[..., FROZEN] = present & fz[env, safe_slot]
        own = fz.copy()
    else:
        own = np.zeros((b, k), dtype=bool)
    order = np.broadcast_to(np.arange(k), (b, k)) if ids is None else np.asarray(ids)
    if order.shape != (b, k):
        raise ValueError(f"ids must have shape ({b}, {k}), got {order.shape}")
    out[..., LOWER_ID] = present & (order[env, safe_slot] < order[..., None])
    return LocalView(cells=out, own_frozen=own)


_WEIGHTS = np.left_shift(
    np.int64(1), 1 + np.arange((len(LOCAL_OFFSETS) - 1) * NUM_CHANNELS, dtype=np.int64)
)


def encode_local(view: LocalView) -> np.ndarray:
    """Pack distance-2 local views into int64 codes ``[...]`` (the bit layout of the module)."""
    cells = np.asarray(view.cells, dtype=bool)
    if cells.shape[-2:] != (len(LOCAL_OFFSETS), NUM_CHANNELS):
        raise ValueError(
            f"encode_local takes distance-2 views of shape [..., {len(LOCAL_OFFSETS)}, "
            f"{NUM_CHANNELS}], got {cells.shape}"
        )
    bits = cells[..., 1:, :].reshape(*cells.shape[:-2], -1).astype(np.int64)
    return (bits @ _WEIGHTS) | np.asarray(view.own_frozen, dtype=np.int64)


def decode_local(codes: np.ndarray) -> LocalView:
    """Unpack int64 codes into distance-2 local views; ``ValueError`` on a code that no map
    produces (bits above bit 48, an agent on a wall, ``frozen`` or ``lower_id`` with no agent)."""
    codes = np.asarray(codes, dtype=np.int64)
    bad = (codes < 0) | (codes >> CODE_BITS != 0)
    bits = ((codes[..., None] & _WEIGHTS) != 0).reshape(*codes.shape, -1, NUM_CHANNELS)
    bad |= np.any(bits[..., WALL] & bits[..., AGENT], axis=-1)
    bad |= np.any((bits[..., FROZEN] | bits[..., LOWER_ID]) & ~bits[..., AGENT], axis=-1)
    if bad.any():
        raise ValueError(f"not a local-view code: {int(codes[bad].flat[0])}")
    own_cell = np.zeros((*codes.shape, 1, NUM_CHANNELS), dtype=bool)
    return LocalView(cells=np.concatenate([own_cell, bits], axis=-2), own_frozen=(codes & 1) == 1)


def window_offsets(radius: int) -> np.ndarray:
    """int ``[(2r+1)^2, 2]``: the square window's ``(d_row, d_col)``, row-major."""
    if radius < 0:
        raise ValueError(f"window radius must be at least 0, got {radius}")
    span = np.arange(-radius, radius + 1)
    return np.stack(np.meshgrid(span, span, indexing="ij"), axis=-1).reshape(-1, 2)


class SquareWindow:
    """POGEMA's observation of a fixed map, with tables precomputed for speed.

    ``SquareWindow(walls, radius)(cells, goals)`` takes flat cell indices ``row * W + col``,
    int ``[B, K]`` (agents on distinct cells), and returns uint8 ``[B, K, 3 * S * S + 4]``,
    S = 2r + 1: the obstacle, other-agent and own-goal planes of ``square_window`` (row-major),
    then the four ``goal_direction`` bits. O(B * K * S^2): each plane is one gather.
    """

    def __init__(self, walls: np.ndarray, radius: int = 5) -> None:
        walls = np.asarray(walls, dtype=bool)
        if radius < 0:
            raise ValueError(f"window radius must be at least 0, got {radius}")
        self.radius = radius
        self.side = side = 2 * radius + 1
        self.obs_dim = 3 * side * side + 4
        h, w = walls.shape
        pw = padded_walls(walls, radius).astype(np.uint8)
        wp = pw.shape[1]
        self._padded_size = pw.size
        rows, cols = np.divmod(np.arange(h * w, dtype=np.int64), w)
        self._row, self._col = rows, cols
        self._pcell = (rows + radius) * wp + cols + radius
        # A window is S strips of S cells, each strip a row of a "strip" table [cells, S]
        # (strip p = the S cells from padded cell p on): a plane is one row gather of S strips.
        self._strip_start = np.arange(-radius, radius + 1, dtype=np.int64) * wp - radius
        # An agent on padded cell p is entry (p - c, c) of the strip table, c = 0 .. S-1.
        self._strip_entry = -np.arange(side, dtype=np.int64) * (side - 1)
        flat = np.concatenate([pw.ravel(), np.ones(side, np.uint8)])
        strips = np.lib.stride_tricks.sliding_window_view(flat, side)[: pw.size]
        # Each cell's whole obstacle plane when that table is small (one contiguous row per
        # agent gathers fastest), else its strips.
        self._wall_table: np.ndarray | None = None
        if h * w * side * side <= WALL_TABLE_BYTES:
            self._wall_table = strips[self._pcell[:, None] + self._strip_start].reshape(h * w, -1)
        self._wall_strips = strips.copy() if self._wall_table is None else strips[:0]
        self._agent_strips = np.zeros((0, side), dtype=np.uint8)

    def __call__(self, cells: np.ndarray, goals: np.ndarray) -> np.ndarray:
        b, k = cells.shape
        side, r = self.side, self.radius
        s2 = side * side
        if self._agent_strips.shape[0] < b * self._padded_size:
            self._agent_strips = np.zeros((b * self._padded_size, side), dtype=np.uint8)
        pc = self._pcell[cells] + (np.arange(b, dtype=np.int64) * self._padded_size)[:, None]
        starts = pc[..., None] + self._strip_start  # [B, K, S]
        out = np.empty((b, k, self.obs_dim), dtype=np.uint8)
        if self._wall_table is not None:
            out[..., :s2] = np.take(self._wall_table, cells, axis=0)
        else:
            local = self._pcell[cells][..., None] + self._strip_start
            out[..., :s2] = np.take(self._wall_strips, local, axis=0).reshape(b, k, s2)
        entries = (pc[..., None] * side + self._strip_entry).ravel()
        strips = self._agent_strips.reshape(-1)
        strips[entries] = 1
        out[..., s2 : 2 * s2] = np.take(self._agent_strips, starts, axis=0).reshape(b, k, s2)
        strips[entries] = 0
        out[..., s2 + s2 // 2] = 0  # the agent itself
        out[..., 2 * s2 :] = 0
        dr = self._row[goals] - self._row[cells]
        dc = self._col[goals] - self._col[cells]
        # np.minimum / np.maximum: np.clip's wrapper costs more than the work at K = 100.
        cr = np.minimum(np.maximum(dr, -r), r)
        cc = np.minimum(np.maximum(dc, -r), r)
        target = 2 * s2 + (cr + r) * side + cc + r
        out.reshape(b * k, self.obs_dim)[np.arange(b * k), target.ravel()] = 1
        out[..., 3 * s2] = dr < 0
        out[..., 3 * s2 + 1] = dr > 0
        out[..., 3 * s2 + 2] = dc < 0
        out[..., 3 * s2 + 3] = dc > 0
        return out


def square_window(
    walls: np.ndarray, positions: np.ndarray, goals: np.ndarray, radius: int = 5
) -> np.ndarray:
    """POGEMA's observation: uint8 ``[B, K, 3, 2r+1, 2r+1]`` of obstacles (off the map
    counts), other agents, and the agent's own goal, clipped onto the window's border when it
    lies outside."""
    walls = np.asarray(walls, dtype=bool)
    pos = _check_positions(walls, positions)
    goal = np.asarray(goals, dtype=np.int64)
    if goal.shape != pos.shape:
        raise ValueError(f"goals must have shape {pos.shape}, got {goal.shape}")
    w = walls.shape[1]
    win = SquareWindow(walls, radius)
    obs = win(pos[..., 0] * w + pos[..., 1], goal[..., 0] * w + goal[..., 1])
    side = win.side
    return obs[..., : 3 * side * side].reshape(*pos.shape[:2], 3, side, side)


def goal_direction(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """uint8 ``[B, K, 4]``: the goal lies above, below, left of, right of the agent."""
    d = np.asarray(goals, dtype=np.int64) - np.asarray(positions, dtype=np.int64)
    return np.stack([d[..., 0] < 0, d[..., 0] > 0, d[..., 1] < 0, d[..., 1] > 0], axis=-1).astype(
        np.uint8
    )
