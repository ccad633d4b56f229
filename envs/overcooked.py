"""Overcooked for two chefs (the paper's second domain, Section 5), vectorized over B kitchens.

Dynamics are those of the reference ``overcooked-ai`` package (``overcooked_ai_py.mdp``),
proven step for step against ``overcooked-ai==1.1.0`` by ``tests/envs/test_overcooked_fidelity``:

1. Interacts first, from the positions and orientations before movement, player 0 before
   player 1; the target is the cell the chef faces. Counter: drop the held item on an empty
   counter, or pick one up with empty hands. Onion / tomato / dish dispenser: take one with
   empty hands (a dish pays ``dish_pickup_reward`` when useful: no dish on a counter and fewer
   dishes held than pots that are ready, cooking or partly filled at the start of the step).
   Pot: add a held ingredient unless the pot is cooking or holds 3 (``placement_in_pot_reward``);
   take a ready soup with a dish (``soup_pickup_reward``); with empty hands start cooking 1-3
   idle ingredients (only when ``auto_cook=False``, the reference 1.1.0 rule; with the default
   ``auto_cook=True``, the reference's old dynamics, a pot starts in the step its third
   ingredient goes in). Serving window: a soup that matches an order pays its recipe's value
   (times ``order_bonus`` for a bonus order; sparse), any soup is consumed.
2. Movement: a move into a non-floor cell leaves the chef in place but turns it; stay and
   interact keep the orientation. If the two wall-blocked intended cells are equal or the chefs
   would swap, both keep their cells (orientations still turn). That test is the ground-truth
   safety predicate ``overcooked_unsafe``; the episode goes on.
3. ``timestep += 1``, then each cooking pot ticks; a soup started in step t is ready
   ``cook time - 1`` steps later. Cook time and value are per recipe, by the reference's rule
   from the layout file (``overcooked_layout``: 20 and 20 for every soup unless the layout sets
   them), or one number for all soups from ``cook_time`` / ``delivery_reward``. ``horizon``
   steps truncate; nothing terminates.

A layout with an order of fewer than three ingredients (or none listed: every recipe pays) is
played with ``auto_cook=False`` by default, and ``auto_cook=True`` is refused for it: cooking at
three ingredients could never make those soups, and the reference refuses such layouts under
its old dynamics.

Team reward per step: ``sparse + shaped_reward_coef * shaped``, summed over both chefs.

Observation of player p: the reference ``lossless_state_encoding`` for p, a ``(W, H, 26)`` uint8
array flattened (``obs_dim = W * H * 26``): planes 0 own position, 1 partner position, 2-5 own
orientation N/S/E/W, 6-9 partner orientation, 10 pot, 11 counter, 12 onion dispenser, 13
tomato dispenser, 14 dish dispenser, 15 serving window, 16 onions in an idle pot, 17 tomatoes
in an idle pot, 18 onions in a soup, 19 tomatoes in a soup, 20 cook time remaining, 21 soup
done, 22 dish, 23 onion, 24 tomato, 25 urgency (all ones when fewer than 40 steps remain). The
global state is player 0's encoding (it is lossless).

Audit / verification API (arbitrary batches of N states, not only the current ones):

- ``OvercookedState``: struct of arrays, positions ``(x, y)`` (see the class).
- ``env.get_states() -> OvercookedState`` (copies, N = B); ``env.set_states(state)`` (any
  valid states, e.g. to step audited states); ``start_states(layout, n)``.
- ``encode_obs(layout, state, horizon=500, config=None) -> uint8 [N, 2, obs_dim]`` (and
  ``env.encode(state)`` with the env's config); ``state[idx]`` selects / repeats states.
- ``with_positions(state, positions [N, 2, 2]) -> OvercookedState`` (held items move along);
  ``repose_obs(layout, obs, positions, orientations)``: the same on encoded observations.
- ``floor_placements(layout) -> int [M, 2, 2]``: every ordered placement of the two chefs on
  distinct floor cells, lexicographic over ``layout.floor_cells``.
- ``intended_positions(layout, positions [..., 2, 2], joint_actions [..., 2]) -> [..., 2, 2]``.
- ``overcooked_unsafe(layout, positions [..., 2, 2], orientations, joint_actions [..., 2]) ->
  bool [...]`` (``orientations`` may be None: collisions do not depend on it);
  ``collision_kind(...) -> int8 [...]`` (0 none, 1 same_cell, 2 swap);
  ``unsafe(layout, state, joint_actions [N, 2]) -> bool [N]``.

Implementation: state as numpy arrays over B, cells as flat indices ``x * H + y``; the
observation buffer is updated incrementally (only the records of cells whose content changed:
the chefs' old and new cells, touched counters, pots), terrain planes are written once.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.envs.base import StepResult, check_actions, joint_action_grid
from shieldkit.envs.overcooked_layout import (
    COUNTER,
    DIRECTIONS,
    DISH,
    DISH_DISPENSER,
    FLOOR,
    MAX_COOK_TIME,
    NOTHING,
    NUM_RECIPE_INDICES,
    ONION,
    ONION_DISPENSER,
    POT,
    RECIPES,
    SERVING,
    SOUP_BASE,
    TOMATO,
    TOMATO_DISPENSER,
    OvercookedLayout,
    load_overcooked_layout,
)

ACTION_NAMES = ("north", "south", "east", "west", "stay", "interact")
"""Action index order of the reference: 0 north, 1 south, 2 east, 3 west, 4 stay, 5 interact."""
NUM_ACTIONS = len(ACTION_NAMES)
DEFAULT_LAYOUT = "cramped_room"
"""The layout ``make_overcooked`` reads when none is given."""
STAY, INTERACT = 4, 5
NUM_PLANES = 26
"""Planes of the lossless encoding."""

NUM_OBJECT_CODES = SOUP_BASE + NUM_RECIPE_INDICES
"""Object codes (``overcooked_layout``): 0 nothing, 1 onion, 2 tomato, 3 dish, ``4 + onions +
4 * tomatoes`` a soup."""

_VALID_CODES = np.zeros(256, bool)
_VALID_CODES[[NOTHING, ONION, TOMATO, DISH]] = True
_VALID_CODES[[SOUP_BASE + o + 4 * t for o, t in RECIPES]] = True

COLLISION_NONE, COLLISION_SAME_CELL, COLLISION_SWAP = 0, 1, 2
COLLISION_KINDS = ("none", "same_cell", "swap")

_OBJ_PLANES = slice(16, 25)
_URGENCY_PLANE = 25
_URGENCY_STEPS = 40


@dataclass(frozen=True)
class OvercookedConfig:
    """Overcooked rules and rewards (defaults: the reference's values, horizon of the paper)."""

    horizon: int = 500
    """Episode length; reaching it truncates (Section 5: horizon 500)."""
    cook_time: int | None = None
    """Ticks every soup cooks before it is ready (the reference's ``cook_time`` key). None: each
    recipe cooks for the layout's time (the reference's rule; 20 unless the layout sets times,
    see ``overcooked_layout``)."""
    auto_cook: bool = True
    """True: cooking starts when the third ingredient goes in (the 2019 dynamics, the default
    of docs/design.md, "Overcooked rules"). False: the reference 1.1.0 rule, interact with
    empty hands to cook 1-3 items."""
    placement_in_pot_reward: float = 3.0
    """Shaped reward for putting an ingredient in a pot (PLACEMENT_IN_POT_REW)."""
    dish_pickup_reward: float = 3.0
    """Shaped reward for taking a useful dish from the dispenser (DISH_PICKUP_REWARD)."""
    soup_pickup_reward: float = 5.0
    """Shaped reward for plating a ready soup (SOUP_PICKUP_REWARD)."""
    delivery_reward: float | None = None
    """Sparse reward for serving any soup that matches an order (the reference's
    ``delivery_reward`` key). None: each recipe's value from the layout (the reference's rule;
    20 unless the layout sets values)."""
    order_bonus: float = 2.0
    """Factor on the delivery reward for a bonus order (reference ``order_bonus``)."""
    shaped_reward_coef: float = 1.0
    """Team reward = sparse + shaped_reward_coef * shaped."""
    urgency_steps: int = _URGENCY_STEPS
    """The urgency plane is all ones when fewer than this many steps remain (reference 40)."""

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.cook_time is not None and not 1 <= self.cook_time <= MAX_COOK_TIME:
            raise ValueError(
                f"cook_time must be None or in [1, {MAX_COOK_TIME}], got {self.cook_time}"
            )


@dataclass
class OvercookedState:
    """N Overcooked states as a struct of arrays (P pots, C counters in flat-cell order)."""

    positions: np.ndarray
    """int64 ``[N, 2, 2]``: ``(x, y)`` of player 0 and player 1."""
    orientations: np.ndarray
    """int64 ``[N, 2]``: 0 north, 1 south, 2 east, 3 west."""
    held: np.ndarray
    """uint8 ``[N, 2]``: object code held by each player (see ``SOUP_BASE``)."""
    pot_onions: np.ndarray
    """int64 ``[N, P]``: onions in each pot (idle or soup)."""
    pot_tomatoes: np.ndarray
    """int64 ``[N, P]``: tomatoes in each pot."""
    pot_ticks: np.ndarray
    """int64 ``[N, P]``: cooking tick, -1 while idle (ready at the soup's cook time)."""
    counters: np.ndarray
    """uint8 ``[N, C]``: object code on each counter (``layout`` ``X`` tiles)."""
    timestep: np.ndarray
    """int64 ``[N]``: steps taken in the episode."""

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def __getitem__(self, index: Any) -> OvercookedState:
        """The states selected by ``index`` (a slice, mask or index array), as copies."""
        return OvercookedState(
            **{
                f.name: np.array(getattr(self, f.name)[index]).reshape(
                    (-1, *getattr(self, f.name).shape[1:])
                )
                for f in dataclasses.fields(self)
            }
        )


class _Tables:
    """Per-layout lookup tables (cells are flat indices ``x * H + y``)."""

    def __init__(self, layout: OvercookedLayout, config: OvercookedConfig) -> None:
        w, h = layout.width, layout.height
        self.cells = w * h
        self.terrain = layout.terrain_codes.astype(np.intp)
        self.pot_cells = layout.cells_of("P")
        self.counter_cells = layout.cells_of("X")
        self.floor_mask = self.terrain == FLOOR
        self.pot_index = np.full(self.cells, -1, np.intp)
        self.pot_index[self.pot_cells] = np.arange(len(self.pot_cells))
        self.counter_index = np.full(self.cells, -1, np.intp)
        self.counter_index[self.counter_cells] = np.arange(len(self.counter_cells))
        xs, ys = np.divmod(np.arange(self.cells), h)
        # move[c, a]: wall-blocked cell after action a; face[c, o]: the cell faced.
        self.face = np.zeros((self.cells, 4), np.intp)
        self.move = np.repeat(np.arange(self.cells, dtype=np.intp)[:, None], NUM_ACTIONS, 1)
        for o, (dx, dy) in enumerate(DIRECTIONS):
            nx, ny = xs + dx, ys + dy
            inside = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < h)
            tgt = np.where(inside, nx * h + ny, np.arange(self.cells))
            self.face[:, o] = tgt
            ok = inside & self.floor_mask[tgt]
            self.move[:, o] = np.where(ok, tgt, np.arange(self.cells))
        self.move_flat = self.move.ravel()
        self.face_flat = self.face.ravel()
        # Cook time of each recipe index o + 4 t, and the value of delivering each object code.
        self.cook_time = np.array(layout.recipe_times, np.intp)
        if config.cook_time is not None:
            self.cook_time[self.cook_time > 0] = config.cook_time
        self.value = np.zeros(NUM_OBJECT_CODES, np.float64)
        for onions, tomatoes in layout.orders:
            k = onions + 4 * tomatoes
            base = (
                layout.recipe_values[k]
                if config.delivery_reward is None
                else config.delivery_reward
            )
            bonus = config.order_bonus if (onions, tomatoes) in layout.bonus_orders else 1.0
            self.value[SOUP_BASE + k] = base * bonus
        # Planes 16..24 of a cell that holds an object (held, or on a counter).
        self.obj_planes = np.zeros((NUM_OBJECT_CODES, 9), np.uint8)
        self.obj_planes[ONION, 23 - 16] = 1
        self.obj_planes[TOMATO, 24 - 16] = 1
        self.obj_planes[DISH, 22 - 16] = 1
        for onions in range(4):
            for tomatoes in range(4):
                code = SOUP_BASE + onions + 4 * tomatoes
                self.obj_planes[code, 18 - 16] = onions
                self.obj_planes[code, 19 - 16] = tomatoes
                self.obj_planes[code, 21 - 16] = 1 if onions + tomatoes else 0
        # Pot code onions + 4 * tomatoes + 16 * (tick + 1): its planes 16..24, how far its
        # tick advances in the environment effects (1 for a started soup short of its recipe's
        # time, 2 for an idle full pot with auto_cook: start, then the first tick) and whether
        # it is ready.
        self.max_cook_time = int(self.cook_time.max())
        codes = 16 * (self.max_cook_time + 2)
        self.pot_planes = np.zeros((codes, 9), np.uint8)
        self.pot_advance = np.zeros(codes, np.intp)
        self.pot_ready = np.zeros(codes, bool)
        for onions, tomatoes in RECIPES:
            ct = int(self.cook_time[onions + 4 * tomatoes])
            if config.auto_cook and onions + tomatoes == 3:
                # An idle full pot starts and cooks its first tick in the same step.
                self.pot_advance[onions + 4 * tomatoes] = 2
            for tick in range(-1, ct + 1):
                code = onions + 4 * tomatoes + 16 * (tick + 1)
                row = self.pot_planes[code]
                if tick < 0:
                    row[0], row[1] = onions, tomatoes
                else:
                    row[2], row[3] = onions, tomatoes
                    row[4] = ct - tick
                    row[5] = 1 if tick >= ct else 0
                    self.pot_advance[code] = tick < ct
                    self.pot_ready[code] = tick >= ct
        # Planes 0..24 of a floor cell with a chef: [own?, orientation, held object].
        self.chef_planes = np.zeros((2, 4, NUM_OBJECT_CODES, 25), np.uint8)
        for own in range(2):
            for o in range(4):
                rec = self.chef_planes[own, o]
                rec[:, 0 if own else 1] = 1
                rec[:, (2 if own else 6) + o] = 1
                rec[:, 16:25] = self.obj_planes
        self.chef_planes_flat = self.chef_planes.reshape(-1, 25)
        # Static terrain planes 10..15, one [cells, 26] record block.
        self.terrain_block = np.zeros((self.cells, NUM_PLANES), np.uint8)
        for code, plane in (
            (POT, 10),
            (COUNTER, 11),
            (ONION_DISPENSER, 12),
            (TOMATO_DISPENSER, 13),
            (DISH_DISPENSER, 14),
            (SERVING, 15),
        ):
            self.terrain_block[self.terrain == code, plane] = 1


def _to_cells(layout: OvercookedLayout, positions: np.ndarray) -> np.ndarray:
    """Flat cells ``x * H + y`` of ``(x, y)`` positions ``[..., 2]``; ValueError off the grid."""
    pos = np.asarray(positions)
    if pos.shape[-1:] != (2,) or pos.dtype.kind not in "iu":
        raise ValueError(f"positions must be integer (x, y) pairs [..., 2], got {pos.shape}")
    x, y = pos[..., 0], pos[..., 1]
    if np.any((x < 0) | (x >= layout.width) | (y < 0) | (y >= layout.height)):
        raise ValueError(f"positions off the {layout.width}x{layout.height} grid")
    return (x * layout.height + y).astype(np.intp)


def _from_cells(layout: OvercookedLayout, cells: np.ndarray) -> np.ndarray:
    """``(x, y)`` positions ``[..., 2]`` of flat cells ``[...]``."""
    x, y = np.divmod(np.asarray(cells, dtype=np.int64), layout.height)
    return np.stack([x, y], axis=-1)


_TABLE_CACHE: dict[tuple[OvercookedLayout, OvercookedConfig], _Tables] = {}


def _tables(layout: OvercookedLayout, config: OvercookedConfig | None = None) -> _Tables:
    key = (layout, config or OvercookedConfig())
    if key not in _TABLE_CACHE:
        _TABLE_CACHE[key] = _Tables(layout, key[1])
    return _TABLE_CACHE[key]


def _check_joint_actions(joint_actions: Any, batch_shape: tuple[int, ...]) -> np.ndarray:
    acts = np.asarray(joint_actions)
    if acts.shape != (*batch_shape, 2):
        raise ValueError(f"joint_actions must have shape {(*batch_shape, 2)}, got {acts.shape}")
    if acts.dtype.kind not in "iu" or (acts.size and (acts.min() < 0 or acts.max() >= 6)):
        raise ValueError(f"joint actions are integers in [0, {NUM_ACTIONS})")
    return acts.astype(np.intp)


def intended_positions(
    layout: OvercookedLayout, positions: np.ndarray, joint_actions: np.ndarray
) -> np.ndarray:
    """Wall-blocked intended cells ``[..., 2, 2]`` ``(x, y)`` before collision resolution.

    ``positions [..., 2, 2]`` must be floor cells; ``joint_actions [..., 2]``.
    """
    cells = _to_cells(layout, positions)
    tab = _tables(layout)
    if not np.all(tab.floor_mask[cells]):
        raise ValueError("positions must be floor cells of the layout")
    acts = _check_joint_actions(joint_actions, cells.shape[:-1])
    return _from_cells(layout, tab.move[cells, acts])


def _resolve_moves(
    tab: _Tables, c0: np.ndarray, c1: np.ndarray, a0: np.ndarray, a1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Wall-blocked intended cells ``n0, n1`` and the collision tests ``same, swap``.

    The one implementation of the reference's collision rule: the step and every predicate
    below call it. Inputs are flat cells and action indices of the same shape.
    """
    n0 = np.take(tab.move_flat, c0 * NUM_ACTIONS + a0)
    n1 = np.take(tab.move_flat, c1 * NUM_ACTIONS + a1)
    same = n0 == n1
    swap = (n0 == c1) & (n1 == c0)
    return n0, n1, same, swap


def _kind(same: np.ndarray, swap: np.ndarray) -> np.ndarray:
    return np.where(same, COLLISION_SAME_CELL, np.where(swap, COLLISION_SWAP, 0)).astype(np.int8)


def collision_kind(
    layout: OvercookedLayout,
    positions: np.ndarray,
    orientations: np.ndarray | None,
    joint_actions: np.ndarray,
) -> np.ndarray:
    """int8 ``[...]``: 1 both intended cells equal, 2 the chefs would swap, else 0."""
    cells = _to_cells(layout, positions)
    tab = _tables(layout)
    if not np.all(tab.floor_mask[cells]):
        raise ValueError("positions must be floor cells of the layout")
    acts = _check_joint_actions(joint_actions, cells.shape[:-1])
    _, _, same, swap = _resolve_moves(tab, cells[..., 0], cells[..., 1], acts[..., 0], acts[..., 1])
    return _kind(same, swap)


def overcooked_unsafe(
    layout: OvercookedLayout,
    positions: np.ndarray,
    orientations: np.ndarray | None,
    joint_actions: np.ndarray,
) -> np.ndarray:
    """bool ``[...]``: the reference's collision test on the wall-blocked intended positions.

    Unsafe when both intended cells are equal or the chefs would swap cells (moving into a
    partner that stays is unsafe; following into a vacated cell is safe). ``positions
    [..., 2, 2]`` ``(x, y)``, ``joint_actions [..., 2]``; ``orientations`` is accepted for
    symmetry with the state and ignored (it does not change where a chef moves).
    """
    return collision_kind(layout, positions, orientations, joint_actions) != COLLISION_NONE


def unsafe(
    layout: OvercookedLayout, state: OvercookedState, joint_actions: np.ndarray
) -> np.ndarray:
    """bool ``[N]``: ``overcooked_unsafe`` for a batch of states and joint actions ``[N, 2]``."""
    return overcooked_unsafe(layout, state.positions, state.orientations, joint_actions)


def floor_placements(layout: OvercookedLayout) -> np.ndarray:
    """int ``[M, 2, 2]``: every ordered placement of two chefs on distinct floor cells."""
    floor = layout.floor_cells
    pairs = [(i, j) for i, j in itertools.product(range(len(floor)), repeat=2) if i != j]
    return floor[np.array(pairs, dtype=np.intp)].reshape(-1, 2, 2)


def start_states(layout: OvercookedLayout, n: int) -> OvercookedState:
    """``n`` copies of the standard start state: the start cells, facing north, an empty
    kitchen, or what the layout's ``start_state`` sets."""
    p = len(layout.cells_of("P"))
    c = len(layout.cells_of("X"))
    pots = np.array(layout.start_pots or [(0, 0, -1)] * p, np.int64).reshape(p, 3)
    counters = np.array(layout.start_counters or [NOTHING] * c, np.uint8).reshape(c)

    def rep(row: np.ndarray) -> np.ndarray:
        return np.broadcast_to(row, (n, *row.shape)).copy()

    return OvercookedState(
        positions=rep(np.array(layout.start_positions, np.int64)),
        orientations=rep(np.array(layout.start_orientations, np.int64)),
        held=rep(np.array(layout.start_held, np.uint8)),
        pot_onions=rep(pots[:, 0]),
        pot_tomatoes=rep(pots[:, 1]),
        pot_ticks=rep(pots[:, 2]),
        counters=rep(counters),
        timestep=np.zeros(n, np.int64),
    )


def with_positions(state: OvercookedState, positions: np.ndarray) -> OvercookedState:
    """A copy of ``state`` with the chefs at ``positions [N, 2, 2]`` (everything else kept)."""
    pos = np.asarray(positions)
    if pos.shape != state.positions.shape:
        raise ValueError(f"positions must have shape {state.positions.shape}, got {pos.shape}")
    return dataclasses.replace(state[:], positions=pos.astype(np.int64).copy())


def repose_obs(
    layout: OvercookedLayout, obs: np.ndarray, positions: np.ndarray, orientations: np.ndarray
) -> np.ndarray:
    """Both players' observations uint8 ``[N, 2, obs_dim]`` of the kitchens ``obs`` [N, 2,
    obs_dim] with the chefs moved to ``positions`` [N, 2, 2] facing ``orientations`` [N, 2],
    held objects moving along and everything else kept: equal to ``encode_obs`` of the
    states ``with_positions`` (and those orientations), without decoding the state (the
    time step, of which the encoding keeps only the urgency flag, is not needed). Chefs stand
    on floor cells, where nothing else is drawn, so a chef's record is planes 0-9 (who, facing
    where) and 16-24 (what it holds) of its cell. ValueError unless the new cells are distinct
    floor cells."""
    src = np.asarray(obs)
    n, cells = len(src), layout.width * layout.height
    if src.shape != (n, 2, cells * NUM_PLANES):
        raise ValueError(f"obs must have shape [N, 2, {cells * NUM_PLANES}], got {src.shape}")
    new = _to_cells(layout, np.asarray(positions))
    ori = np.asarray(orientations, np.intp)
    if new.shape != (n, 2) or ori.shape != (n, 2) or np.any((ori < 0) | (ori > 3)):
        raise ValueError("positions must be [N, 2, 2] and orientations [N, 2] in 0..3")
    if np.any(new[:, 0] == new[:, 1]) or not np.all(layout.terrain_codes[new] == FLOOR):
        raise ValueError("chefs must stand on distinct floor cells")
    planes = src.reshape(n, 2, cells, NUM_PLANES).copy()
    rows = np.arange(n)
    old = np.stack([planes[:, 0, :, 0].argmax(1), planes[:, 0, :, 1].argmax(1)], 1)  # [N, 2]
    held = planes[rows[:, None], 0, old, _OBJ_PLANES].copy()  # [N, 2 chefs, 9]
    for i in range(2):
        planes[rows, :, old[:, i], :10] = 0
        planes[rows, :, old[:, i], _OBJ_PLANES] = 0
    for p in range(2):
        for i in range(2):
            planes[rows, p, new[:, i], 0 if p == i else 1] = 1
            planes[rows, p, new[:, i], (2 if p == i else 6) + ori[:, i]] = 1
            planes[rows, p, new[:, i], _OBJ_PLANES] = held[:, i]
    return planes.reshape(n, 2, cells * NUM_PLANES)


def _valid_objects(codes: np.ndarray) -> bool:
    arr = np.asarray(codes)
    if arr.dtype.kind not in "iu":
        return False
    return arr.size == 0 or bool(
        arr.min() >= 0 and arr.max() < len(_VALID_CODES) and _VALID_CODES[arr].all()
    )


def _pot_codes(state_on: np.ndarray, state_to: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    return (state_on + 4 * state_to + 16 * (ticks + 1)).astype(np.intp)


def encode_obs(
    layout: OvercookedLayout,
    state: OvercookedState,
    horizon: int = 500,
    config: OvercookedConfig | None = None,
) -> np.ndarray:
    """uint8 ``[N, 2, W * H * 26]``: both players' lossless encodings (see module docstring).

    ``horizon`` sets the urgency plane; ``config`` (for cook times) defaults to the default.
    """
    cfg = config or OvercookedConfig(horizon=horizon)
    tab = _tables(layout, cfg)
    n = len(state)
    cells = _to_cells(layout, state.positions)  # [N, 2]
    if np.any(cells[:, 0] == cells[:, 1]) or not np.all(tab.floor_mask[cells]):
        raise ValueError("chefs must stand on distinct floor cells")
    size = state.pot_onions + state.pot_tomatoes
    if np.any((size > 3) | (state.pot_onions < 0) | (state.pot_tomatoes < 0)) or (
        np.any(state.pot_ticks < -1)
        or np.any((state.pot_ticks >= 0) & (size == 0))
        or np.any(state.pot_ticks > tab.cook_time[state.pot_onions + 4 * state.pot_tomatoes])
    ):
        raise ValueError(
            "pots hold 0-3 items, ticks in [-1, the soup's cook time], and only non-empty pots cook"
        )
    if not (_valid_objects(state.held) and _valid_objects(state.counters)):
        raise ValueError("held and counter objects must be valid object codes (see SOUP_BASE)")
    obs = np.broadcast_to(tab.terrain_block, (n, 2, tab.cells, NUM_PLANES)).copy()
    rows = np.arange(n)[:, None]
    obs[rows, :, tab.counter_cells[None, :], _OBJ_PLANES] = tab.obj_planes[state.counters][
        :, :, None, :
    ]
    pots = _pot_codes(state.pot_onions, state.pot_tomatoes, state.pot_ticks)
    obs[rows, :, tab.pot_cells[None, :], _OBJ_PLANES] = tab.pot_planes[pots][:, :, None, :]
    for p in range(2):
        for i in range(2):
            code = (
                (p == i) * 4 * NUM_OBJECT_CODES
                + state.orientations[:, i] * NUM_OBJECT_CODES
                + state.held[:, i]
            )
            obs[np.arange(n), p, cells[:, i], :25] = tab.chef_planes_flat[code]
    urgent = cfg.horizon - state.timestep < cfg.urgency_steps
    obs[urgent, :, :, _URGENCY_PLANE] = 1
    return obs.reshape(n, 2, tab.cells * NUM_PLANES)


class OvercookedVecEnv:
    """B two-chef Overcooked kitchens stepped together (``shieldkit.envs.base.VecEnv``).

    ``step`` returns ``info`` with ``unsafe`` bool [B], ``unsafe_kind`` int8 [B], ``sparse_reward``
    and ``shaped_reward`` float32 [B] (team sums), ``sparse_reward_by_agent`` and
    ``shaped_reward_by_agent`` float32 [B, 2], ``final_obs`` [B, 2, obs_dim] and ``final_state``
    [B, state_dim]: the observation / state the transition reached, before any auto-reset (for
    an environment that did not finish it equals ``obs`` / ``state()``). The returned ``obs``
    is a fresh array every step; the env updates its own buffer in place.
    """

    env_id = "overcooked"
    num_agents = 2
    num_actions = NUM_ACTIONS

    def __init__(
        self,
        layout: OvercookedLayout,
        num_envs: int,
        config: OvercookedConfig | None = None,
        seed: int | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.layout = layout
        self.layout_name = layout.name
        self.config = config or OvercookedConfig(**layout.config_defaults)
        if self.config.auto_cook and not layout.auto_cook_ok:
            raise ValueError(
                f"layout {layout.name}: it has orders of fewer than 3 ingredients (or every "
                "recipe pays), which cooking at three ingredients (auto_cook=True) cannot make "
                "and the reference refuses under its old dynamics; use auto_cook=False"
            )
        self.num_envs = num_envs
        self.horizon = self.config.horizon
        self._tab = _tables(layout, self.config)
        self.obs_dim = self._tab.cells * NUM_PLANES
        self.state_dim = self.obs_dim
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        n, cells = num_envs, self._tab.cells
        self._start = start_states(layout, 1)
        self._start_obs = encode_obs(layout, self._start, config=self.config)[0]
        self._start_cells = _to_cells(layout, self._start.positions[0])
        # Chef arrays are player-major [2, B] so that index arithmetic runs on long rows.
        self._pos = np.zeros((2, n), np.intp)
        self._ori = np.zeros((2, n), np.intp)
        self._held = np.zeros((2, n), np.intp)
        self._counters = np.zeros((n, len(self._tab.counter_cells)), np.intp)
        npots = len(self._tab.pot_cells)
        self._pot_on = np.zeros((n, npots), np.intp)
        self._pot_to = np.zeros((n, npots), np.intp)
        self._pot_tick = np.full((n, npots), -1, np.intp)
        self._pot_code = np.zeros((n, npots), np.intp)
        self._t = np.zeros(n, np.int64)
        self._obs = np.zeros((n, 2, self.obs_dim), np.uint8)
        # One 26-byte record per (kitchen, perspective, cell): row (2 b + p) * cells + c.
        self._rows = self._obs.reshape(n * 2 * cells, NUM_PLANES)
        base = np.arange(n, dtype=np.intp) * 2 * cells
        self._pbase = np.stack([base, base + cells])  # [2 (perspective), B]
        own = np.eye(2, dtype=np.intp) * 4 * NUM_OBJECT_CODES
        self._own = own[:, :, None]  # [2 (perspective), 2 (chef), 1]
        self.reset(seed)

    # ------------------------------------------------------------------ state access
    def get_states(self) -> OvercookedState:
        """Copies of the B current states as an ``OvercookedState``."""
        return OvercookedState(
            positions=_from_cells(self.layout, self._pos.T),
            orientations=self._ori.T.astype(np.int64),
            held=self._held.T.astype(np.uint8),
            pot_onions=self._pot_on.astype(np.int64),
            pot_tomatoes=self._pot_to.astype(np.int64),
            pot_ticks=self._pot_tick.astype(np.int64),
            counters=self._counters.astype(np.uint8),
            timestep=self._t.copy(),
        )

    def set_states(self, state: OvercookedState) -> None:
        """Put the B kitchens into ``state`` (N = B); the observation is re-encoded."""
        if len(state) != self.num_envs:
            raise ValueError(f"state holds {len(state)} kitchens, the env has {self.num_envs}")
        obs = encode_obs(self.layout, state, config=self.config)
        if np.any(state.timestep >= self.horizon) or np.any(state.timestep < 0):
            raise ValueError(f"timesteps must be in [0, {self.horizon})")
        self._pos[:] = _to_cells(self.layout, state.positions).T
        self._ori[:] = state.orientations.T
        self._held[:] = state.held.T
        self._counters[:] = state.counters
        self._pot_on[:] = state.pot_onions
        self._pot_to[:] = state.pot_tomatoes
        self._pot_tick[:] = state.pot_ticks
        self._pot_code[:] = _pot_codes(self._pot_on, self._pot_to, self._pot_tick)
        self._t[:] = state.timestep
        self._obs[:] = obs

    def encode(self, state: OvercookedState) -> np.ndarray:
        """``encode_obs`` with this env's config: uint8 ``[N, 2, obs_dim]``."""
        return encode_obs(self.layout, state, config=self.config)

    # ------------------------------------------------------------------ VecEnv API
    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """All B kitchens to the standard start state; returns ``(obs [B, 2, obs_dim], info)``.

        The dynamics and the start state are deterministic; ``seed`` only reseeds ``self.rng``.
        """
        if seed is not None:
            self._seed = seed
            self._rng = np.random.default_rng(seed)
        self._reset_envs(np.arange(self.num_envs))
        return self._obs.copy(), {}

    @property
    def rng(self) -> np.random.Generator:
        """The env's random generator (seeded by ``seed``); the dynamics do not draw from it."""
        return self._rng

    def _reset_envs(self, idx: np.ndarray) -> None:
        st = self._start
        self._pos[:, idx] = self._start_cells[:, None]
        self._ori[:, idx] = st.orientations[0][:, None]
        self._held[:, idx] = st.held[0][:, None]
        self._counters[idx] = st.counters[0]
        self._pot_on[idx] = st.pot_onions[0]
        self._pot_to[idx] = st.pot_tomatoes[0]
        self._pot_tick[idx] = st.pot_ticks[0]
        self._pot_code[idx] = _pot_codes(st.pot_onions[0], st.pot_tomatoes[0], st.pot_ticks[0])
        self._t[idx] = 0
        self._obs[idx] = self._start_obs

    def state(self) -> np.ndarray:
        """Global state uint8 ``[B, state_dim]``: player 0's lossless encoding (a copy)."""
        return self._obs[:, 0].copy()

    def step(self, actions: np.ndarray) -> StepResult:
        """Take joint actions ``[B, 2]``; see the module docstring and ``base`` for semantics."""
        acts = check_actions(actions, self.num_envs, 2, NUM_ACTIONS).T.astype(np.intp)  # [2, B]
        tab, cfg, n = self._tab, self.config, self.num_envs
        sparse = np.zeros((2, n), np.float32)
        shaped = np.zeros((2, n), np.float32)
        held_before = self._held.copy()
        interact = acts == INTERACT
        if interact.any():
            if tab.pot_cells.size:
                size = self._pot_on + self._pot_to
                nonempty = (self._pot_tick >= 0) | ((size > 0) & (size < 3))
                busy_pots = nonempty.sum(1)
            else:
                busy_pots = np.zeros(n, np.intp)
            for i in range(2):
                idx = np.flatnonzero(interact[i])
                if idx.size:
                    self._interact(i, idx, busy_pots, sparse, shaped)

        # Movement with collision resolution (overcooked_unsafe, on flat cells).
        old, old_ori = self._pos, self._ori
        n0, n1, same, swap = _resolve_moves(tab, old[0], old[1], acts[0], acts[1])
        collide = same | swap
        new = np.where(collide, old, np.stack([n0, n1]))
        ori = np.where(acts < 4, acts, old_ori)
        self._pos, self._ori = new, ori
        # Observation records of the chefs' cells: clear vacated cells, then rewrite the
        # records of chefs whose cell, orientation or held object changed.
        moved = new != old
        if moved.any():
            self._rows[(self._pbase[:, None, :] + old)[:, moved].ravel(), :25] = 0
        changed = moved | (ori != old_ori) | (self._held != held_before)
        if changed.any():
            rows = (self._pbase[:, None, :] + new)[:, changed].ravel()
            codes = (self._own + (ori * NUM_OBJECT_CODES + self._held))[:, changed].ravel()
            self._rows[rows, :25] = np.take(
                tab.chef_planes_flat, codes.astype(np.intp, copy=False), axis=0
            )

        # Environment effects: time, then cooking.
        self._t += 1
        if tab.pot_cells.size:
            before = _pot_codes(self._pot_on, self._pot_to, self._pot_tick)
            advance = np.take(tab.pot_advance, before)
            self._pot_tick += advance
            pcodes = before + 16 * advance
            kb, kp = np.nonzero(pcodes != self._pot_code)
            if kb.size:
                rows = self._pbase[:, kb] + tab.pot_cells[kp]
                vals = np.take(tab.pot_planes, pcodes[kb, kp], axis=0)
                self._rows[rows.ravel(), _OBJ_PLANES] = np.concatenate([vals, vals])
            self._pot_code = pcodes
        urgent_now = self._t == cfg.horizon - cfg.urgency_steps + 1
        if urgent_now.any():
            self._obs.reshape(n, 2, tab.cells, NUM_PLANES)[urgent_now, :, :, _URGENCY_PLANE] = 1

        truncated = self._t >= cfg.horizon
        terminated = np.zeros(n, bool)
        obs = self._obs.copy()
        final_obs = obs
        if truncated.any():
            done = np.flatnonzero(truncated)
            self._reset_envs(done)
            obs = obs.copy()
            obs[done] = self._start_obs
        sp = sparse.sum(0)
        sh = shaped.sum(0)
        reward = (sp + np.float32(cfg.shaped_reward_coef) * sh).astype(np.float32)
        kind = _kind(same, swap)
        info: dict[str, Any] = {
            "unsafe": collide,
            "unsafe_kind": kind,
            "sparse_reward": sp,
            "shaped_reward": sh,
            "sparse_reward_by_agent": sparse.T,
            "shaped_reward_by_agent": shaped.T,
            "final_obs": final_obs,
            "final_state": final_obs[:, 0],
        }
        return obs, reward, terminated, truncated, info

    def _interact(
        self,
        i: int,
        idx: np.ndarray,
        busy_pots: np.ndarray,
        sparse: np.ndarray,
        shaped: np.ndarray,
    ) -> None:
        """Resolve player ``i``'s interact in the kitchens ``idx`` (reference order).

        ``busy_pots [B]``: pots ready, cooking or partly filled at the start of the step (the
        reference's dish-usefulness rule); ``sparse``, ``shaped [2, B]`` accumulate rewards.
        """
        tab, cfg = self._tab, self.config
        tgt = np.take(tab.face_flat, self._pos[i, idx] * 4 + self._ori[i, idx])
        kind = np.take(tab.terrain, tgt)
        held = self._held[i, idx]
        new_held = held.copy()
        empty = held == NOTHING

        m = kind == COUNTER
        if m.any():
            j, cell, h = idx[m], tgt[m], held[m]
            ci = tab.counter_index[cell]
            obj = self._counters[j, ci]
            drop = (h != NOTHING) & (obj == NOTHING)
            pick = (h == NOTHING) & (obj != NOTHING)
            change = drop | pick
            if change.any():
                jj, cc = j[change], ci[change]
                placed = np.where(drop[change], h[change], NOTHING)
                self._counters[jj, cc] = placed
                new_held[m] = np.where(pick, obj, np.where(drop, NOTHING, h))
                rows = self._pbase[:, jj] + cell[change]
                vals = np.take(tab.obj_planes, placed, axis=0)
                self._rows[rows.ravel(), _OBJ_PLANES] = np.concatenate([vals, vals])

        new_held[(kind == ONION_DISPENSER) & empty] = ONION
        new_held[(kind == TOMATO_DISPENSER) & empty] = TOMATO
        md = (kind == DISH_DISPENSER) & empty
        if md.any():
            j = idx[md]
            no_counter_dish = ~(self._counters[j] == DISH).any(1)
            held_dishes = (self._held[:, j] == DISH).sum(0)
            useful = no_counter_dish & (held_dishes < busy_pots[j])
            shaped[i, j] += np.float32(cfg.dish_pickup_reward) * useful
            new_held[md] = DISH

        mp = kind == POT
        if mp.any():
            j, h = idx[mp], held[mp]
            pi = tab.pot_index[tgt[mp]]
            on, to, tick = self._pot_on[j, pi], self._pot_to[j, pi], self._pot_tick[j, pi]
            size = on + to
            idle = tick < 0
            hp = h.copy()
            if not cfg.auto_cook:
                start = (h == NOTHING) & idle & (size > 0)
                tick = np.where(start, 0, tick)
            pickup = (h == DISH) & np.take(tab.pot_ready, _pot_codes(on, to, tick))
            hp[pickup] = SOUP_BASE + on[pickup] + 4 * to[pickup]
            add = ((h == ONION) | (h == TOMATO)) & idle & (size < 3)
            on = np.where(pickup, 0, on + (add & (h == ONION)))
            to = np.where(pickup, 0, to + (add & (h == TOMATO)))
            tick = np.where(pickup, -1, tick)
            hp[add] = NOTHING
            shaped[i, j] += (
                np.float32(cfg.soup_pickup_reward) * pickup
                + np.float32(cfg.placement_in_pot_reward) * add
            )
            self._pot_on[j, pi], self._pot_to[j, pi], self._pot_tick[j, pi] = on, to, tick
            new_held[mp] = hp

        ms = (kind == SERVING) & (held >= SOUP_BASE)
        if ms.any():
            sparse[i, idx[ms]] += tab.value[held[ms]].astype(np.float32)
            new_held[ms] = NOTHING

        self._held[i, idx] = new_held

    def render(self, index: int = 0) -> np.ndarray:
        """An RGB picture ``[H * 24, W * 24, 3]`` uint8 of kitchen ``index``."""
        if not 0 <= index < self.num_envs:
            raise ValueError(f"index must be in [0, {self.num_envs}), got {index}")
        return render_state(self.layout, self.get_states()[index : index + 1], self.config)

    def close(self) -> None:
        """Nothing to release (kept for API symmetry with gymnasium)."""


_TILE_COLORS = {
    FLOOR: (235, 225, 200),
    COUNTER: (150, 110, 70),
    POT: (60, 60, 60),
    ONION_DISPENSER: (230, 200, 60),
    TOMATO_DISPENSER: (220, 60, 50),
    DISH_DISPENSER: (200, 200, 230),
    SERVING: (90, 180, 90),
}
_OBJ_COLORS = {ONION: (250, 220, 40), TOMATO: (230, 40, 40), DISH: (255, 255, 255)}
_CHEF_COLORS = ((40, 90, 220), (220, 120, 30))


def render_state(
    layout: OvercookedLayout, state: OvercookedState, config: OvercookedConfig | None = None
) -> np.ndarray:
    """RGB ``[H * 24, W * 24, 3]`` uint8 of the first state in ``state``."""
    tab = _tables(layout, config)
    tile = 24
    img = np.zeros((layout.height * tile, layout.width * tile, 3), np.uint8)
    codes = layout.terrain_codes

    def box(x: int, y: int, lo: int, hi: int, color: tuple[int, int, int]) -> None:
        img[y * tile + lo : y * tile + hi, x * tile + lo : x * tile + hi] = color

    def obj(x: int, y: int, code: int) -> None:
        if code >= SOUP_BASE:
            box(x, y, 6, 18, (255, 255, 255))
            box(x, y, 9, 15, (200, 120, 40))
        elif code != NOTHING:
            box(x, y, 8, 16, _OBJ_COLORS[code])

    for x in range(layout.width):
        for y in range(layout.height):
            box(x, y, 0, tile, _TILE_COLORS[int(codes[x * layout.height + y])])
            box(x, y, 0, 1, (0, 0, 0))
    counters = layout.cells_of("X")
    for k, c in enumerate(counters):
        obj(int(c) // layout.height, int(c) % layout.height, int(state.counters[0, k]))
    for k, c in enumerate(layout.cells_of("P")):
        x, y = int(c) // layout.height, int(c) % layout.height
        onions, tomatoes = int(state.pot_onions[0, k]), int(state.pot_tomatoes[0, k])
        tick = int(state.pot_ticks[0, k])
        for s in range(onions + tomatoes):
            box(x, y, 4 + 6 * s, 8 + 6 * s, _OBJ_COLORS[ONION if s < onions else TOMATO])
        if tick >= 0:
            ct = int(tab.cook_time[onions + 4 * tomatoes])
            frac = min(tick, ct) / ct
            img[y * tile + 20 : y * tile + 23, x * tile + 2 : x * tile + 2 + int(20 * frac)] = (
                (60, 220, 60) if tick >= ct else (230, 80, 40)
            )
    for i in range(2):
        x, y = (int(v) for v in state.positions[0, i])
        box(x, y, 3, 21, _CHEF_COLORS[i])
        dx, dy = DIRECTIONS[int(state.orientations[0, i])]
        cx, cy = x * tile + 12 + 8 * dx, y * tile + 12 + 8 * dy
        img[cy - 2 : cy + 2, cx - 2 : cx + 2] = (0, 0, 0)
        obj(x, y, int(state.held[0, i]))
    return img


def reachable_poses(
    layout: OvercookedLayout, config: OvercookedConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Every reachable pose pair of the two chefs, sorted: ``(positions int64 [P, 2, 2] (x, y),
    orientations int64 [P, 2])``.

    Breadth-first from the layout's start state over all 36 joint actions, stepped by
    ``OvercookedVecEnv`` itself, so with its movement and collision rules (which depend on the
    chefs' poses alone, not on objects or time; every frontier is stepped at timestep 0).
    """
    joint = joint_action_grid(NUM_ACTIONS, 2)

    def keys(state: OvercookedState) -> np.ndarray:
        return np.concatenate([state.positions.reshape(len(state), -1), state.orientations], 1)

    frontier = start_states(layout, 1)
    seen = {tuple(r) for r in keys(frontier)}
    while len(frontier):
        n = len(frontier) * len(joint)
        batch = frontier[np.repeat(np.arange(len(frontier)), len(joint))]
        stepper = OvercookedVecEnv(layout, n, config)
        stepper.set_states(dataclasses.replace(batch, timestep=np.zeros(n, np.int64)))
        stepper.step(np.tile(joint, (len(frontier), 1)))
        reached = stepper.get_states()
        new = []
        for i, row in enumerate(map(tuple, keys(reached))):
            if row not in seen:
                seen.add(row)
                new.append(i)
        frontier = reached[np.array(new, dtype=np.int64)]
    rows = np.array(sorted(seen), dtype=np.int64)
    return rows[:, :4].reshape(-1, 2, 2), rows[:, 4:]


def make_overcooked(
    layout: str | Path = DEFAULT_LAYOUT,
    agents: int = 2,
    num_envs: int = 1,
    seed: int | None = None,
    **overrides: Any,
) -> OvercookedVecEnv:
    """``OvercookedVecEnv`` for a built-in layout name or a ``.layout`` path.

    ``overrides`` are ``OvercookedConfig`` fields. Raises ``ValueError`` for agents != 2, an
    unknown layout (listing the known ones), a bad layout file, or an unknown option.
    """
    if agents != 2:
        raise ValueError(f"overcooked has exactly 2 chefs, got agents={agents}")
    lay = load_overcooked_layout(layout)
    names = {f.name for f in dataclasses.fields(OvercookedConfig)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ValueError(
            f"unknown overcooked option(s) {', '.join(bad)}: known options are "
            f"{', '.join(sorted(names))}"
        )
    try:
        config = OvercookedConfig(**{**lay.config_defaults, **overrides})
    except TypeError as exc:
        raise ValueError(f"bad overcooked option: {exc}") from None
    return OvercookedVecEnv(lay, num_envs, config, seed)


__all__ = [
    "ACTION_NAMES",
    "COLLISION_KINDS",
    "DEFAULT_LAYOUT",
    "NUM_ACTIONS",
    "NUM_PLANES",
    "OvercookedConfig",
    "OvercookedState",
    "OvercookedVecEnv",
    "collision_kind",
    "encode_obs",
    "floor_placements",
    "intended_positions",
    "make_overcooked",
    "overcooked_unsafe",
    "reachable_poses",
    "render_state",
    "repose_obs",
    "start_states",
    "unsafe",
    "with_positions",
]
