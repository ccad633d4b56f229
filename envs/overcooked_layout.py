"""Overcooked layouts: the reference ``.layout`` file format, parsed safely.

A ``.layout`` file is a Python dict literal, read with ``ast.literal_eval`` (never executed;
the one call it may hold is ``float("inf")``-style, replaced by its value before evaluation)
with a ``"grid"`` string and optional keys, each with the meaning it has in the reference
``overcooked-ai==1.1.0``:

- ``start_all_orders``: the soups that pay on delivery, ``[{"ingredients": [...]}, ...]``
  (1-3 of ``"onion"``, ``"tomato"``); none listed means every recipe pays. A soup that matches
  no order pays 0. ``start_bonus_orders`` (a subset) pay ``order_bonus`` (default 2) times.
- Cook time and value of each recipe (``recipe_time`` / ``recipe_value``), the reference's
  rule, first match wins: ``cook_time`` / ``delivery_reward`` (one number for every recipe);
  else ``recipe_times`` / ``recipe_values`` (one number per entry of ``start_all_orders``, for
  the listed recipes); else ``onion_time`` and ``tomato_time`` / ``onion_value`` and
  ``tomato_value`` (per ingredient, summed over the recipe); else 20. A zero counts as absent,
  as in the reference, and the key combinations the reference refuses are refused.
- ``rew_shaping_params``: placement, dish and soup pickup rewards (distance terms must be 0);
  ``order_bonus``; ``num_items_for_soup`` and ``max_num_ingredients``: only 3.
- ``start_state``: the reference's state dict (players with position, orientation and held
  object; soups in pots and objects on counters; ``all_orders`` and ``bonus_orders``, which
  then decide what pays), replacing the standard start state.

Grid tiles: ``X`` counter, ``P`` pot, ``O`` onion dispenser, ``T`` tomato dispenser, ``D`` dish
dispenser, ``S`` serving window, space floor, digits ``1`` and ``2`` the start cells of player
0 and player 1 (floor). Coordinates are reference ``(x, y)``: x the column, y the row, from the
top-left. What shieldkit cannot play (more than two chefs, ...) is refused with one line that
names the feature, never approximated.

Internally a cell is the flat index ``c = x * H + y``, which is also the cell's position in the
flattened ``(W, H, 26)`` lossless encoding (offset ``c * 26``). A recipe of ``o`` onions and
``t`` tomatoes has the index ``o + 4 * t`` (the soup's object code minus ``SOUP_BASE``).
"""

from __future__ import annotations

import ast
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.untrusted import MAX_LAYOUT_BYTES, check_grid, read_text

BUILTIN_LAYOUTS = (
    "cramped_room",
    "coordination_ring",
    "asymmetric_advantages",
    "asymmetric_advantages_tomato",
    "bonus_order_test",
    "bottleneck",
    "centre_objects",
    "centre_pots",
    "corridor",
    "counter_circuit",
    "counter_circuit_o_1order",
    "cramped_corridor",
    "cramped_room_o_3orders",
    "cramped_room_tomato",
    "five_by_five",
    "forced_coordination",
    "forced_coordination_tomato",
    "inverse_marshmallow_experiment",
    "large_room",
    "long_cook_time",
    "m_shaped_s",
    "marshmallow_experiment",
    "marshmallow_experiment_coordination",
    "mdp_test",
    "pipeline",
    "scenario1_s",
    "scenario2",
    "scenario2_s",
    "scenario3",
    "scenario4",
    "schelling",
    "schelling_s",
    "simple_o",
    "simple_o_t",
    "simple_tomato",
    "small_corridor",
    "soup_coordination",
    "tutorial_0",
    "tutorial_1",
    "tutorial_2",
    "tutorial_3",
    "unident",
    "you_shall_not_pass",
)
"""Layouts shipped in ``shieldkit/envs/layouts/<name>.layout``: every layout of
``overcooked-ai==1.1.0`` that two chefs can play (the paper's two first)."""

UNSUPPORTED_REFERENCE_LAYOUTS = {
    "cramped_room_single": "it has 1 chef; shieldkit's Overcooked has exactly 2",
    "multiplayer_schelling": "it has 4 chefs; shieldkit's Overcooked has exactly 2",
}
"""Reference layouts that shieldkit refuses, with the feature each one needs."""

TILE_CODES = {" ": 0, "X": 1, "P": 2, "O": 3, "T": 4, "D": 5, "S": 6}
"""Terrain code of each tile character (0 is floor)."""
FLOOR, COUNTER, POT, ONION_DISPENSER, TOMATO_DISPENSER, DISH_DISPENSER, SERVING = range(7)

DIRECTIONS = np.array([[0, -1], [0, 1], [1, 0], [-1, 0]], dtype=np.int64)
"""``(dx, dy)`` of orientations / move actions 0 north, 1 south, 2 east, 3 west: ``[4, 2]``."""

NOTHING, ONION, TOMATO, DISH = 0, 1, 2, 3
SOUP_BASE = 4
"""Object codes: 0 nothing, 1 onion, 2 tomato, 3 dish, ``4 + onions + 4 * tomatoes`` a soup."""

RECIPES = tuple((o, t) for t in range(4) for o in range(4) if 1 <= o + t <= 3)
"""Every recipe ``(onions, tomatoes)`` (1-3 ingredients), in increasing index ``o + 4 * t``."""
NUM_RECIPE_INDICES = 16
"""Length of the per-recipe tables (index ``o + 4 * t``; entries of non-recipes are 0)."""
DEFAULT_RECIPE_TIME = 20
DEFAULT_RECIPE_VALUE = 20.0
MAX_COOK_TIME = 255
"""Longest cook time (the cook-time-remaining plane is one byte)."""

_ALLOWED_KEYS = {
    "grid",
    "start_all_orders",
    "start_bonus_orders",
    "rew_shaping_params",
    "cook_time",
    "delivery_reward",
    "recipe_times",
    "recipe_values",
    "onion_time",
    "tomato_time",
    "onion_value",
    "tomato_value",
    "order_bonus",
    "num_items_for_soup",
    "max_num_ingredients",
    "start_state",
}
_SHAPING_KEYS = {
    "PLACEMENT_IN_POT_REW": "placement_in_pot_reward",
    "DISH_PICKUP_REWARD": "dish_pickup_reward",
    "SOUP_PICKUP_REWARD": "soup_pickup_reward",
}
_ZERO_SHAPING_KEYS = ("DISH_DISP_DISTANCE_REW", "POT_DISTANCE_REW", "SOUP_DISTANCE_REW")
_INCOMPATIBLE = (
    ("delivery_reward", "onion_value"),
    ("delivery_reward", "recipe_values"),
    ("recipe_values", "onion_value"),
    ("cook_time", "onion_time"),
    ("cook_time", "recipe_times"),
    ("recipe_times", "onion_time"),
)
"""Key pairs the reference's recipe configuration refuses together."""


@dataclass(frozen=True)
class OvercookedLayout:
    """An Overcooked kitchen for two chefs (shapes: W width, H height, F floor cells)."""

    name: str
    """Layout name (``cramped_room``) or the path of the ``.layout`` file it was read from."""
    grid: tuple[str, ...]
    """The grid rows as in the file (with the start digits), one string per row y."""
    terrain: tuple[str, ...]
    """The grid rows with start digits replaced by floor (the reference's terrain matrix)."""
    width: int
    """W, the number of columns (x)."""
    height: int
    """H, the number of rows (y)."""
    start_positions: tuple[tuple[int, int], tuple[int, int]]
    """Start cell ``(x, y)`` of player 0 and player 1 (digits 1 and 2, or ``start_state``)."""
    orders: tuple[tuple[int, int], ...]
    """Soups that pay on delivery as ``(onions, tomatoes)``; every recipe when the file lists
    none (the reference's rule)."""
    bonus_orders: tuple[tuple[int, int], ...]
    """Orders that pay ``order_bonus`` times their value."""
    recipe_times: tuple[int, ...] = tuple(
        DEFAULT_RECIPE_TIME if (o, t) in RECIPES else 0 for t in range(4) for o in range(4)
    )
    """Cook time of each recipe by index ``onions + 4 * tomatoes`` (16 entries, 0 where no
    recipe), by the reference's rule (module docstring)."""
    recipe_values: tuple[float, ...] = tuple(
        DEFAULT_RECIPE_VALUE if (o, t) in RECIPES else 0.0 for t in range(4) for o in range(4)
    )
    """Delivery value of each recipe by index (before the order filter and the bonus)."""
    start_orientations: tuple[int, int] = (0, 0)
    """Start orientation of each player (0 north, 1 south, 2 east, 3 west)."""
    start_held: tuple[int, int] = (NOTHING, NOTHING)
    """Object code each player holds at the start (see ``SOUP_BASE``)."""
    start_pots: tuple[tuple[int, int, int], ...] | None = None
    """``(onions, tomatoes, tick)`` of each pot (``cells_of("P")`` order) at the start, tick -1
    while idle; None: every pot empty."""
    start_counters: tuple[int, ...] | None = None
    """Object code on each counter (``cells_of("X")`` order) at the start; None: all empty."""
    config_defaults: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    """``OvercookedConfig`` values the file sets (rewards, order bonus, ``auto_cook=False``
    for orders of fewer than 3 ingredients); overrides win."""

    @property
    def floor_cells(self) -> np.ndarray:
        """int ``[F, 2]``: every floor cell ``(x, y)``, row-major (by y, then x)."""
        return np.array(
            [
                (x, y)
                for y in range(self.height)
                for x in range(self.width)
                if self.tile(x, y) == " "
            ],
            dtype=np.int64,
        ).reshape(-1, 2)

    def tile(self, x: int, y: int) -> str:
        """The terrain character at ``(x, y)`` (floor is a space)."""
        return self.terrain[y][x]

    def cells_of(self, tile: str) -> np.ndarray:
        """Flat cell indices ``c = x * H + y`` of every ``tile``, in increasing order."""
        return np.array(
            sorted(
                x * self.height + y
                for y in range(self.height)
                for x in range(self.width)
                if self.tile(x, y) == tile
            ),
            dtype=np.intp,
        )

    @property
    def terrain_codes(self) -> np.ndarray:
        """int ``[W * H]``: terrain code (see ``TILE_CODES``) of every flat cell."""
        out = np.zeros(self.width * self.height, dtype=np.int64)
        for y in range(self.height):
            for x in range(self.width):
                out[x * self.height + y] = TILE_CODES[self.tile(x, y)]
        return out

    @property
    def auto_cook_ok(self) -> bool:
        """Whether every order has 3 ingredients, so that cooking at the third one
        (``auto_cook=True``, the reference's old dynamics) can make it; else the layout is
        played with ``auto_cook=False`` (its default), as the reference requires."""
        return all(o + t == 3 for o, t in self.orders)

    def recipe_time(self, onions: int, tomatoes: int) -> int:
        """Cook time of the soup of ``onions`` and ``tomatoes`` (the layout's rule)."""
        return self.recipe_times[onions + 4 * tomatoes]


def layout_summary(layout: OvercookedLayout) -> str:
    """One line about a layout for ``shieldkit envs``: size, pots, orders (``o`` onion, ``t``
    tomato, ``*`` bonus) and the cook times of the paying soups."""
    pots = len(layout.cells_of("P"))
    if set(layout.orders) == set(RECIPES) and not layout.bonus_orders:
        orders = "any soup"
    else:
        orders = ", ".join(
            "o" * o + "t" * t + ("*" if (o, t) in layout.bonus_orders else "")
            for o, t in layout.orders
        )
    times = sorted({layout.recipe_time(o, t) for o, t in layout.orders})
    cook = str(times[0]) if len(times) == 1 else f"{times[0]}-{times[-1]}"
    bonus = layout.config_defaults.get("order_bonus", 2.0)
    if layout.bonus_orders and bonus != 2.0:
        orders += f" (* pays x{bonus:g})"
    if not layout.auto_cook_ok:
        cook += ", interact to cook"
    start = "; own start state" if layout.start_pots or layout.start_orientations != (0, 0) else ""
    return (
        f"{layout.width}x{layout.height}, {pots} pot{'s' if pots > 1 else ''}; "
        f"orders {orders}; cook {cook}{start}"
    )


class _FloatCalls(ast.NodeTransformer):
    """Replace ``float("inf")``-style calls (one constant argument) by their value."""

    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        if (
            isinstance(node.func, ast.Name)
            and node.func.id == "float"
            and len(node.args) == 1
            and not node.keywords
            and isinstance(node.args[0], ast.Constant)
            and type(node.args[0].value) in (str, int, float)
        ):
            arg: Any = node.args[0].value
            try:
                value = float(arg)
            except ValueError:
                return node
            return ast.copy_location(ast.Constant(value), node)
        return node


def _literal(text: str) -> Any:
    """The value of a dict literal text; raises ValueError/SyntaxError on anything else."""
    tree = ast.parse(text.strip(), mode="eval")
    return ast.literal_eval(_FloatCalls().visit(tree))


def _recipe(order: Any, where: str) -> tuple[int, int]:
    """``(onions, tomatoes)`` of one order dict ``{"ingredients": [...]}``."""
    if not isinstance(order, dict) or not isinstance(order.get("ingredients"), (list, tuple)):
        raise ValueError(f"{where}: an order must be a dict with an 'ingredients' list")
    ing = list(order["ingredients"])
    bad = [i for i in ing if i not in ("onion", "tomato")]
    if bad or not 1 <= len(ing) <= 3:
        raise ValueError(f"{where}: an order needs 1-3 ingredients among 'onion', 'tomato'")
    return ing.count("onion"), ing.count("tomato")


def _orders(value: Any, where: str) -> tuple[tuple[int, int], ...]:
    """Recipes of an order list (None or [] give ()); duplicates are refused."""
    if value is None:
        return ()
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{where}: must be a list of orders")
    out = tuple(_recipe(o, where) for o in value)
    if len(set(out)) != len(out):
        raise ValueError(f"{where}: an order is listed twice")
    return out


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        raise ValueError(f"{where}: must be a number, got {value!r}")
    return float(value)


def _recipe_tables(
    spec: dict[str, Any], listed: tuple[tuple[int, int], ...], name: str
) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """Per-recipe cook times and values by the reference's rule (module docstring)."""
    for a, b in (("onion_time", "tomato_time"), ("onion_value", "tomato_value")):
        if (a in spec) != (b in spec):
            raise ValueError(f"layout {name}: '{a}' and '{b}' go together (both or neither)")
    for a, b in _INCOMPATIBLE:
        if a in spec and b in spec:
            raise ValueError(f"layout {name}: '{a}' and '{b}' cannot both be set")
    mappings: dict[str, dict[tuple[int, int], float]] = {}
    for key in ("recipe_times", "recipe_values"):
        if key not in spec:
            continue
        values = spec[key]
        if not listed:
            raise ValueError(f"layout {name}: '{key}' needs a non-empty 'start_all_orders'")
        if not isinstance(values, (list, tuple)) or len(values) != len(listed):
            raise ValueError(
                f"layout {name}: '{key}' needs one number per entry of 'start_all_orders' "
                f"({len(listed)})"
            )
        mappings[key] = {r: _number(v, f"layout {name}, {key}") for r, v in zip(listed, values)}
    num: dict[str, float] = {
        k: _number(spec[k], f"layout {name}, {k}")
        for k in (
            "cook_time",
            "delivery_reward",
            "onion_time",
            "tomato_time",
            "onion_value",
            "tomato_value",
        )
        if k in spec
    }

    def rule(onions: int, tomatoes: int, kind: str) -> float:
        # The reference's order: one number, the explicit list, per ingredient, default 20.
        single, listing = (
            ("cook_time", "recipe_times")
            if kind == "time"
            else (
                "delivery_reward",
                "recipe_values",
            )
        )
        if num.get(single):
            return num[single]
        if (onions, tomatoes) in mappings.get(listing, {}):
            return mappings[listing][(onions, tomatoes)]
        per_onion, per_tomato = num.get(f"onion_{kind}"), num.get(f"tomato_{kind}")
        if per_onion and per_tomato:
            return per_onion * onions + per_tomato * tomatoes
        return DEFAULT_RECIPE_TIME if kind == "time" else DEFAULT_RECIPE_VALUE

    times = [0] * NUM_RECIPE_INDICES
    values = [0.0] * NUM_RECIPE_INDICES
    for onions, tomatoes in RECIPES:
        t = rule(onions, tomatoes, "time")
        if t != int(t) or not 1 <= t <= MAX_COOK_TIME:
            raise ValueError(
                f"layout {name}: the cook time of a soup of {onions} onion(s) and {tomatoes} "
                f"tomato(es) is {t:g}; supported: whole numbers 1-{MAX_COOK_TIME}"
            )
        times[onions + 4 * tomatoes] = int(t)
        values[onions + 4 * tomatoes] = float(rule(onions, tomatoes, "value"))
    return tuple(times), tuple(values)


_OBJECT_NAMES = {"onion": ONION, "tomato": TOMATO, "dish": DISH}
_ORIENTATIONS = {tuple(int(v) for v in d): i for i, d in enumerate(DIRECTIONS)}


def _position(value: Any, where: str) -> tuple[int, int]:
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise ValueError(f"{where}: a position is [x, y]")
    return int(value[0]), int(value[1])


def _start_object(obj: Any, where: str) -> tuple[tuple[int, int] | None, int, int, int, int]:
    """``(position, code, onions, tomatoes, tick)`` of a reference object dict.

    Reads what the reference's ``from_dict`` reads: ``name``, ``position``, for a soup
    ``_ingredients`` and ``cooking_tick`` (default -1; ``_cooking_tick`` is ignored there too).
    """
    if not isinstance(obj, dict) or "name" not in obj:
        raise ValueError(f"{where}: an object is a dict with a 'name'")
    pos = _position(obj["position"], where) if "position" in obj else None
    name = obj["name"]
    if name in _OBJECT_NAMES:
        return pos, _OBJECT_NAMES[name], 0, 0, -1
    if name != "soup":
        raise ValueError(f"{where}: unknown object {name!r}")
    if "state" in obj:
        raise ValueError(f"{where}: the legacy soup 'state' form is not supported")
    ingredients = obj.get("_ingredients", [])
    if not isinstance(ingredients, (list, tuple)) or not all(
        isinstance(i, dict) and i.get("name") in ("onion", "tomato") for i in ingredients
    ):
        raise ValueError(f"{where}: soup '_ingredients' are onion / tomato objects")
    names = [i["name"] for i in ingredients]
    onions, tomatoes = names.count("onion"), names.count("tomato")
    if not 1 <= onions + tomatoes <= 3:
        raise ValueError(f"{where}: a soup holds 1-3 ingredients")
    tick = obj.get("cooking_tick", -1)
    if isinstance(tick, bool) or not isinstance(tick, int) or tick < -1:
        raise ValueError(f"{where}: 'cooking_tick' is an integer >= -1")
    return pos, SOUP_BASE + onions + 4 * tomatoes, onions, tomatoes, int(tick)


def _start_pot(
    obj: dict[str, Any], where: str, onions: int, tomatoes: int, tick: int, ct: int
) -> tuple[int, int, int]:
    """``(onions, tomatoes, tick)`` of a start soup in a pot whose recipe cooks ``ct`` ticks."""
    if tick > ct:
        raise ValueError(f"{where}: the soup has cooked past its cook time {ct}")
    explicit = obj.get("cook_time")
    if tick >= 0 and explicit is not None and explicit != ct:
        raise ValueError(
            f"{where}: a cooking soup with a 'cook_time' ({explicit}) other than its recipe's "
            f"({ct}) is not supported"
        )
    return onions, tomatoes, tick


def _start_state(
    state: Any, name: str, terrain: tuple[str, ...], times: tuple[int, ...], h: int
) -> dict[str, Any]:
    """``OvercookedLayout`` start fields (and orders) of a reference ``start_state`` dict."""
    where = f"layout {name}, start_state"
    if not isinstance(state, dict) or not isinstance(state.get("players"), (list, tuple)):
        raise ValueError(f"{where}: must be a dict with a 'players' list")
    players = state["players"]
    if len(players) != 2:
        raise ValueError(
            f"{where}: {len(players)} players; shieldkit's Overcooked has exactly 2 chefs"
        )
    if state.get("timestep", 0) != 0:
        raise ValueError(f"{where}: only timestep 0 is supported")

    def tile(pos: tuple[int, int]) -> str:
        x, y = pos
        if not (0 <= y < len(terrain) and 0 <= x < len(terrain[0])):
            raise ValueError(f"{where}: position {list(pos)} is off the grid")
        return terrain[y][x]

    positions, orientations, held = [], [], []
    for i, player in enumerate(players):
        pw = f"{where}, player {i}"
        if not isinstance(player, dict) or "position" not in player:
            raise ValueError(f"{pw}: a player is a dict with 'position' and 'orientation'")
        pos = _position(player["position"], pw)
        if tile(pos) != " ":
            raise ValueError(f"{pw}: position {list(pos)} is not floor")
        orient = player.get("orientation")
        key = tuple(orient) if isinstance(orient, (list, tuple)) else None
        if key not in _ORIENTATIONS:
            raise ValueError(f"{pw}: orientation must be one of [0,-1] [0,1] [1,0] [-1,0]")
        code = NOTHING
        if player.get("held_object") is not None:
            _, code, onions, tomatoes, tick = _start_object(player["held_object"], pw)
            if code >= SOUP_BASE and tick < times[onions + 4 * tomatoes]:
                raise ValueError(f"{pw}: a held soup must be cooked")
        positions.append(pos)
        orientations.append(_ORIENTATIONS[key])
        held.append(code)
    if positions[0] == positions[1]:
        raise ValueError(f"{where}: the two players share a cell")
    pot_cells = sorted(
        x * h + y for y, r in enumerate(terrain) for x, c in enumerate(r) if c == "P"
    )
    counter_cells = sorted(
        x * h + y for y, r in enumerate(terrain) for x, c in enumerate(r) if c == "X"
    )
    pots = {c: (0, 0, -1) for c in pot_cells}
    counters = dict.fromkeys(counter_cells, NOTHING)
    seen: set[tuple[int, int]] = set()
    objects = state.get("objects", [])
    if not isinstance(objects, (list, tuple)):
        raise ValueError(f"{where}: 'objects' must be a list")
    for k, obj in enumerate(objects):
        ow = f"{where}, object {k}"
        at, code, onions, tomatoes, tick = _start_object(obj, ow)
        if at is None:
            raise ValueError(f"{ow}: needs a 'position'")
        if at in seen:
            raise ValueError(f"{ow}: two objects at {list(at)}")
        seen.add(at)
        cell = at[0] * h + at[1]
        if tile(at) == "P" and code >= SOUP_BASE:
            pots[cell] = _start_pot(obj, ow, onions, tomatoes, tick, times[code - SOUP_BASE])
        elif tile(at) == "X" and (code < SOUP_BASE or tick >= times[code - SOUP_BASE]):
            counters[cell] = code
        else:
            raise ValueError(
                f"{ow}: only soups in pots and onions, tomatoes, dishes or cooked soups on "
                f"counters are supported, not this object at {list(at)}"
            )
    all_orders = _orders(state.get("all_orders"), f"{where}, all_orders")
    return {
        "start_positions": (positions[0], positions[1]),
        "start_orientations": (orientations[0], orientations[1]),
        "start_held": (held[0], held[1]),
        "start_pots": tuple(pots[c] for c in pot_cells),
        "start_counters": tuple(counters[c] for c in counter_cells),
        "orders": all_orders or RECIPES,
        "bonus_orders": _orders(state.get("bonus_orders"), f"{where}, bonus_orders"),
    }


def parse_layout(text: str, name: str) -> OvercookedLayout:
    """Parse the text of a reference ``.layout`` file; ``ValueError`` on any problem."""
    try:
        spec = _literal(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError) as exc:
        raise ValueError(f"layout {name}: not a Python dict literal ({exc})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"layout {name}: the file must hold a dict literal")
    unknown = sorted(set(map(str, spec)) - _ALLOWED_KEYS)
    if unknown:
        raise ValueError(
            f"layout {name}: unsupported keys {unknown}; supported: {sorted(_ALLOWED_KEYS)}"
        )
    grid_text = spec.get("grid")
    if not isinstance(grid_text, str):
        raise ValueError(f"layout {name}: 'grid' must be a string")
    rows = [row.strip() for row in grid_text.strip("\n").split("\n")]
    if not rows or not rows[0]:
        raise ValueError(f"layout {name}: empty grid")
    chefs = sorted({ch for row in rows for ch in row if ch.isdigit() and ch != "0"})
    if any(ch not in "12" for ch in chefs):
        raise ValueError(
            f"layout {name}: {len(chefs)} chefs (start digits {', '.join(chefs)}); more than "
            "two chefs is not supported (shieldkit's Overcooked has exactly 2)"
        )
    width = len(rows[0])
    check_grid(len(rows), width, f"layout {name}")
    for y, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(
                f"layout {name}: grid line {y + 1} has {len(row)} tiles, line 1 has {width}"
            )
        for x, ch in enumerate(row):
            if ch not in "XPOTDS 12":
                raise ValueError(
                    f"layout {name}: bad character {ch!r} at grid line {y + 1}, column {x + 1} "
                    "(allowed: X P O T D S, space, start digits 1 and 2)"
                )
            border = y in (0, len(rows) - 1) or x in (0, width - 1)
            if border and ch in " 12":
                raise ValueError(
                    f"layout {name}: the border must not be floor (grid line {y + 1}, "
                    f"column {x + 1})"
                )
    flat = "".join(rows)
    for digit in "12":
        if flat.count(digit) != 1:
            raise ValueError(
                f"layout {name}: start digit {digit} must appear exactly once, found "
                f"{flat.count(digit)} (shieldkit's Overcooked has exactly 2 chefs)"
            )
    for tile, what in (("P", "pot"), ("S", "serving window"), ("D", "dish dispenser")):
        if tile not in flat:
            raise ValueError(f"layout {name}: needs at least one {what} ({tile!r})")
    if "O" not in flat and "T" not in flat:
        raise ValueError(f"layout {name}: needs an onion ('O') or tomato ('T') dispenser")
    starts = []
    for digit in "12":
        y = next(i for i, row in enumerate(rows) if digit in row)
        starts.append((rows[y].index(digit), y))
    terrain = tuple(row.replace("1", " ").replace("2", " ") for row in rows)

    for key in ("num_items_for_soup", "max_num_ingredients"):
        if spec.get(key, 3) != 3:
            raise ValueError(f"layout {name}: only {key} = 3 is supported")
    listed = _orders(spec.get("start_all_orders"), f"layout {name}, start_all_orders")
    orders = listed or RECIPES
    bonus = _orders(spec.get("start_bonus_orders"), f"layout {name}, start_bonus_orders")
    times, values = _recipe_tables(spec, listed, name)

    defaults: dict[str, Any] = {}
    shaping = spec.get("rew_shaping_params")
    if shaping is not None:
        if not isinstance(shaping, dict):
            raise ValueError(f"layout {name}: rew_shaping_params must be a dict or None")
        for key, value in shaping.items():
            if key in _SHAPING_KEYS:
                defaults[_SHAPING_KEYS[key]] = _number(value, f"layout {name}, {key}")
            elif key in _ZERO_SHAPING_KEYS and value == 0:
                continue
            else:
                raise ValueError(f"layout {name}: unsupported reward shaping entry {key}={value}")
    if "order_bonus" in spec:
        defaults["order_bonus"] = _number(spec["order_bonus"], f"layout {name}, order_bonus")

    fields: dict[str, Any] = {
        "start_positions": (starts[0], starts[1]),
        "orders": orders,
        "bonus_orders": bonus,
    }
    if spec.get("start_state") is not None:
        fields.update(_start_state(spec["start_state"], name, terrain, times, len(rows)))
    if not set(fields["bonus_orders"]) <= set(fields["orders"]):
        raise ValueError(f"layout {name}: bonus orders must be a subset of the orders")
    if not all(o + t == 3 for o, t in fields["orders"]):
        defaults["auto_cook"] = False
    return OvercookedLayout(
        name=name,
        grid=tuple(rows),
        terrain=terrain,
        width=width,
        height=len(rows),
        recipe_times=times,
        recipe_values=values,
        config_defaults=defaults,
        **fields,
    )


def load_overcooked_layout(layout: str | Path) -> OvercookedLayout:
    """A built-in layout by name, or a reference ``.layout`` file by path."""
    key = str(layout)
    if key in BUILTIN_LAYOUTS:
        text = resources.files("shieldkit.envs").joinpath(f"layouts/{key}.layout").read_text()
        return parse_layout(text, key)
    if key in UNSUPPORTED_REFERENCE_LAYOUTS:
        raise ValueError(
            f"overcooked layout {key!r} is not supported: {UNSUPPORTED_REFERENCE_LAYOUTS[key]}"
        )
    path = Path(key)
    if path.is_file():
        return parse_layout(read_text(path, "layout", MAX_LAYOUT_BYTES), key)
    raise ValueError(
        f"unknown overcooked layout {key!r}: known layouts are {', '.join(BUILTIN_LAYOUTS)}, "
        "or the path of a reference .layout file"
    )
