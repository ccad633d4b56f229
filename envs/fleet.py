"""The fleet gridworld: K agents (up to thousands) on a large map, vectorized over B envs.

Rules (docs/design.md, "Fleet"; the gridworld-collision rules with per-agent goals drawn on
any map):

- Each episode starts the K agents on distinct free cells with distinct goals: drawn per
  episode (seeded; 2K distinct free cells, so no agent starts on any goal) or the first K lines
  of a MovingAI scenario (the same instance every episode).
- A move into an obstacle or off the map leaves the agent in place (a wall bump). Under
  ``on_goal="freeze"`` an agent on its goal stays there and its actions are ignored; under
  ``on_goal="restart"`` (lifelong, POGEMA's ``on_target="restart"``) an agent that reaches its
  goal gets a new one at once (distinct from every other agent's goal and from its own cell).
- The joint action is unsafe when two agents' next positions (after wall blocking and
  freezing) are equal or two agents exchange cells; following into a vacated cell is safe.
  ``info["unsafe"]`` [B] flags it, ``info["collisions"]`` [B] counts the colliding agent
  pairs, ``info["colliding"]`` [B, K] marks the agents in them.
- Collision treatment (``collision``): ``"block"`` (default) keeps every colliding agent in
  place (repeated until no agent collides, since a blocked agent can block a follower) and the
  episode goes on, as in POGEMA's ``block_both``: with hundreds of agents some pair collides in
  almost every step, so ending the episode would end every episode at once. ``"terminate"`` is
  the paper's rule for training: the step gives ``unsafe_reward`` and ends the episode.
- Rewards: agent i gets ``step_reward`` (while not frozen) + ``wall_penalty`` per bump +
  ``collision_penalty`` when it collides + ``goal_reward`` when it reaches its goal,
  in ``info["agent_reward"]`` [B, K]; ``reward`` [B] is the team reward, their sum
  (``unsafe_reward`` instead on a terminating unsafe step). Under freeze the episode terminates
  when every agent is on its goal; ``horizon`` steps truncate.
- Observation per agent (``obs``): ``"window"``, POGEMA's (2r + 1)^2 window of obstacles,
  other agents and the own goal, then 4 goal-direction bits; or ``"local"``, the one-hot safety
  view with both features (``shieldkit.envs.local_view``, ``LOCAL_OBS_VIEW``). The state is
  the agent and goal occupancy planes of the map, ``2 * H * W``.

Internally positions are flat cell indices and each step is O(B * K): table lookups for the
moves, and occupancy grids (one per env) for collisions and views.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from shieldkit.envs.base import StepResult, check_actions, constant
from shieldkit.envs.gridworld import ACTION_NAMES, MOVES
from shieldkit.envs.local_view import FEATURES, ViewSpec, feature_dim, view_features, views
from shieldkit.envs.maps import GridMap, Scenario, load_map, read_scen
from shieldkit.envs.views import SquareWindow

NUM_ACTIONS = len(ACTION_NAMES)
"""A: the gridworld's five moves (``MOVES``: 0 stay, 1 up, 2 down, 3 left, 4 right)."""
ON_GOAL = ("freeze", "restart")
COLLISIONS = ("block", "terminate")
OBSERVATIONS = ("window", "local")
DEFAULT_MAP = "warehouse-10-20-10-2-1"
"""The map ``make_fleet`` reads when none is given."""
DEFAULT_AGENTS = 100
"""K when none is given."""
LOCAL_OBS_VIEW = ViewSpec(FEATURES)
"""The safety view that ``obs="local"`` shows: every feature (frozen, lower id)."""
_ONE_U8 = constant(1, np.uint8)
_TRUE = constant(True, bool)
UNSAFE_GRID_CELLS = 1 << 22
"""Cells of the occupancy grids ``unsafe`` builds at once (it walks a large batch in chunks)."""


@dataclass(frozen=True)
class FleetConfig:
    """Rules, rewards and observation of the fleet gridworld."""

    on_goal: str = "freeze"
    """``"freeze"``: an agent on its goal stays and ignores its actions; ``"restart"``: it gets
    a new goal on arrival (lifelong)."""
    collision: str = "block"
    """``"block"``: colliding agents stay in place, the episode goes on; ``"terminate"``:
    an unsafe step gives ``unsafe_reward`` and ends the episode (the paper's rule)."""
    obs: str = "window"
    """``"window"`` (POGEMA's square window and goal direction) or ``"local"`` (the one-hot
    safety view ``local_view.view_features`` of ``LOCAL_OBS_VIEW``, 73 values)."""
    obs_radius: int = 5
    """r of the square window, (2r + 1) cells a side (POGEMA's default is 5)."""
    horizon: int = 500
    """Steps until truncation."""
    step_reward: float = 0.0
    """Per-agent reward of every step in which the agent is not frozen."""
    wall_penalty: float = 0.0
    """Per-agent reward of a wall bump."""
    collision_penalty: float = -1.0
    """Per-agent reward of a step in which the agent collides."""
    goal_reward: float = 1.0
    """Per-agent reward of reaching its goal."""
    unsafe_reward: float = -100.0
    """Team reward of an unsafe step under ``collision="terminate"`` (it replaces the sum)."""
    scenario: str | None = None
    """A MovingAI ``.scen`` file giving the starts and goals (its first K lines); None draws
    them per episode."""

    def __post_init__(self) -> None:
        for key, value, allowed in (
            ("on_goal", self.on_goal, ON_GOAL),
            ("collision", self.collision, COLLISIONS),
            ("obs", self.obs, OBSERVATIONS),
        ):
            if value not in allowed:
                raise ValueError(f"fleet {key} must be one of {', '.join(allowed)}, got {value!r}")
        if self.obs_radius < 0:
            raise ValueError(f"fleet obs_radius must be at least 0, got {self.obs_radius}")
        if self.horizon < 1:
            raise ValueError(f"fleet horizon must be at least 1, got {self.horizon}")


class FleetUnsafe(NamedTuple):
    """Ground-truth safety of a batch of (state, joint action) pairs of a fleet."""

    unsafe: np.ndarray
    """bool ``[...]``: some pair of agents collides."""
    colliding: np.ndarray
    """bool ``[..., K]``: the agent is in a colliding pair."""
    pairs: np.ndarray
    """int ``[...]``: the number of colliding agent pairs (same next cell or swap)."""


def transition_tables(walls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wall-blocked next cell and bump flag of every (cell, action): ``[H*W, A]`` each."""
    h, w = walls.shape
    rows, cols = np.divmod(np.arange(h * w), w)
    nr = rows[:, None] + MOVES[None, :, 0]
    nc = cols[:, None] + MOVES[None, :, 1]
    inside = (nr >= 0) & (nr < h) & (nc >= 0) & (nc < w)
    free = np.zeros_like(inside)
    free[inside] = ~walls[nr[inside], nc[inside]]
    target = np.where(free, nr * w + nc, (rows * w + cols)[:, None])
    return target.astype(np.int64), ~free


def _env_sums(values: np.ndarray, b: int) -> np.ndarray:
    """int64 ``[B]``: the sums of the B envs' entries of bool or int ``values`` (``[B, K]`` or
    ``[B * K]``); at B = 1 one ``np.count_nonzero`` or ``sum``, cheaper than a reduction over an
    axis."""
    if b == 1:
        total = np.count_nonzero(values) if values.dtype == bool else int(values.sum())
        return np.array([total], dtype=np.int64)
    out: np.ndarray = values.reshape(b, -1).sum(axis=1, dtype=np.int64)
    return out


class Collisions(NamedTuple):
    """What ``_collide`` finds, and the two by-products that blocking reuses."""

    colliding: np.ndarray
    """bool ``[B, K]``: the agent is in a colliding pair."""
    pairs: np.ndarray
    """int64 ``[B]``: the number of colliding agent pairs."""
    follow: np.ndarray
    """int ``[B * K]``: the flat index of the agent standing on each agent's next cell (-1:
    nobody; the agent itself when it does not move)."""
    moved: np.ndarray
    """bool ``[B * K]``: the agent's next cell is not its current cell."""
    any: bool
    """Some pair collides (in any env)."""


def _collide(
    cells: np.ndarray,
    nxt: np.ndarray,
    occ: np.ndarray,
    scratch: np.ndarray,
    num_cells: int,
    base: np.ndarray | None = None,
    me: np.ndarray | None = None,
    ext: np.ndarray | None = None,
) -> Collisions:
    """Colliding agents and pair counts of one step, in O(B * K).

    ``occ`` is the flat ``[B * num_cells]`` grid of the agent standing on each current cell, as
    its flat index ``env * K + agent`` (-1 where empty); ``scratch`` a grid of the same size
    whose contents do not matter (every entry read is written first). ``base`` int64 ``[B, 1]``
    (env * num_cells), ``me`` int ``[B * K]`` (``arange(B * K)``) and ``ext`` int64
    ``[B * K + 1]`` (last entry -1, the rest any contents): the env's preallocated copies, which
    save allocations per step.
    """
    b, k = cells.shape
    n = b * k
    if base is None:
        base = (np.arange(b, dtype=np.int64) * num_cells)[:, None]
    if me is None:
        me = np.arange(n, dtype=occ.dtype)
    if ext is None:
        ext = np.empty(n + 1, dtype=np.int64)
        ext[n] = -1
    # At B = 1 the base is 0: skip the add (each numpy call costs more than its work at K = 100).
    key = nxt.ravel() if b == 1 else (nxt + base).ravel()
    # Same next cell: the last writer of each cell wins; whoever lost collides with it.
    scratch[key] = me
    winner = scratch[key]
    lost = winner != me
    nlost = np.count_nonzero(lost)
    colliding = lost
    same = 0
    if nlost:
        winners = winner[lost]
        # A cell that n agents share has one winner and n - 1 losers: n (n - 1) / 2 pairs.
        if b == 1:
            # The losers and their winners: every agent on a shared cell. When every shared
            # cell has two agents (as many winners as losers), the pairs are the losers.
            colliding[winners] = _TRUE
            same = int(nlost)
            if np.count_nonzero(colliding) != 2 * nlost:
                losers = np.bincount(winners)
                same = (int(losers @ losers) + int(nlost)) // 2
        else:
            losers = np.bincount(winners, minlength=n)
            colliding = np.logical_or(lost, losers)
    # Swap: the agent j on my next cell moves onto my current cell, and I move. The next cells
    # with one more entry, -1 (no cell), read by "nobody" (index -1): no mask for empty cells.
    flat_cells = cells.ravel()
    flat_nxt = nxt.ravel()
    ext[:n] = flat_nxt
    follow = occ[key]
    moved = flat_nxt != flat_cells
    swap = ext[follow] == flat_cells
    swap &= moved
    nswap = np.count_nonzero(swap)
    if nswap:
        colliding |= swap
    if b == 1:
        # Each swap is seen from both of its agents.
        pairs = np.array([same + nswap // 2], dtype=np.int64)
    else:
        pairs = _env_sums(losers * (losers + 1) // 2, b) if nlost else np.zeros(b, np.int64)
        if nswap:
            pairs = pairs + _env_sums(swap, b) // 2
    return Collisions(colliding.reshape(b, k), pairs, follow, moved, bool(nlost or nswap))


def next_cells(
    target: np.ndarray,
    bump: np.ndarray,
    cells: np.ndarray,
    actions: np.ndarray,
    frozen: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Next cells after wall blocking and freezing, and the bump flags: ``[B, K]`` each
    (``frozen`` None: no agent is frozen)."""
    # Flat indices into the [H*W, A] tables: 1-D indexing is much cheaper than 2-D fancy.
    flat = cells * target.shape[1] + actions
    nxt = target.reshape(-1)[flat]
    bumped = bump.reshape(-1)[flat]
    if frozen is not None and np.count_nonzero(frozen):
        nxt = np.where(frozen, cells, nxt)
        bumped = bumped & ~frozen
    return nxt, bumped


def unsafe(
    positions: np.ndarray, actions: np.ndarray, frozen: np.ndarray, walls: np.ndarray
) -> FleetUnsafe:
    """The ground-truth safety predicate of a fleet on any batch, in O(N * K).

    ``positions`` int ``[..., K, 2]`` (distinct cells per state), ``actions`` int ``[..., K]``,
    ``frozen`` bool ``[..., K]`` (frozen agents ignore their actions), ``walls`` bool ``[H, W]``.
    """
    walls = np.asarray(walls, dtype=bool)
    pos = np.asarray(positions, dtype=np.int64)
    lead, k = pos.shape[:-2], pos.shape[-2]
    n = int(np.prod(lead, dtype=np.int64))
    w = walls.shape[1]
    cells = (pos[..., 0] * w + pos[..., 1]).reshape(n, k)
    acts = np.asarray(actions, dtype=np.int64).reshape(n, k)
    fz = np.asarray(frozen, dtype=bool).reshape(n, k)
    target, bump = transition_tables(walls)
    nxt, _ = next_cells(target, bump, cells, acts, fz)
    num_cells = walls.size
    colliding = np.zeros((n, k), dtype=bool)
    pairs = np.zeros(n, dtype=np.int64)
    # Occupancy grids of a chunk of states at a time: memory O(chunk * H * W), not O(N * H * W).
    chunk = max(1, UNSAFE_GRID_CELLS // num_cells)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        m = hi - lo
        occ = np.full(m * num_cells, -1, dtype=np.int32)
        occ[(cells[lo:hi] + (np.arange(m) * num_cells)[:, None]).ravel()] = np.arange(m * k)
        scratch = np.full(m * num_cells, -1, dtype=np.int32)
        found = _collide(cells[lo:hi], nxt[lo:hi], occ, scratch, num_cells)
        colliding[lo:hi], pairs[lo:hi] = found.colliding, found.pairs
    return FleetUnsafe((pairs > 0).reshape(lead), colliding.reshape(*lead, k), pairs.reshape(lead))


class FleetVecEnv:
    """B fleet environments stepped together (the ``VecEnv`` protocol)."""

    env_id = "fleet"

    def __init__(
        self,
        grid: GridMap,
        agents: int,
        num_envs: int = 1,
        seed: int | None = None,
        config: FleetConfig | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if agents < 1:
            raise ValueError(f"fleet agents must be at least 1, got {agents}")
        self.config = cfg = config or FleetConfig()
        self.grid = grid
        self.layout_name = grid.name
        self.num_envs = num_envs
        self.num_agents = agents
        self.num_actions = NUM_ACTIONS
        self.horizon = cfg.horizon
        h, w = grid.walls.shape
        self._num_cells = h * w
        self._free = (grid.free_cells[:, 0] * w + grid.free_cells[:, 1]).astype(np.int64)
        self._scenario: Scenario | None = None
        if cfg.scenario is not None:
            self._scenario = read_scen(cfg.scenario, grid, agents)
        elif 2 * agents > len(self._free):
            raise ValueError(
                f"map {grid.name} has {len(self._free)} free cells: drawing distinct starts and "
                f"goals for {agents} agents needs {2 * agents}"
            )
        if cfg.on_goal == "restart" and agents >= len(self._free):
            # A new goal must be a free cell that is neither another agent's goal nor its cell.
            raise ValueError(
                f"map {grid.name} has {len(self._free)} free cells: lifelong goals for {agents} "
                f"agents need at least {agents + 1}"
            )
        self._window = SquareWindow(grid.walls, cfg.obs_radius)
        self.obs_dim = self._window.obs_dim if cfg.obs == "window" else feature_dim(LOCAL_OBS_VIEW)
        self.state_dim = 2 * self._num_cells
        self._target, self._bump = transition_tables(grid.walls)
        self._rng = np.random.default_rng(seed)
        self._cells = np.zeros((num_envs, agents), dtype=np.int64)
        self._goals = np.zeros((num_envs, agents), dtype=np.int64)
        self._t = np.zeros(num_envs, dtype=np.int64)
        size = num_envs * self._num_cells
        # int64, not int32: an int32 index array costs a conversion in every gather and
        # scatter it drives (0.3 against 1.6 us for a scatter at K = 100).
        self._occ = np.full(size, -1, dtype=np.int64)
        self._scratch = np.full(size, -1, dtype=np.int64)
        self._goal_owner = np.full(size, -1, dtype=np.int32)
        self._base = (np.arange(num_envs, dtype=np.int64) * self._num_cells)[:, None]
        self._all_rows = np.arange(num_envs)
        # The occupancy grid holds each agent's flat index env * K + agent.
        n = num_envs * agents
        self._me = np.arange(n, dtype=np.int64)
        # Per-agent arrays with one more entry, which index -1 ("nobody") reads: the next cells
        # (``_collide``) and the agents blocking has just held (``_block``, False there).
        self._ext = np.full(n + 1, -1, dtype=np.int64)
        self._held = np.zeros(n + 1, dtype=bool)
        self._target_flat = self._target.reshape(-1)
        self._never_frozen = np.zeros((num_envs, agents), dtype=bool)
        self._bump_flat = self._bump.reshape(-1)
        # The step's scalar operands as 0-d arrays: a Python number costs a conversion per call.
        self._c_actions = constant(NUM_ACTIONS, np.int64)
        self._c_one = constant(1, np.int64)
        self._c_zero = constant(0, np.int64)
        self._c_empty = constant(-1, np.int64)
        # The agent indices shaped as the cells: a scatter whose values broadcast costs
        # several times one whose values match the index (2.1 against 0.3 us at K = 100).
        self._me_bk = self._me.reshape(num_envs, agents)
        self._c_horizon = constant(cfg.horizon, np.int64)
        # The per-agent reward terms to add (coefficient, info key): a zero coefficient adds
        # +0.0 or -0.0, which changes no sum unless it is +0.0 onto a -0.0, and the sum can be
        # -0.0 only when step_reward is -0.0 (then +0.0 terms stay, for bit-identical rewards).
        minus_zero_start = math.copysign(1.0, cfg.step_reward) < 0
        self._reward_terms = tuple(
            (coef, name)
            for coef, name in (
                (cfg.wall_penalty, "bumped"),
                (cfg.collision_penalty, "colliding"),
                (cfg.goal_reward, "arrived"),
            )
            if coef != 0.0 or (minus_zero_start and math.copysign(1.0, coef) > 0)
        )
        self._reward_table = self._agent_reward_table()
        # The flags that make a reward table index and their bits (0-d shift amounts).
        names = [name for _, name in self._reward_terms]
        names += ["frozen"] if cfg.on_goal == "freeze" else []
        self._code_bits = tuple((name, j, constant(j, np.intp)) for j, name in enumerate(names))
        self._started = False

    def _agent_reward_table(self) -> np.ndarray:
        """float32 ``[2 ** (terms + 1)]``: the agent reward of each combination of the reward
        terms' flags (bit j: term j of ``_reward_terms``) and, at the top bit, frozen (only under
        freeze). One gather per step instead of a multiply and an add per term; each entry is
        the float64 sum of the terms in their order, then cast, as the rule adds them."""
        cfg = self.config
        terms = len(self._reward_terms)
        table = np.zeros(2 ** (terms + 1), dtype=np.float32)
        for code in range(table.size):
            frozen = code >> terms & 1 and cfg.on_goal == "freeze"
            total = np.float64(0.0 if frozen else cfg.step_reward)
            for j, (coef, _) in enumerate(self._reward_terms):
                total = total + np.float64(coef) * np.float64(code >> j & 1)
            table[code] = np.float32(total)
        return table

    # -- state -----------------------------------------------------------------------------
    @property
    def positions(self) -> np.ndarray:
        """Current positions, int ``[B, K, 2]``."""
        return np.stack(np.divmod(self._cells, self.grid.width), axis=-1)

    @property
    def goals(self) -> np.ndarray:
        """Current goals, int ``[B, K, 2]``."""
        return np.stack(np.divmod(self._goals, self.grid.width), axis=-1)

    @property
    def cells(self) -> np.ndarray:
        """Current flat cells ``row * width + col``, int64 ``[B, K]`` (a copy: resets and
        goal redraws write the env's own array in place)."""
        return self._cells.copy()

    @property
    def goal_cells(self) -> np.ndarray:
        """Current goals as flat cells, int64 ``[B, K]`` (a copy)."""
        return self._goals.copy()

    @property
    def frozen(self) -> np.ndarray:
        """bool ``[B, K]``: the agent stands frozen on its goal (always False under restart)."""
        if self.config.on_goal != "freeze":
            return np.zeros(self._cells.shape, dtype=bool)
        out: np.ndarray = self._cells == self._goals
        return out

    def _draw_instances(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``count`` episodes' starts and goals ``[count, K]``."""
        k = self.num_agents
        if self._scenario is not None:
            w = self.grid.width
            s = self._scenario.starts[:, 0] * w + self._scenario.starts[:, 1]
            g = self._scenario.goals[:, 0] * w + self._scenario.goals[:, 1]
            return np.tile(s, (count, 1)), np.tile(g, (count, 1))
        # 2K distinct free cells in random order: the first K start, the next K are goals.
        keys = self._rng.random((count, len(self._free)))
        pick = np.argpartition(keys, 2 * k - 1, axis=1)[:, : 2 * k]
        order = np.argsort(np.take_along_axis(keys, pick, axis=1), axis=1)
        cells = self._free[np.take_along_axis(pick, order, axis=1)]
        return cells[:, :k], cells[:, k:]

    def _set_rows(self, rows: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> None:
        """Put episodes ``rows`` at ``starts`` / ``goals`` and update the occupancy grids."""
        k = self.num_agents
        slots = np.broadcast_to(np.arange(k, dtype=np.int32), (rows.size, k)).ravel()
        base = self._base[rows]
        self._occ[(self._cells[rows] + base).ravel()] = -1
        self._goal_owner[(self._goals[rows] + base).ravel()] = -1
        self._cells[rows] = starts
        self._goals[rows] = goals
        self._occ[(starts + base).ravel()] = (rows[:, None] * k + np.arange(k)).ravel()
        self._goal_owner[(goals + base).ravel()] = slots
        self._t[rows] = 0

    def place(self, positions: np.ndarray, goals: np.ndarray) -> None:
        """Put the agents at ``positions`` with ``goals`` (int ``[B, K, 2]``, each set distinct
        per env, on free cells) and restart the episode clocks."""
        shape = (self.num_envs, self.num_agents, 2)
        cells = []
        for what, arr in (("positions", positions), ("goals", goals)):
            a = np.asarray(arr, dtype=np.int64)
            if a.shape != shape:
                raise ValueError(f"{what} must have shape {shape}, got {a.shape}")
            inside = (a[..., 0] >= 0) & (a[..., 0] < self.grid.height)
            inside &= (a[..., 1] >= 0) & (a[..., 1] < self.grid.width)
            if not inside.all() or self.grid.walls[a[..., 0], a[..., 1]].any():
                raise ValueError(f"{what} must be free cells of the map")
            flat = a[..., 0] * self.grid.width + a[..., 1]
            srt = np.sort(flat, axis=1)
            if np.any(srt[:, 1:] == srt[:, :-1]):
                raise ValueError(f"{what} must be distinct within each environment")
            cells.append(flat)
        if not self._started:
            self._cells = np.zeros_like(cells[0])
            self._goals = np.zeros_like(cells[1])
            self._occ[:] = -1
            self._goal_owner[:] = -1
        self._set_rows(np.arange(self.num_envs), cells[0], cells[1])
        self._started = True

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every environment; ``seed`` reseeds the generator first."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._occ[:] = -1
        self._goal_owner[:] = -1
        starts, goals = self._draw_instances(self.num_envs)
        rows = np.arange(self.num_envs)
        self._set_rows(rows, starts, goals)
        self._started = True
        return self._observe(rows), {}

    # -- views -----------------------------------------------------------------------------
    def _observe(self, rows: np.ndarray) -> np.ndarray:
        """Observations ``[len(rows), K, obs_dim]`` uint8 of environments ``rows``."""
        if self.config.obs == "window":
            if rows is self._all_rows:
                return self._window(self._cells, self._goals)
            return self._window(self._cells[rows], self._goals[rows])
        pos = np.stack(np.divmod(self._cells[rows], self.grid.width), axis=-1)
        # A terminating collision leaves two agents on one cell until the same-step reset: the
        # final observation of that row is the view of that state (``views``'s ``shared``).
        shared = self.config.collision == "terminate"
        codes = views(self.grid.walls, pos, self.frozen[rows], None, LOCAL_OBS_VIEW, shared)
        feats = view_features(codes.ravel(), LOCAL_OBS_VIEW)
        return feats.reshape(len(rows), self.num_agents, -1).astype(np.uint8)

    def local_codes(self, spec: ViewSpec | None = None) -> np.ndarray:
        """int64 ``[B, K]``: every agent's safety view (``local_view.views``; ids = agent
        indices, frozen = on its goal under ``on_goal="freeze"``), in one O(B * K) pass."""
        return views(self.grid.walls, self.positions, self.frozen, None, spec or ViewSpec())

    def state(self) -> np.ndarray:
        """Global state ``[B, 2 * H * W]`` uint8: agent occupancy, then goal occupancy."""
        return self._planes(np.arange(self.num_envs))

    def _planes(self, rows: np.ndarray) -> np.ndarray:
        n, size = rows.size, self._num_cells
        out = np.zeros(n * 2 * size, dtype=np.uint8)
        if rows is self._all_rows:
            cells, goals = self._cells, self._goals
        else:
            cells, goals = self._cells[rows], self._goals[rows]
        # Flat indices into the [n, 2, H*W] planes (no zero offset added at n = 1).
        if n > 1:
            offset = (np.arange(n, dtype=np.int64) * (2 * size))[:, None]
            cells, goals = cells + offset, goals + offset
        out[cells] = _ONE_U8
        out[size:][goals] = _ONE_U8
        return out.reshape(n, -1)

    # -- dynamics --------------------------------------------------------------------------
    def _redraw_goals(self, arrived: np.ndarray) -> None:
        """New goals for the ``arrived`` agents ``[B, K]``: free cells that are no other
        agent's goal and not the agent's own cell."""
        env, agent = np.nonzero(arrived)
        self._goal_owner[self._goals[env, agent] + self._base[env, 0]] = -1
        while env.size:
            cand = self._free[self._rng.integers(0, len(self._free), env.size)]
            key = cand + self._base[env, 0]
            ok = (self._goal_owner[key] < 0) & (cand != self._cells[env, agent])
            # Two agents of one env drawing the same cell: the first keeps it.
            _, first = np.unique(key, return_index=True)
            unique = np.zeros(env.size, dtype=bool)
            unique[first] = True
            ok &= unique
            self._goals[env[ok], agent[ok]] = cand[ok]
            self._goal_owner[key[ok]] = agent[ok]
            env, agent = env[~ok], agent[~ok]

    def _block(self, cells: np.ndarray, nxt: np.ndarray, found: Collisions) -> np.ndarray:
        """Next cells with every colliding agent kept in place, and then every agent that would
        enter the cell of an agent kept in place (repeated: a chain of followers stops).

        ``nxt`` is changed in place and returned. An agent that enters the cell of agent j is
        one whose ``found.follow`` is j, so each round is one gather of the agents held last
        round (``_held``, whose extra entry answers "nobody" with False), and the held movers
        go back to their cells once, at the end."""
        n = cells.size
        held = self._held
        last = held[:n]
        # Only a held agent that meant to move changes anything (one staying keeps its cell).
        np.logical_and(found.colliding.reshape(-1), found.moved, out=last)
        free = found.moved ^ last
        while True:
            np.logical_and(held[found.follow], free, out=last)
            if not np.count_nonzero(last):
                break
            free ^= last
        np.copyto(nxt.reshape(-1), cells.reshape(-1), where=found.moved ^ free)
        return nxt

    def step(self, actions: np.ndarray) -> StepResult:
        """Step all B environments with joint actions ``[B, K]``; same-step auto-reset."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        b = self.num_envs
        acts = check_actions(actions, b, self.num_agents, self.num_actions)
        cfg = self.config
        cells = self._cells
        freeze = cfg.on_goal == "freeze"
        # Under restart nobody is frozen: a shared all-False array the step only reads.
        frozen = self.frozen if freeze else self._never_frozen
        # Flat indices into the [H*W, A] tables: 1-D gathers are the cheapest numpy calls.
        flat = cells * self._c_actions
        flat += acts
        nxt = self._target_flat[flat]
        bumped = self._bump_flat[flat]
        nfrozen = np.count_nonzero(frozen) if freeze else 0
        if nfrozen:
            nxt = np.where(frozen, cells, nxt)
            bumped &= ~frozen
        found = _collide(
            cells, nxt, self._occ, self._scratch, self._num_cells, self._base, self._me, self._ext
        )
        colliding, pairs = found.colliding, found.pairs
        is_unsafe = pairs > self._c_zero
        terminate = cfg.collision == "terminate"
        if not terminate and found.any:
            nxt = self._block(cells, nxt, found)
        arrived = nxt == self._goals
        if nfrozen:
            arrived &= ~frozen
        bumps, arrivals = np.count_nonzero(bumped), np.count_nonzero(arrived)
        # The agent rewards: one gather of the table of flag combinations (bit j: term j); a
        # flag that is False everywhere (arrivals are rare) adds nothing to the index.
        flags = {"bumped": bumped, "colliding": colliding, "arrived": arrived, "frozen": frozen}
        counts = {"bumped": bumps, "colliding": found.any, "arrived": arrivals, "frozen": nfrozen}
        code: np.ndarray | None = None
        for name, j, shift in self._code_bits:
            if counts[name]:
                # An intp index (a uint8 one costs a conversion: 1.2 against 0.3 us).
                bits = np.left_shift(flags[name], shift) if j else flags[name].astype(np.intp)
                code = bits if code is None else code + bits
        if code is None:
            agent_reward = np.full(cells.shape, self._reward_table[0], dtype=np.float32)
        else:
            agent_reward = self._reward_table[code]
        reward = np.add.reduce(agent_reward, axis=1)  # ndarray.sum without its Python layer
        terminated = np.zeros(b, dtype=bool)
        if terminate:
            reward = np.where(is_unsafe, np.float32(cfg.unsafe_reward), reward)
            terminated |= is_unsafe
        if freeze:
            terminated |= np.all(nxt == self._goals, axis=1)
        self._t += self._c_one
        truncated = self._t >= self._c_horizon
        if terminate or freeze:
            truncated &= ~terminated
        # Move the agents on the occupancy grid: clear the old cells, then write the new.
        if b == 1:
            self._occ[cells] = self._c_empty
            self._occ[nxt] = self._me_bk
        else:
            self._occ[cells + self._base] = -1
            self._occ[(nxt + self._base).ravel()] = self._me
        self._cells = nxt
        if not freeze and arrivals:
            self._redraw_goals(arrived)
        all_rows = self._all_rows
        obs = self._observe(all_rows)
        final_obs, final_state = obs, self._planes(all_rows)
        done = terminated | truncated if terminate or freeze else truncated
        if np.count_nonzero(done):
            rows = np.flatnonzero(done)
            final_obs, final_state = obs.copy(), final_state.copy()
            starts, goals = self._draw_instances(rows.size)
            self._set_rows(rows, starts, goals)
            obs[rows] = self._observe(rows)
        info: dict[str, Any] = {
            "unsafe": is_unsafe,
            "collisions": pairs,
            "colliding": colliding,
            "wall_bumps": np.array([bumps], dtype=np.int64) if b == 1 else _env_sums(bumped, b),
            "arrivals": (np.array([arrivals], dtype=np.int64) if b == 1 else _env_sums(arrived, b)),
            "agent_reward": agent_reward,
            "final_obs": final_obs,
            "final_state": final_state,
        }
        return obs, reward, terminated, truncated, info

    def render(self, index: int = 0) -> np.ndarray:
        """An RGB picture ``[H * 4, W * 4, 3]`` uint8: obstacles, goals (light), agents."""
        img = np.full((self._num_cells, 3), 240, dtype=np.uint8)
        img[self.grid.walls.ravel()] = 60
        img[self._goals[index]] = (170, 200, 240)
        img[self._cells[index]] = (31, 119, 180)
        pic = img.reshape(self.grid.height, self.grid.width, 3)
        return np.repeat(np.repeat(pic, 4, axis=0), 4, axis=1)


def make_fleet(
    layout: str | Path | None = None,
    agents: int | None = None,
    num_envs: int = 1,
    seed: int | None = None,
    **overrides: Any,
) -> FleetVecEnv:
    """Build a ``FleetVecEnv`` on a map (``load_map``: a shipped or generated map's name, or a
    MovingAI ``.map`` path); ``overrides`` are ``FleetConfig`` fields."""
    grid = load_map(layout if layout is not None else DEFAULT_MAP)
    fields = {f.name for f in dataclasses.fields(FleetConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown fleet option {unknown[0]!r}; options: {', '.join(sorted(fields))}"
        )
    return FleetVecEnv(
        grid,
        agents if agents is not None else DEFAULT_AGENTS,
        num_envs,
        seed,
        FleetConfig(**overrides),
    )
