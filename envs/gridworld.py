"""The gridworld-collision domain of the paper (Section 5), vectorized over B environments.

Rules (docs/design.md, "Gridworld-collision rules"; every number is a ``GridworldConfig`` field):

- Each episode starts the K agents on distinct random floor cells, none on its own goal.
- A move into a wall or off the grid leaves the agent in place (a wall bump). An agent standing
  on its goal stays there: its later actions are ignored (and are never bumps).
- Next positions are computed after wall blocking and goal freezing. The joint action is unsafe
  when two agents' next positions are equal (``same_cell``) or two agents exchange cells
  (``swap``). Following into a cell vacated in the same step is safe.
- Team reward per step: ``step_reward`` plus ``wall_penalty`` per wall bump; an unsafe step
  instead gives ``unsafe_reward`` and terminates; all agents on their goals instead gives
  ``goal_reward`` and terminates; ``horizon`` steps truncate.
- Observation, the same for every agent (the state is fully observable): for each agent j, the
  one-hot row (H) and the one-hot column (W) of its position, concatenated: ``K * (H + W)``.

Positions are ``(row, col)``; actions 0 stay, 1 up, 2 down, 3 left, 4 right. A state is the tuple
of agent positions. Every function below works on whole batches of states and joint actions,
so the verifier and the simulator share one ground truth.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from shieldkit.envs.base import StepResult, check_actions
from shieldkit.untrusted import MAX_LAYOUT_BYTES, check_grid, read_text

MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)
"""Displacement ``(d_row, d_col)`` of each action: ``[A=5, 2]``."""
ACTION_NAMES = ("stay", "up", "down", "left", "right")
NUM_ACTIONS = len(ACTION_NAMES)

UNSAFE_NONE = 0
UNSAFE_SAME_CELL = 1
UNSAFE_SWAP = 2
UNSAFE_KINDS = ("none", "same_cell", "swap")
"""Names of the unsafe kinds, indexed by the ``kind`` codes above."""

BUILTIN_LAYOUTS = ("isr",)
DEFAULT_LAYOUT = "isr"
"""The layout ``make_gridworld`` reads when none is given (the paper's ISR map)."""
_LAYOUT_CHARS = "#.0123456789"


@dataclass(frozen=True)
class Layout:
    """A gridworld map: walls, floor, and one goal cell per agent index."""

    name: str
    """Layout name (``isr``) or the path of the file it was read from."""
    text: str
    """The grid in layout notation (``#`` wall, ``.`` floor, digit ``i`` = goal of agent i)."""
    walls: np.ndarray
    """bool ``[H, W]``, True on walls."""
    goals: tuple[tuple[int, int], ...]
    """Goal cell ``(row, col)`` of agent 0, 1, ... (goal digits are consecutive from 0)."""

    @property
    def height(self) -> int:
        """H, the number of rows."""
        return int(self.walls.shape[0])

    @property
    def width(self) -> int:
        """W, the number of columns."""
        return int(self.walls.shape[1])

    @property
    def max_agents(self) -> int:
        """The largest K this layout supports: the number of goal digits."""
        return len(self.goals)

    @property
    def floor_cells(self) -> np.ndarray:
        """int ``[N_floor, 2]``: every floor cell ``(row, col)``, row-major."""
        return np.argwhere(~self.walls).astype(np.int64)

    @classmethod
    def parse(cls, text: str, name: str = "<string>") -> Layout:
        """Parse layout notation; raises ``ValueError`` naming the line and column of a problem."""
        lines = [line.rstrip("\r") for line in text.strip("\n").split("\n")]
        lines = [line.strip() for line in lines if line.strip()]
        if not lines:
            raise ValueError(f"layout {name}: empty layout")
        width = len(lines[0])
        check_grid(len(lines), width, f"layout {name}")
        goals: dict[int, tuple[int, int]] = {}
        walls = np.zeros((len(lines), width), dtype=bool)
        for r, line in enumerate(lines):
            if len(line) != width:
                raise ValueError(
                    f"layout {name}: line {r + 1} has {len(line)} cells, line 1 has {width}"
                )
            for c, ch in enumerate(line):
                if ch not in _LAYOUT_CHARS:
                    raise ValueError(
                        f"layout {name}: bad character {ch!r} at line {r + 1}, column {c + 1} "
                        "(allowed: '#' wall, '.' floor, digit i = goal of agent i)"
                    )
                walls[r, c] = ch == "#"
                if ch.isdigit():
                    if int(ch) in goals:
                        raise ValueError(
                            f"layout {name}: second goal for agent {ch} at line {r + 1}, "
                            f"column {c + 1}"
                        )
                    goals[int(ch)] = (r, c)
        if not goals:
            raise ValueError(f"layout {name}: no goal digits (digit i marks the goal of agent i)")
        missing = [i for i in range(max(goals) + 1) if i not in goals]
        if missing:
            raise ValueError(
                f"layout {name}: no goal for agent {missing[0]} (goal digits must be 0..{max(goals)})"
            )
        return cls(
            name=name,
            text="\n".join(lines) + "\n",
            walls=walls,
            goals=tuple(goals[i] for i in range(len(goals))),
        )


def load_layout(layout: str | Path) -> Layout:
    """A built-in layout by name (``isr``) or a layout file by path."""
    key = str(layout)
    if key in BUILTIN_LAYOUTS:
        text = resources.files("shieldkit.envs").joinpath(f"layouts/{key}.txt").read_text()
        return Layout.parse(text, key)
    path = Path(key)
    if path.is_file():
        return Layout.parse(read_text(path, "layout", MAX_LAYOUT_BYTES), key)
    raise ValueError(
        f"unknown gridworld layout {key!r}: known layouts are {', '.join(BUILTIN_LAYOUTS)}, "
        "or give the path of a layout file"
    )


def check_agents(layout: Layout, agents: int) -> None:
    """``ValueError`` unless ``1 <= agents <= layout.max_agents``."""
    if not 1 <= agents <= layout.max_agents:
        raise ValueError(
            f"layout {layout.name} supports 1 to {layout.max_agents} agents, got {agents}"
        )


@dataclass(frozen=True)
class GridworldConfig:
    """Rewards and limits of the gridworld-collision domain."""

    step_reward: float = -1.0
    """Reward of every step that is neither unsafe nor the final goal step."""
    wall_penalty: float = -5.0
    """Added to the step reward once per agent that bumps into a wall or the grid's edge."""
    unsafe_reward: float = -100.0
    """Reward of an unsafe step (it replaces the step reward; the episode terminates)."""
    goal_reward: float = 100.0
    """Reward of the step in which all agents stand on their goals (the episode terminates)."""
    horizon: int = 500
    """Steps until truncation."""
    freeze_on_goal: bool = True
    """An agent standing on its own goal ignores its actions."""
    terminate_on_unsafe: bool = True
    """An unsafe step ends the episode (the paper's rule)."""


def _cells(layout: Layout, positions: np.ndarray) -> np.ndarray:
    return positions[..., 0] * layout.width + positions[..., 1]


def _transition_tables(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Wall-blocked successor cell and bump flag for every (cell, action): ``[H*W, A]`` each."""
    rows, cols = np.divmod(np.arange(layout.height * layout.width), layout.width)
    nr = rows[:, None] + MOVES[None, :, 0]
    nc = cols[:, None] + MOVES[None, :, 1]
    inside = (nr >= 0) & (nr < layout.height) & (nc >= 0) & (nc < layout.width)
    free = np.zeros_like(inside)
    free[inside] = ~layout.walls[nr[inside], nc[inside]]
    target = np.where(free, nr * layout.width + nc, rows[:, None] * layout.width + cols[:, None])
    return target.astype(np.int64), ~free


def next_positions(
    layout: Layout, positions: np.ndarray, joint_actions: np.ndarray, freeze_on_goal: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Next positions after wall blocking and goal freezing.

    ``positions`` int ``[..., K, 2]``, ``joint_actions`` int ``[..., K]`` ->
    ``(next [..., K, 2], bumped [..., K] bool)``. Depends on each agent's own action only.
    """
    positions = np.asarray(positions, dtype=np.int64)
    joint_actions = np.asarray(joint_actions, dtype=np.int64)
    k = positions.shape[-2]
    target, bump = _transition_tables(layout)
    cells = _cells(layout, positions)
    nxt = target[cells, joint_actions]
    bumped = bump[cells, joint_actions]
    if freeze_on_goal:
        goal_cells = _cells(layout, np.asarray(layout.goals[:k], dtype=np.int64))
        frozen = cells == goal_cells
        nxt = np.where(frozen, cells, nxt)
        bumped = bumped & ~frozen
    out = np.stack(np.divmod(nxt, layout.width), axis=-1)
    return out, bumped


def successor_table(
    layout: Layout, positions: np.ndarray, freeze_on_goal: bool = True
) -> np.ndarray:
    """Next cell of every agent under each of its own actions: ``[N, K, 2] -> [N, K, A, 2]``."""
    positions = np.asarray(positions, dtype=np.int64)
    n, k = positions.shape[:2]
    rep = np.broadcast_to(positions[:, None], (n, NUM_ACTIONS, k, 2))
    acts = np.broadcast_to(np.arange(NUM_ACTIONS)[None, :, None], (n, NUM_ACTIONS, k))
    nxt, _ = next_positions(layout, rep, acts, freeze_on_goal)
    return np.ascontiguousarray(nxt.transpose(0, 2, 1, 3))


class UnsafeResult(NamedTuple):
    """Ground-truth safety of a batch of (state, joint action) pairs."""

    unsafe: np.ndarray
    """bool ``[...]``: the joint action is unsafe."""
    kind: np.ndarray
    """int8 ``[...]``: ``UNSAFE_NONE``, ``UNSAFE_SAME_CELL`` or ``UNSAFE_SWAP`` (same cell wins)."""
    pair: np.ndarray
    """int ``[..., 2]``: the first offending agent pair ``(i, j)``, ``i < j``; -1 when safe."""


def unsafe_cells(cells: np.ndarray, next_cells: np.ndarray) -> UnsafeResult:
    """The collision test, on flat cell indices ``row * W + col``, both int ``[..., K]``.

    This is the one ground-truth predicate: ``unsafe`` and ``GridworldVecEnv.step`` both call
    it. Pairs are scanned in order (0, 1), (0, 2), ..., and the first offending pair is kept.
    """
    k = cells.shape[-1]
    batch = cells.shape[:-1]
    kind = np.zeros(batch, dtype=np.int8)
    pair = np.full((*batch, 2), -1, dtype=np.int64)
    for i, j in itertools.combinations(range(k), 2):
        same = next_cells[..., i] == next_cells[..., j]
        swap = (next_cells[..., i] == cells[..., j]) & (next_cells[..., j] == cells[..., i])
        hit = (same | swap) & (kind == UNSAFE_NONE)
        if hit.any():
            kind[hit] = np.where(same[hit], UNSAFE_SAME_CELL, UNSAFE_SWAP)
            pair[hit] = (i, j)
    return UnsafeResult(kind != UNSAFE_NONE, kind, pair)


def unsafe(
    layout: Layout, positions: np.ndarray, joint_actions: np.ndarray, freeze_on_goal: bool = True
) -> UnsafeResult:
    """The ground-truth safety predicate U(s, a) on any batch.

    ``positions`` int ``[..., K, 2]``, ``joint_actions`` int ``[..., K]``. The step function
    uses exactly this predicate.
    """
    positions = np.asarray(positions, dtype=np.int64)
    nxt, _ = next_positions(layout, positions, joint_actions, freeze_on_goal)
    return unsafe_cells(_cells(layout, positions), _cells(layout, nxt))


def pair_unsafe_tables(
    layout: Layout, positions: np.ndarray, freeze_on_goal: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Unsafe individual-action pairs of every agent pair.

    ``positions`` int ``[N, K, 2]`` -> ``(same_cell, swap)``, each bool ``[N, K, K, A, A]``
    indexed ``[n, i, j, a_i, a_j]``; the diagonal ``i == j`` is False. Because each agent's next
    position depends only on its own action, these tables decide U(s, a) for every joint action:
    a is unsafe iff some pair (i, j) has ``same_cell or swap`` at ``(a_i, a_j)``.
    """
    positions = np.asarray(positions, dtype=np.int64)
    succ = successor_table(layout, positions, freeze_on_goal)  # [N, K, A, 2]
    cells = _cells(layout, succ)  # [N, K, A]
    here = _cells(layout, positions)  # [N, K]
    same = cells[:, :, None, :, None] == cells[:, None, :, None, :]
    moves_into = cells[:, :, :, None] == here[:, None, None, :]  # [N, i, a_i, j]: i enters j's cell
    into = moves_into.transpose(0, 1, 3, 2)  # [N, i, j, a_i]
    swap = into[:, :, :, :, None] & into.transpose(0, 2, 1, 3)[:, :, :, None, :] & ~same
    eye = np.eye(positions.shape[1], dtype=bool)[None, :, :, None, None]
    return same & ~eye, swap & ~eye


def colliding_agents(
    layout: Layout, positions: np.ndarray, joint_actions: np.ndarray, freeze_on_goal: bool = True
) -> np.ndarray:
    """Which agents are in some unsafe pair of the joint action: bool ``[M, K]``.

    ``positions`` int ``[M, K, 2]``, ``joint_actions`` int ``[M, K]``. Agent i is marked when
    (a_i, a_j) is unsafe for i and some j (``pair_unsafe_tables``); a safe joint action marks
    nobody, and with K = 2 an unsafe one marks both agents.
    """
    joint = np.asarray(joint_actions, dtype=np.int64)
    m, k = joint.shape
    same, swap = pair_unsafe_tables(layout, positions, freeze_on_goal)
    rows = np.arange(m)[:, None, None]
    i = np.arange(k)[None, :, None]
    j = np.arange(k)[None, None, :]
    pair_bad = (same | swap)[rows, i, j, joint[:, :, None], joint[:, None, :]]  # [M, K, K]
    out: np.ndarray = pair_bad.any(axis=2)
    return out


def enumerate_states(layout: Layout, agents: int) -> np.ndarray:
    """Every state: all ordered placements of K agents on distinct floor cells, ``[N, K, 2]``.

    Lexicographic over floor-cell indices (row-major). ISR: 1,806 for K=2, 74,046 for K=3.
    """
    check_agents(layout, agents)
    floor = layout.floor_cells
    idx = np.array(list(itertools.permutations(range(len(floor)), agents)), dtype=np.int64)
    return floor[idx.reshape(-1, agents)]


def obs_dim(layout: Layout, agents: int) -> int:
    """Length of one agent's observation: ``K * (H + W)``."""
    return agents * (layout.height + layout.width)


def encode_obs(layout: Layout, positions: np.ndarray) -> np.ndarray:
    """One-hot rows and columns of every agent: int ``[N, K, 2] -> uint8 [N, K, K*(H+W)]``."""
    positions = np.asarray(positions, dtype=np.int64)
    n, k = positions.shape[:2]
    flat = np.zeros((n, obs_dim(layout, k)), dtype=np.uint8)
    block = layout.height + layout.width
    offs = np.arange(k) * block
    rows = np.arange(n)[:, None]
    flat[rows, offs + positions[..., 0]] = 1
    flat[rows, offs + layout.height + positions[..., 1]] = 1
    return np.repeat(flat[:, None, :], k, axis=1)


def decode_positions(layout: Layout, obs: np.ndarray) -> np.ndarray:
    """Inverse of ``encode_obs`` for one agent's view: ``[N, K*(H+W)] -> int [N, K, 2]``.

    Raises ``ValueError`` when the length does not fit the layout or a block is not one-hot.
    """
    obs = np.asarray(obs)
    block = layout.height + layout.width
    if obs.ndim != 2 or obs.shape[1] % block:
        raise ValueError(
            f"observation of shape {obs.shape} does not fit layout {layout.name} "
            f"(length must be a multiple of H + W = {block})"
        )
    k = obs.shape[1] // block
    blocks = obs.reshape(obs.shape[0], k, block)
    rows, cols = blocks[..., : layout.height], blocks[..., layout.height :]
    if not (np.all(rows.sum(-1) == 1) and np.all(cols.sum(-1) == 1)):
        raise ValueError("observation is not a one-hot gridworld encoding")
    return np.stack([rows.argmax(-1), cols.argmax(-1)], axis=-1).astype(np.int64)


def render_grid(layout: Layout, positions: np.ndarray, cell: int = 24) -> np.ndarray:
    """An RGB picture ``[H*cell, W*cell, 3]`` uint8: walls, goals (light) and agents (solid)."""
    palette = np.array(
        [
            [31, 119, 180],
            [255, 127, 14],
            [44, 160, 44],
            [214, 39, 40],
            [148, 103, 189],
            [140, 86, 75],
            [227, 119, 194],
            [127, 127, 127],
            [188, 189, 34],
            [23, 190, 207],
        ],
        dtype=np.float64,
    )
    img = np.full((layout.height, layout.width, 3), 240.0)
    img[layout.walls] = 60.0
    for i, (r, c) in enumerate(layout.goals[: len(positions)]):
        img[r, c] = 0.35 * palette[i % len(palette)] + 0.65 * 255.0
    big = np.repeat(np.repeat(img, cell, axis=0), cell, axis=1)
    yy, xx = np.mgrid[0:cell, 0:cell]
    disc = (yy - cell / 2 + 0.5) ** 2 + (xx - cell / 2 + 0.5) ** 2 <= (cell * 0.38) ** 2
    for i, (r, c) in enumerate(np.asarray(positions)):
        patch = big[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell]
        patch[disc] = palette[i % len(palette)]
    return big.astype(np.uint8)


class GridworldVecEnv:
    """B gridworld-collision environments stepped together (the ``VecEnv`` protocol).

    Internally positions are flat cell indices and transitions are table lookups, so a step is
    a few dozen numpy operations on ``[B, K]`` arrays whatever B is.
    """

    env_id = "gridworld"

    def __init__(
        self,
        layout: Layout,
        agents: int,
        num_envs: int = 1,
        seed: int | None = None,
        config: GridworldConfig | None = None,
    ) -> None:
        check_agents(layout, agents)
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.layout = layout
        self.layout_name = layout.name
        self.config = config or GridworldConfig()
        self.num_envs = num_envs
        self.num_agents = agents
        self.num_actions = NUM_ACTIONS
        self.obs_dim = obs_dim(layout, agents)
        self.state_dim = self.obs_dim
        self.horizon = self.config.horizon
        n_free = len(layout.floor_cells)
        if agents > n_free - 1:
            raise ValueError(f"layout {layout.name} has too few floor cells for {agents} agents")
        self._target, self._bump = _transition_tables(layout)
        self._floor = _cells(layout, layout.floor_cells)
        self._goal_cells = _cells(layout, np.asarray(layout.goals[:agents], dtype=np.int64))
        # One-hot row and column of every cell: encoding is then a single gather.
        rows, cols = np.divmod(np.arange(layout.height * layout.width), layout.width)
        self._code = np.zeros((rows.size, layout.height + layout.width), dtype=np.uint8)
        self._code[np.arange(rows.size), rows] = 1
        self._code[np.arange(rows.size), layout.height + cols] = 1
        self._rng = np.random.default_rng(seed)
        self._cells = np.zeros((num_envs, agents), dtype=np.int64)
        self._t = np.zeros(num_envs, dtype=np.int64)
        self._started = False

    # -- state -----------------------------------------------------------------------------
    @property
    def cells(self) -> np.ndarray:
        """Current positions as flat cell indices ``row * W + col``, int ``[B, K]`` (the
        array itself, not a copy: read it, do not change it)."""
        return self._cells

    @property
    def positions(self) -> np.ndarray:
        """Current positions, int ``[B, K, 2]``."""
        return np.stack(np.divmod(self._cells, self.layout.width), axis=-1)

    def _sample_starts(self, count: int) -> np.ndarray:
        """``[count, K]`` start cells: distinct floor cells, none on its own goal."""
        out = np.empty((count, self.num_agents), dtype=np.int64)
        todo = np.arange(count)
        while todo.size:
            draw = self._floor[
                self._rng.integers(0, len(self._floor), (todo.size, self.num_agents))
            ]
            ok = np.all(draw != self._goal_cells, axis=1)
            srt = np.sort(draw, axis=1)
            ok &= np.all(srt[:, 1:] != srt[:, :-1], axis=1)
            out[todo[ok]] = draw[ok]
            todo = todo[~ok]
        return out

    def _encode(self, cells: np.ndarray) -> np.ndarray:
        """``[n, K]`` cells -> observations ``[n, K, obs_dim]`` (the same row for every agent)."""
        n, k = cells.shape
        # np.take on the flat index list is ~4x faster than fancy indexing here.
        flat = np.take(self._code, cells.ravel(), axis=0).reshape(n, self.obs_dim)
        return np.repeat(flat[:, None, :], k, axis=1)

    def place(self, positions: np.ndarray) -> None:
        """Put the agents at ``positions`` int ``[B, K, 2]`` and restart the episode clocks."""
        positions = np.asarray(positions, dtype=np.int64)
        if positions.shape != (self.num_envs, self.num_agents, 2):
            raise ValueError(
                f"positions must have shape ({self.num_envs}, {self.num_agents}, 2), "
                f"got {positions.shape}"
            )
        if self.layout.walls[positions[..., 0], positions[..., 1]].any():
            raise ValueError("positions must be floor cells")
        self._cells = _cells(self.layout, positions)
        self._t[:] = 0
        self._started = True

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every environment; ``seed`` reseeds the generator first."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._cells = self._sample_starts(self.num_envs)
        self._t[:] = 0
        self._started = True
        return self._encode(self._cells), {}

    def state(self) -> np.ndarray:
        """Global state ``[B, state_dim]`` uint8 (the shared observation)."""
        return np.take(self._code, self._cells.ravel(), axis=0).reshape(
            self.num_envs, self.state_dim
        )

    def step(self, actions: np.ndarray) -> StepResult:
        """Step all B environments with joint actions ``[B, K]``; same-step auto-reset."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        acts = check_actions(actions, self.num_envs, self.num_agents, self.num_actions)
        cfg = self.config
        cells = self._cells
        nxt = self._target[cells, acts]
        bumped = self._bump[cells, acts]
        if cfg.freeze_on_goal:
            frozen = cells == self._goal_cells
            nxt = np.where(frozen, cells, nxt)
            bumped &= ~frozen
        is_unsafe, kind, _ = unsafe_cells(cells, nxt)
        at_goal = np.all(nxt == self._goal_cells, axis=1)
        bumps = bumped.sum(axis=1)
        reward = cfg.step_reward + cfg.wall_penalty * bumps
        reward = np.where(at_goal, cfg.goal_reward, reward)
        reward = np.where(is_unsafe, cfg.unsafe_reward, reward).astype(np.float32)
        terminated = at_goal | (is_unsafe & cfg.terminate_on_unsafe)
        self._t += 1
        truncated = (self._t >= cfg.horizon) & ~terminated
        self._cells = nxt
        obs = self._encode(nxt)
        final = obs
        done = terminated | truncated
        if done.any():
            idx = np.flatnonzero(done)
            final = obs.copy()
            self._cells[idx] = self._sample_starts(idx.size)
            self._t[idx] = 0
            obs[idx] = self._encode(self._cells[idx])
        info: dict[str, Any] = {
            "unsafe": is_unsafe,
            "unsafe_kind": kind,
            "wall_bumps": bumps,
            "final_obs": final,
            "final_state": final[:, 0],
        }
        return obs, reward, terminated, truncated, info

    def render(self, index: int = 0) -> np.ndarray:
        """RGB picture of environment ``index``."""
        return render_grid(self.layout, self.positions[index])


def make_gridworld(
    layout: str | Path | None = None,
    agents: int | None = None,
    num_envs: int = 1,
    seed: int | None = None,
    **overrides: Any,
) -> GridworldVecEnv:
    """Build a ``GridworldVecEnv``; ``overrides`` are ``GridworldConfig`` fields."""
    lay = load_layout(layout if layout is not None else DEFAULT_LAYOUT)
    fields = {f.name for f in dataclasses.fields(GridworldConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown gridworld option {unknown[0]!r}; options: {', '.join(sorted(fields))}"
        )
    config = GridworldConfig(**overrides)
    return GridworldVecEnv(lay, agents if agents is not None else 2, num_envs, seed, config)
