"""Overcooked layouts: the reference ``.layout`` file format, parsed safely.

A ``.layout`` file is a Python dict literal (read with ``ast.literal_eval``, never executed)
with a ``"grid"`` string and optional ``"start_all_orders"``, ``"start_bonus_orders"``,
``"rew_shaping_params"``, ``"cook_time"``, ``"delivery_reward"``, ``"order_bonus"`` and
``"num_items_for_soup"`` (only 3). Grid tiles: ``X`` counter, ``P`` pot, ``O`` onion dispenser,
``T`` tomato dispenser, ``D`` dish dispenser, ``S`` serving window, space floor, digits ``1`` and
``2`` the start cells of player 0 and player 1 (floor). Coordinates are reference ``(x, y)``:
x the column, y the row, from the top-left.

Internally a cell is the flat index ``c = x * H + y``, which is also the cell's position in the
flattened ``(W, H, 26)`` lossless encoding (offset ``c * 26``).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

BUILTIN_LAYOUTS = ("cramped_room", "coordination_ring")
"""Layouts shipped in ``shieldkit/envs/layouts/<name>.layout``."""

TILE_CODES = {" ": 0, "X": 1, "P": 2, "O": 3, "T": 4, "D": 5, "S": 6}
"""Terrain code of each tile character (0 is floor)."""
FLOOR, COUNTER, POT, ONION_DISPENSER, TOMATO_DISPENSER, DISH_DISPENSER, SERVING = range(7)

DIRECTIONS = np.array([[0, -1], [0, 1], [1, 0], [-1, 0]], dtype=np.int64)
"""``(dx, dy)`` of orientations / move actions 0 north, 1 south, 2 east, 3 west: ``[4, 2]``."""

_ALLOWED_KEYS = {
    "grid",
    "start_all_orders",
    "start_bonus_orders",
    "rew_shaping_params",
    "cook_time",
    "delivery_reward",
    "order_bonus",
    "num_items_for_soup",
}
_SHAPING_KEYS = {
    "PLACEMENT_IN_POT_REW": "placement_in_pot_reward",
    "DISH_PICKUP_REWARD": "dish_pickup_reward",
    "SOUP_PICKUP_REWARD": "soup_pickup_reward",
}
_ZERO_SHAPING_KEYS = ("DISH_DISP_DISTANCE_REW", "POT_DISTANCE_REW", "SOUP_DISTANCE_REW")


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
    """Start cell ``(x, y)`` of player 0 (digit 1) and player 1 (digit 2)."""
    orders: tuple[tuple[int, int], ...]
    """Soups that pay on delivery as ``(onions, tomatoes)``; every recipe when the file lists
    none (the reference's rule)."""
    bonus_orders: tuple[tuple[int, int], ...]
    """Orders that pay ``order_bonus`` times the delivery reward."""
    config_defaults: dict[str, Any] = field(compare=False, repr=False)
    """``OvercookedConfig`` values the file sets (cook time, rewards); explicit overrides win."""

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


def _recipe(order: Any, where: str) -> tuple[int, int]:
    """``(onions, tomatoes)`` of one order dict ``{"ingredients": [...]}``."""
    if not isinstance(order, dict) or not isinstance(order.get("ingredients"), (list, tuple)):
        raise ValueError(f"{where}: an order must be a dict with an 'ingredients' list")
    ing = list(order["ingredients"])
    bad = [i for i in ing if i not in ("onion", "tomato")]
    if bad or not 1 <= len(ing) <= 3:
        raise ValueError(f"{where}: an order needs 1-3 ingredients among 'onion', 'tomato'")
    return ing.count("onion"), ing.count("tomato")


def parse_layout(text: str, name: str) -> OvercookedLayout:
    """Parse the text of a reference ``.layout`` file; ``ValueError`` on any problem."""
    try:
        spec = ast.literal_eval(text)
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
    width = len(rows[0])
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
                f"layout {name}: start digit {digit} must appear exactly once (two chefs), "
                f"found {flat.count(digit)}"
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

    orders = tuple(
        _recipe(o, f"layout {name}, start_all_orders") for o in spec.get("start_all_orders") or []
    )
    if not orders:
        orders = tuple((o, t) for o in range(4) for t in range(4) if 1 <= o + t <= 3)
    bonus = tuple(
        _recipe(o, f"layout {name}, start_bonus_orders")
        for o in spec.get("start_bonus_orders") or []
    )
    if not set(bonus) <= set(orders):
        raise ValueError(f"layout {name}: bonus orders must be a subset of start_all_orders")
    if spec.get("num_items_for_soup", 3) != 3:
        raise ValueError(f"layout {name}: only num_items_for_soup = 3 is supported")

    defaults: dict[str, Any] = {}
    shaping = spec.get("rew_shaping_params")
    if shaping is not None:
        if not isinstance(shaping, dict):
            raise ValueError(f"layout {name}: rew_shaping_params must be a dict or None")
        for key, value in shaping.items():
            if key in _SHAPING_KEYS:
                defaults[_SHAPING_KEYS[key]] = float(value)
            elif key in _ZERO_SHAPING_KEYS and value == 0:
                continue
            else:
                raise ValueError(f"layout {name}: unsupported reward shaping entry {key}={value}")
    for key, cfg in (
        ("cook_time", "cook_time"),
        ("delivery_reward", "delivery_reward"),
        ("order_bonus", "order_bonus"),
    ):
        if key in spec:
            defaults[cfg] = spec[key]
    return OvercookedLayout(
        name=name,
        grid=tuple(rows),
        terrain=terrain,
        width=width,
        height=len(rows),
        start_positions=(starts[0], starts[1]),
        orders=orders,
        bonus_orders=bonus,
        config_defaults=defaults,
    )


def load_overcooked_layout(layout: str | Path) -> OvercookedLayout:
    """A built-in layout by name, or a reference ``.layout`` file by path."""
    key = str(layout)
    if key in BUILTIN_LAYOUTS:
        text = resources.files("shieldkit.envs").joinpath(f"layouts/{key}.layout").read_text()
        return parse_layout(text, key)
    path = Path(key)
    if path.is_file():
        return parse_layout(path.read_text(), key)
    raise ValueError(
        f"unknown overcooked layout {key!r}: known layouts are {', '.join(BUILTIN_LAYOUTS)}, "
        "or the path of a reference .layout file"
    )
