"""What a fleet policy sees, batched over B environments and K agents (numpy only).

The **square window** (``square_window``, POGEMA's observation): the (2r + 1) x (2r + 1) cells
centred on the agent with channels obstacles (off the map counts), other agents, and the
agent's own goal (projected to the window's border when outside it); ``goal_direction`` adds
four bits (goal above, below, left, right of the agent). It is computed with one occupancy
grid per environment (O(B * K * S^2) gathers, never the K^2 agent pairs) and depends neither
on K nor on agent ids.

The safety view that shields read (the 12 cells at distance 1 or 2, with frozen and lower-id
features, one int64 code per agent) is defined once, in ``shieldkit.envs.local_view``.
"""

from __future__ import annotations

import numpy as np

from shieldkit.envs.base import constant

WALL_TABLE_BYTES = 64 * 1024 * 1024
"""Largest per-cell obstacle-window table a ``SquareWindow`` precomputes (else it gathers)."""
_ONE = constant(1, np.uint8)
_ZERO = constant(0, np.uint8)
JOIN_AGENTS = 2048
"""Most agents (B * K) whose window planes one ``np.concatenate`` joins (the fewest calls).
Past it each plane is written into the output and freed at once: the temporaries of a join
would outgrow what glibc's malloc keeps mapped between steps (its trim threshold), and every
step would fault their pages in again (B = 4, K = 1,000 on random-128-128-30: 4-9 ms a step
against 1.0-1.5)."""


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
        self._pcell = (rows + radius) * wp + cols + radius
        # A window is S strips of S cells, each strip a row of a "strip" table [cells, S]
        # (strip p = the S cells from padded cell p on): a plane is one row gather of S strips.
        self._strip_start = np.arange(-radius, radius + 1, dtype=np.int64) * wp - radius
        # An agent on padded cell p is entry (p - c, c) of the strip table, c = 0 .. S-1.
        self._strip_entry = -np.arange(side, dtype=np.int64) * (side - 1)
        flat = np.concatenate([pw.ravel(), np.ones(side, np.uint8)])
        strips = np.lib.stride_tricks.sliding_window_view(flat, side)[: pw.size]
        # Per-cell tables when they are small (each saves an add per plane and step, which at
        # K = 100 costs more than its work): each cell's whole obstacle plane (one contiguous row
        # per agent gathers fastest), its S strip starts and its S entries in the strip table.
        # Else the obstacle plane gathers strips and the indices are added up per call.
        self._wall_table: np.ndarray | None = None
        self._start_table: np.ndarray | None = None
        self._entry_table: np.ndarray | None = None
        if h * w * side * (side + 16) <= WALL_TABLE_BYTES:
            self._wall_table = strips[self._pcell[:, None] + self._strip_start].reshape(h * w, -1)
            self._start_table = self._pcell[:, None] + self._strip_start
            self._entry_table = self._pcell[:, None] * side + self._strip_entry
        self._wall_strips = strips.copy() if self._wall_table is None else strips[:0]
        self._agent_strips = np.zeros((0, side), dtype=np.uint8)
        self._agent_flat = self._agent_strips.reshape(-1)
        self._pcell_side = self._pcell * side
        # The goal plane and the four direction bits depend only on the goal's offset clipped to
        # [-(r + 1), r + 1] per axis (one wider than the window, so that r = 0 keeps the signs):
        # one table row per clipped offset. The row comes from one difference of per-cell keys
        # row * M + col (M = 2W - 1 tells every column difference apart), shifted to be
        # non-negative, through a table of the clipped offset's row.
        reach = radius + 1
        span = 2 * reach + 1
        clip = np.arange(-reach, reach + 1)
        cr, cc = (a.ravel() for a in np.meshgrid(clip, clip, indexing="ij"))
        goal_table = np.zeros((span * span, side * side + 4), dtype=np.uint8)
        inner = (np.clip(cr, -radius, radius) + radius) * side + np.clip(cc, -radius, radius)
        goal_table[np.arange(span * span), inner + radius] = 1
        goal_table[:, side * side :] = np.stack([cr < 0, cr > 0, cc < 0, cc > 0], axis=-1)
        self._goal_table = goal_table
        m = 2 * w - 1
        self._cell_key = rows * m + cols
        self._goal_key = self._cell_key + (h - 1) * m + (w - 1)
        clip_row = (np.clip(np.arange(-(h - 1), h), -reach, reach) + reach) * span
        clip_col = np.clip(np.arange(-(w - 1), w), -reach, reach) + reach
        self._goal_row = (clip_row[:, None] + clip_col[None, :]).ravel()
        # Per batch size B: each env's offset into the agent strips [B, 1], built once.
        self._env_offsets: dict[int, np.ndarray] = {}

    def _offsets(self, b: int) -> np.ndarray:
        hit = self._env_offsets.get(b)
        if hit is None:
            hit = self._env_offsets[b] = (np.arange(b, dtype=np.int64) * self._padded_size)[:, None]
        return hit

    def __call__(self, cells: np.ndarray, goals: np.ndarray) -> np.ndarray:
        b, k = cells.shape
        side = self.side
        s2 = side * side
        if self._agent_strips.shape[0] < b * self._padded_size:
            self._agent_strips = np.zeros((b * self._padded_size, side), dtype=np.uint8)
            self._agent_flat = self._agent_strips.reshape(-1)
        # 1-D tables by plain indexing, row tables by ndarray.take (each the cheaper there; not
        # np.take's wrapper), and no add of a zero offset at B = 1: at K = 100 each numpy
        # call's fixed cost is more than its work.
        if self._entry_table is not None and self._start_table is not None:
            entries = self._entry_table.take(cells, axis=0)
            starts = self._start_table.take(cells, axis=0)
        else:
            entries = self._pcell_side[cells][..., None] + self._strip_entry
            starts = self._pcell[cells][..., None] + self._strip_start
        if b > 1:
            offset = self._offsets(b)[..., None]
            entries += offset * side
            starts += offset
        # Mark every agent in the S strips that hold its cell, gather, unmark.
        flat = self._agent_flat
        flat[entries] = _ONE
        agents = self._agent_strips.take(starts, axis=0).reshape(b, k, s2)
        flat[entries] = _ZERO
        del entries, starts
        goal_rows = self._goal_row[self._goal_key[goals] - self._cell_key[cells]]
        if b * k <= JOIN_AGENTS:
            walls = self._walls(cells)
            agents[..., s2 // 2] = _ZERO  # the agent itself
            return np.concatenate((walls, agents, self._goal_table.take(goal_rows, axis=0)), -1)
        out = np.empty((b, k, self.obs_dim), dtype=np.uint8)
        out[..., s2 : 2 * s2] = agents
        del agents
        out[..., :s2] = self._walls(cells)
        out[..., s2 + s2 // 2] = _ZERO
        out[..., 2 * s2 :] = self._goal_table.take(goal_rows, axis=0)
        return out

    def _walls(self, cells: np.ndarray) -> np.ndarray:
        """The obstacle planes ``[B, K, S * S]`` of agents on ``cells`` ``[B, K]``."""
        if self._wall_table is not None:
            return self._wall_table.take(cells, axis=0)
        local = self._pcell[cells][..., None] + self._strip_start
        return self._wall_strips.take(local, axis=0).reshape(*cells.shape, -1)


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
