"""Table shields: hand-written or exported allowed sets, one entry per gridworld state.

File format ``shieldkit.table/1`` (docs/design.md)::

    {"format": "shieldkit.table/1", "env": "gridworld", "layout": "isr" or a layout path,
     "agents": 2, "env_config": {"freeze_on_goal": true} (optional),
     "default": "all" | "none" | [[actions of agent 0], [actions of agent 1], ...],
     "states": [{"positions": [[r, c], ...], "allowed": [[actions of agent 0], ...]}, ...]}

``default`` gives the allowed sets of every state that is not listed. A listed state that is
not a state of the layout (a wall, off the grid, two agents on one cell, the wrong number of
agents) is bad input: :class:`~shieldkit.errors.ShieldFileError` naming the state's index.
``env_config`` holds gridworld settings (``GridworldConfig`` fields) the table was made for,
over ``DEFAULT_ENV_CONFIG``; the wrapper and the verifier read it as they read a learned
shield's. A relative layout path is relative to the table file's folder.

A :class:`TableShield` implements the ``Shield`` protocol: it decodes the positions from each
observation (``decode_positions``), looks them up, and answers F_i(s, a_i) = 1.0 for allowed
and 0.0 for blocked actions (so every decision is 0.5 away from the threshold t = 0.5).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.envs.gridworld import (
    BUILTIN_LAYOUTS,
    NUM_ACTIONS,
    GridworldConfig,
    Layout,
    decode_positions,
    enumerate_states,
    load_layout,
    obs_dim,
)
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.fileio import atomic_write_text
from shieldkit.shield_meta import TABLE_FORMAT, ShieldMeta
from shieldkit.untrusted import MAX_TABLE_BYTES, MAX_TABLE_STATES, read_json

AllowedFn = Callable[[np.ndarray], Any]
"""``positions int [K, 2] -> allowed``: a bool ``[K, A]`` mask or K lists of actions."""

DEFAULT_ENV_CONFIG: dict[str, Any] = {"freeze_on_goal": GridworldConfig.freeze_on_goal}
"""What a table without ``env_config`` was made for: the setting that decides which joint
actions are unsafe, at its default (rewards and limits do not change a table's sets)."""

_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(GridworldConfig))


def table_env_config(given: Mapping[str, Any] | None, where: str = "env_config") -> dict[str, Any]:
    """``DEFAULT_ENV_CONFIG`` with the settings ``given`` (``GridworldConfig`` field names,
    JSON values of the field's type); ShieldFileError naming a bad one."""
    if given is None:
        return dict(DEFAULT_ENV_CONFIG)
    if not isinstance(given, Mapping):
        raise ShieldFileError(f"{where}: must be an object of gridworld settings")
    defaults = GridworldConfig()
    for key, value in given.items():
        if key not in _CONFIG_FIELDS:
            raise ShieldFileError(
                f"{where}: unknown gridworld setting {key!r} (known: {', '.join(_CONFIG_FIELDS)})"
            )
        default = getattr(defaults, key)
        # int for a float field is fine (JSON writes 100.0 as 100 in some writers).
        kinds: tuple[type, ...] = (int, float) if isinstance(default, float) else (type(default),)
        if not isinstance(value, kinds) or isinstance(value, bool) != isinstance(default, bool):
            raise ShieldFileError(
                f"{where}.{key}: must be {type(default).__name__}, not {json.dumps(value)}"
            )
    return {**DEFAULT_ENV_CONFIG, **given}


def _cell_keys(layout: Layout, positions: np.ndarray) -> np.ndarray:
    """One int64 key per state: the agents' flat cells as digits in base H*W. ``[N, K, 2] -> [N]``."""
    cells = positions[..., 0].astype(np.int64) * layout.width + positions[..., 1]
    base = layout.height * layout.width
    weights = base ** np.arange(positions.shape[-2], dtype=np.int64)
    return (cells * weights).sum(axis=-1)


def _mask_from_lists(lists: Any, agents: int, where: str) -> np.ndarray:
    """K lists of action indices -> bool ``[K, A]``; ShieldFileError naming ``where``."""
    if not isinstance(lists, list) or len(lists) != agents:
        raise ShieldFileError(f"{where}: expected {agents} lists of actions, one per agent")
    mask = np.zeros((agents, NUM_ACTIONS), dtype=bool)
    for i, acts in enumerate(lists):
        if not isinstance(acts, list):
            raise ShieldFileError(f"{where}: agent {i}'s actions are not a list")
        for a in acts:
            if not isinstance(a, int) or isinstance(a, bool) or not 0 <= a < NUM_ACTIONS:
                raise ShieldFileError(
                    f"{where}: agent {i} has action {a!r}; actions are 0..{NUM_ACTIONS - 1}"
                )
            mask[i, a] = True
    return mask


def _coerce_mask(value: Any, agents: int, where: str) -> np.ndarray:
    """A bool ``[K, A]`` mask from a mask or K lists of actions (what ``AllowedFn`` returns)."""
    if isinstance(value, np.ndarray) and value.dtype == np.bool_:
        if value.shape != (agents, NUM_ACTIONS):
            raise ShieldkitError(
                f"{where}: mask of shape {value.shape}, expected {(agents, NUM_ACTIONS)}"
            )
        return value.copy()
    return _mask_from_lists([list(map(int, acts)) for acts in value], agents, where)


def check_state(layout: Layout, positions: Any, agents: int, where: str) -> np.ndarray:
    """Validate one state; returns int ``[K, 2]``. ShieldFileError says what is wrong with it."""
    if (
        not isinstance(positions, list | tuple | np.ndarray)
        or len(positions) != agents
        or not all(
            isinstance(p, list | tuple | np.ndarray)
            and len(p) == 2
            and all(isinstance(x, int | np.integer) and not isinstance(x, bool) for x in p)
            for p in positions
        )
    ):
        raise ShieldFileError(f"{where}: positions must be {agents} [row, col] pairs of integers")
    # Bounded before numpy sees them: 10**20 does not fit an int64.
    for i, (r, c) in enumerate(positions):
        if not (0 <= r < layout.height and 0 <= c < layout.width):
            raise ShieldFileError(
                f"{where}: agent {i} at ({r}, {c}) is off the {layout.height}x{layout.width} grid"
            )
    pos = np.asarray(positions, dtype=np.int64).reshape(agents, 2)
    for i, (r, c) in enumerate(pos):
        if layout.walls[r, c]:
            raise ShieldFileError(f"{where}: agent {i} at ({r}, {c}) is on a wall")
    cells = {(int(r), int(c)) for r, c in pos}
    if len(cells) != agents:
        raise ShieldFileError(f"{where}: two agents on one cell {pos.tolist()}")
    return pos


class TableShield:
    """A shield given by a table of allowed sets (the ``Shield`` protocol; gridworld only).

    ``states`` int ``[M, K, 2]`` listed states with ``masks`` bool ``[M, K, A]``; every other
    state gets ``default`` bool ``[K, A]``.
    """

    def __init__(
        self,
        layout: Layout,
        agents: int,
        states: np.ndarray,
        masks: np.ndarray,
        default: np.ndarray,
        layout_ref: str | None = None,
        threshold: float = 0.5,
        env_config: Mapping[str, Any] | None = None,
    ) -> None:
        self.layout = layout
        self.agents = agents
        states = np.asarray(states, dtype=np.int64).reshape(-1, agents, 2)
        masks = np.asarray(masks, dtype=bool).reshape(-1, agents, NUM_ACTIONS)
        keys = _cell_keys(layout, states)
        order = np.argsort(keys, kind="stable")
        self._keys = keys[order]
        self._masks = masks[order]
        self.states = states[order]
        """Listed states, int ``[M, K, 2]`` (sorted by key)."""
        self.default = np.asarray(default, dtype=bool).reshape(agents, NUM_ACTIONS)
        """Allowed sets of unlisted states, bool ``[K, A]``."""
        dim = obs_dim(layout, agents)
        self._meta = ShieldMeta(
            env_id="gridworld",
            layout=layout_ref if layout_ref is not None else layout.name,
            layout_text=layout.text,
            agents=agents,
            num_actions=NUM_ACTIONS,
            obs_dim=dim,
            state_dim=dim,
            threshold=threshold,
            env_config=table_env_config(env_config),
            architecture={"kind": "table", "listed_states": len(self._keys)},
            format=TABLE_FORMAT,
        )

    @property
    def meta(self) -> ShieldMeta:
        """Environment description (``format`` is ``shieldkit.table/1``)."""
        return self._meta

    def allowed_for_positions(self, positions: np.ndarray) -> np.ndarray:
        """H_i(s) for states given by positions: int ``[N, K, 2] -> bool [N, K, A]``."""
        keys = _cell_keys(self.layout, np.asarray(positions, dtype=np.int64))
        out = np.broadcast_to(self.default, (len(keys), self.agents, NUM_ACTIONS)).copy()
        if len(self._keys):
            idx = np.searchsorted(self._keys, keys)
            idx_c = np.minimum(idx, len(self._keys) - 1)
            hit = self._keys[idx_c] == keys
            out[hit] = self._masks[idx_c[hit]]
        return out

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """The Shield protocol: ``obs`` ``[B, K, obs_dim]`` -> bool ``[B, K, A]``."""
        obs = np.asarray(obs)
        expected = (self.agents, self._meta.obs_dim)
        if obs.ndim != 3 or obs.shape[1:] != expected:
            raise ShieldkitError(
                f"table shield expects observations of shape [B, {expected[0]}, {expected[1]}], "
                f"got {list(obs.shape)}"
            )
        try:
            positions = decode_positions(self.layout, obs[:, 0, :])
        except ValueError as exc:
            raise ShieldkitError(f"table shield: {exc}") from None
        return self.allowed_for_positions(positions)

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """The Shield protocol: F_i(s, a_i) = 1.0 if allowed else 0.0, float32 ``[B, K, A]``."""
        return self.allowed(obs).astype(np.float32)

    def to_json(self) -> dict[str, Any]:
        """The table file form (``default`` as explicit lists, every listed state)."""

        def lists(mask: np.ndarray) -> list[list[int]]:
            return [np.flatnonzero(m).tolist() for m in mask]

        return {
            "format": TABLE_FORMAT,
            "env": "gridworld",
            "layout": self._meta.layout,
            "agents": self.agents,
            "env_config": dict(self._meta.env_config),
            "default": lists(self.default),
            "states": [
                {"positions": s.tolist(), "allowed": lists(m)}
                for s, m in zip(self.states, self._masks)
            ],
        }

    def save(self, path: str | Path) -> Path:
        """Write the table file atomically; returns the path."""
        return atomic_write_text(path, json.dumps(self.to_json()) + "\n")

    @classmethod
    def from_function(
        cls,
        layout: Layout | str,
        agents: int,
        fn: AllowedFn,
        states: np.ndarray | None = None,
        default: str | np.ndarray = "none",
        env_config: Mapping[str, Any] | None = None,
    ) -> TableShield:
        """A table listing ``fn(positions)`` for every state (or for ``states`` int ``[M, K, 2]``).

        ``fn`` returns a bool ``[K, A]`` mask or K lists of actions; unlisted states get
        ``default`` (``"all"``, ``"none"`` or a bool ``[K, A]`` mask). ``env_config``: the
        gridworld settings the sets are for (None: ``DEFAULT_ENV_CONFIG``).
        """
        lay = load_layout(layout) if isinstance(layout, str) else layout
        listed = enumerate_states(lay, agents) if states is None else np.asarray(states)
        masks = np.zeros((len(listed), agents, NUM_ACTIONS), dtype=bool)
        for i, s in enumerate(listed):
            masks[i] = _coerce_mask(fn(s), agents, f"allowed sets of state {i}")
        return cls(
            lay,
            agents,
            listed,
            masks,
            _default_mask(default, agents, "default"),
            env_config=env_config,
        )


def _default_mask(default: Any, agents: int, where: str) -> np.ndarray:
    """``"all"``, ``"none"``, a bool mask or K lists of actions -> bool ``[K, A]``."""
    if isinstance(default, str):
        if default == "all":
            return np.ones((agents, NUM_ACTIONS), dtype=bool)
        if default == "none":
            return np.zeros((agents, NUM_ACTIONS), dtype=bool)
        raise ShieldFileError(f'{where}: must be "all", "none" or one list of actions per agent')
    if isinstance(default, np.ndarray):
        return _coerce_mask(default, agents, where)
    return _mask_from_lists(default, agents, where)


def _layout_path(layout_ref: str, folder: Path | None) -> str:
    """A layout file path relative to ``folder`` (the table file's), names and absolute paths
    as given: a table reads the same map from any working directory."""
    if folder is None or layout_ref in BUILTIN_LAYOUTS or Path(layout_ref).is_absolute():
        return layout_ref
    return str(folder / layout_ref)


def table_shield_from_dict(
    raw: Mapping[str, Any], source: str = "table shield", folder: str | Path | None = None
) -> TableShield:
    """Validate a parsed table file and build the shield (ShieldFileError with one clear line).

    ``folder``: where a relative layout path is resolved (the table file's folder; None:
    the working directory)."""
    if not isinstance(raw, Mapping):
        raise ShieldFileError(f"{source}: a table shield must be a JSON object")
    if raw.get("format") != TABLE_FORMAT:
        raise ShieldFileError(f"{source}: format {raw.get('format')!r}, expected {TABLE_FORMAT!r}")
    missing = [k for k in ("env", "layout", "agents", "default", "states") if k not in raw]
    if missing:
        raise ShieldFileError(f"{source}: missing field {missing[0]!r}")
    if raw["env"] != "gridworld":
        raise ShieldFileError(
            f"{source}: table shields are for env 'gridworld', not {raw['env']!r}"
        )
    layout_ref = raw["layout"]
    if not isinstance(layout_ref, str):
        raise ShieldFileError(f"{source}: layout must be a layout name or a path")
    resolved = _layout_path(layout_ref, None if folder is None else Path(folder))
    if resolved != layout_ref and not Path(resolved).is_file():
        raise ShieldFileError(
            f"{source}: unknown gridworld layout {layout_ref!r} (no file {resolved}): known "
            f"layouts are {', '.join(BUILTIN_LAYOUTS)}, or give the path of a layout file, "
            "relative to the table's folder"
        )
    try:
        layout = load_layout(resolved)
    except ValueError as exc:
        raise ShieldFileError(f"{source}: {exc}") from None
    agents = raw["agents"]
    if (
        not isinstance(agents, int)
        or isinstance(agents, bool)
        or not 1 <= agents <= layout.max_agents
    ):
        raise ShieldFileError(
            f"{source}: agents must be an integer from 1 to {layout.max_agents} for layout "
            f"{layout.name}, got {agents!r}"
        )
    if "env_config" in raw and not isinstance(raw["env_config"], Mapping):
        raise ShieldFileError(f"{source}: env_config: must be an object of gridworld settings")
    env_config = table_env_config(raw.get("env_config"), f"{source}: env_config")
    default = _default_mask(raw["default"], agents, f"{source}: default")
    entries = raw["states"]
    if not isinstance(entries, list):
        raise ShieldFileError(f"{source}: states must be a list")
    if len(entries) > MAX_TABLE_STATES:
        raise ShieldFileError(
            f"{source}: lists {len(entries):,} states; a table shield may list at most "
            f"{MAX_TABLE_STATES:,}"
        )
    states = np.zeros((len(entries), agents, 2), dtype=np.int64)
    masks = np.zeros((len(entries), agents, NUM_ACTIONS), dtype=bool)
    for n, entry in enumerate(entries):
        where = f"{source}: state {n}"
        if not isinstance(entry, Mapping) or "positions" not in entry or "allowed" not in entry:
            raise ShieldFileError(f'{where}: needs "positions" and "allowed"')
        states[n] = check_state(layout, entry["positions"], agents, where)
        masks[n] = _mask_from_lists(entry["allowed"], agents, where)
    seen: dict[int, int] = {}
    for n, key in enumerate(_cell_keys(layout, states).tolist()):
        if key in seen:
            raise ShieldFileError(
                f"{source}: state {n}: positions {states[n].tolist()} already listed as state "
                f"{seen[key]}"
            )
        seen[key] = n
    return TableShield(
        layout, agents, states, masks, default, layout_ref=layout_ref, env_config=env_config
    )


def load_table_shield(path: str | Path) -> TableShield:
    """Read a table shield file (format ``shieldkit.table/1``); ShieldFileError on bad input."""
    p = Path(path)
    raw = read_json(p, "table shield", max_bytes=MAX_TABLE_BYTES)
    return table_shield_from_dict(raw, str(p), p.parent)


def stay_only(layout: Layout | str, agents: int) -> TableShield:
    """The table shield that lets every agent only stay (action 0), in every state."""
    lay = load_layout(layout) if isinstance(layout, str) else layout
    default = np.zeros((agents, NUM_ACTIONS), dtype=bool)
    default[:, 0] = True
    return TableShield(
        lay, agents, np.zeros((0, agents, 2)), np.zeros((0, agents, NUM_ACTIONS)), default
    )
