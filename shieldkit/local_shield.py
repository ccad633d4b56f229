"""Local-view shields: one allowed-set function g of the safety view, shared by every agent.

H_i = g(view_i), where view_i is agent i's safety view (``shieldkit.envs.local_view``): the 12
cells within Manhattan distance 2 of it and its own frozen flag. g never sees K, an absolute
id or the map beyond the window, so one shield serves any number of agents on any map, and
``verify.compositional`` decides (1) and (2) for every K at once. Two kinds:

- ``LearnedLocalShield``: one MLP over ``view_features`` -> 5 logits -> F_i by the paper's
  normalization (``shieldkit.shield.normalized_safety``: POSACT / max POSACT, so F_i = 1 at
  the argmax and H_i is never empty), H_i = {a : F_i > t}. File: safetensors weights plus
  JSON metadata under ``__metadata__["shieldkit.local-shield"]`` (format
  ``shieldkit.local-shield/1``, the view, hidden sizes, threshold, optional layout, optional
  exception table, optional ``"free_moves": true``: every free move of a view,
  ``local_view.free_moves``, is added to its set).
- ``LocalTableShield``: hand-written rules, JSON format ``shieldkit.local-table/1``::

      {"format": "shieldkit.local-table/1", "view": {"features": ["frozen"]},
       "default": "all" | "none" | [actions],
       "rules": [{"pattern": ["  ?  ", " ??? ", "??@??", " ?A? ", "  ?  "],
                  "allowed": [0, 1, 3, 4], "note": "..."}, ...],
       "layout": optional layout name or path, "env_config": {"freeze_on_goal": true},
       "exceptions": optional {"codes": [view codes], "allowed": [[actions], ...]}}

  H(view) = default minus, for every rule whose pattern matches the view, the actions that
  rule does not allow (``local_view.parse_picture`` gives the pattern characters); a view
  the exception table lists gets its set instead (``shieldkit repair`` writes one, as it does
  in a learned local shield's metadata).

Both implement ``allowed_for_views(codes) -> bool [N, A]`` (what the compositional check and a
fleet environment call) and the ``Shield`` protocol's ``allowed`` / ``safety`` on gridworld
observations of ANY K: positions decoded from the one-hot observation, frozen flags from the
layout's goals and ``freeze_on_goal``, ids = agent indices. ``bind(layout, K)`` presents the
shield as a K-agent ``Shield`` (``BoundLocalShield``), which the exhaustive verifier and the
PettingZoo wrapper take as any other shield; on the fleet env ``bind_env`` gives a
``FleetBoundLocalShield`` and ``fleet_allowed(env, shield)`` every agent's H_i in one pass.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    Layout,
    check_agents,
    decode_positions,
    load_layout,
    obs_dim,
)
from shieldkit.envs.local_view import (
    ViewSpec,
    decode,
    feature_dim,
    frozen_flags,
    matches,
    parse_picture,
    view_features,
    views,
)
from shieldkit.envs.local_view import free_moves as view_free_moves
from shieldkit.errors import NonFiniteError, ShieldFileError, ShieldkitError
from shieldkit.fileio import atomic_write_bytes, atomic_write_text
from shieldkit.shield_meta import ANY_AGENTS, ShieldMeta

if TYPE_CHECKING:
    import torch

    from shieldkit.envs.fleet import FleetVecEnv

LOCAL_SHIELD_FORMAT = "shieldkit.local-shield/1"
"""Format of learned local shield files (safetensors + metadata)."""
LOCAL_TABLE_FORMAT = "shieldkit.local-table/1"
"""Format of local table files (JSON)."""
METADATA_KEY = "shieldkit.local-shield"
"""The safetensors ``__metadata__`` key that marks a learned local shield."""

ALL_MASK = (1 << NUM_ACTIONS) - 1


def exception_lookup(table: dict[int, int], codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which of the view codes int64 ``[N]`` an exception table overrides (bool ``[N]``) and
    their masks (int64 ``[hits]``), by one sorted search."""
    codes = np.asarray(codes, dtype=np.int64)
    if not table or not len(codes):
        return np.zeros(len(codes), dtype=bool), np.zeros(0, dtype=np.int64)
    keys = np.fromiter(table, dtype=np.int64, count=len(table))
    vals = np.array([table[int(k)] for k in keys], dtype=np.int64)
    order = np.argsort(keys)
    keys, vals = keys[order], vals[order]
    at = np.minimum(np.searchsorted(keys, codes), len(keys) - 1)
    hit = keys[at] == codes
    return hit, vals[at[hit]]


def _layout_of(ref: str | None, text: str | None, source: str) -> Layout | None:
    """The recorded layout (its grid text first), or None when the file records none."""
    if ref is None and text is None:
        return None
    try:
        return Layout.parse(text, ref or "<recorded>") if text else load_layout(ref or "")
    except ValueError as exc:
        raise ShieldFileError(f"{source}: {exc}") from None


class LocalShield:
    """What both kinds of local shield share: the view, the threshold, the optional layout.

    Subclasses implement ``safety_for_views``; everything else is derived from it.
    """

    kind = "local"
    format = LOCAL_SHIELD_FORMAT

    def __init__(
        self,
        spec: ViewSpec,
        threshold: float = 0.5,
        layout: Layout | None = None,
        freeze_on_goal: bool = True,
        layout_ref: str | None = None,
    ) -> None:
        self.spec = spec
        self.threshold = float(threshold)
        self.layout = layout
        """The map that ``allowed(obs)`` decodes observations on (None: bind one first)."""
        self.layout_ref = (
            layout_ref if layout_ref is not None else (layout.name if layout else None)
        )
        self.freeze_on_goal = bool(freeze_on_goal)
        self.exceptions: dict[int, int] = {}
        """The exception table: view code -> 5-bit mask of the actions allowed there, which
        replaces g's set in that view (what ``shieldkit repair`` of a local shield writes)."""

    # -- the view interface ----------------------------------------------------------------
    def safety_for_views(self, codes: np.ndarray) -> np.ndarray:
        """F(view, a) of view codes: int64 ``[N]`` -> float32 ``[N, A]``."""
        raise NotImplementedError

    def allowed_for_views(self, codes: np.ndarray) -> np.ndarray:
        """H(view) of view codes: int64 ``[N]`` -> bool ``[N, A]`` (F > t)."""
        return np.asarray(self.safety_for_views(codes) > self.threshold)

    def masks_for_views(self, codes: np.ndarray) -> np.ndarray:
        """H(view) as 5-bit masks (bit a = action a allowed): int64 ``[N]`` -> uint8 ``[N]``."""
        allowed = self.allowed_for_views(codes)
        weights = (1 << np.arange(NUM_ACTIONS)).astype(np.uint8)
        return np.asarray((allowed * weights).sum(axis=1).astype(np.uint8))

    def architecture(self) -> dict[str, Any]:
        """What certificates and metadata record about the function g."""
        return {"kind": self.kind, "view": self.spec.to_json()}

    def save(self, path: str | Path) -> Path:
        """Write the shield's file atomically; returns the path."""
        raise NotImplementedError

    # -- gridworld observations ------------------------------------------------------------
    def view_codes(
        self, layout: Layout, positions: np.ndarray, freeze_on_goal: bool | None = None
    ) -> np.ndarray:
        """Every agent's view on ``layout``: positions int ``[B, K, 2]`` -> int64 ``[B, K]``
        for any K (frozen = on its own goal under freeze_on_goal, agents without a goal digit
        never; ids = agent indices)."""
        positions = np.asarray(positions, dtype=np.int64)
        k = positions.shape[1]
        freeze = self.freeze_on_goal if freeze_on_goal is None else freeze_on_goal
        # Agents beyond the layout's goal digits have no goal: they are never frozen.
        goals = np.full((k, 2), -1, dtype=np.int64)
        known = min(k, len(layout.goals))
        goals[:known] = np.asarray(layout.goals[:known], dtype=np.int64).reshape(known, 2)
        frozen = frozen_flags(goals, positions, freeze)
        return views(layout.walls, positions, frozen, None, self.spec)

    def safety_on(
        self, layout: Layout, obs: np.ndarray, freeze_on_goal: bool | None = None
    ) -> np.ndarray:
        """F_i of gridworld observations ``[B, K, K*(H+W)]`` of any K -> float32 ``[B, K, A]``.

        The shield is evaluated once per distinct view of the batch."""
        obs = np.asarray(obs)
        block = layout.height + layout.width
        if obs.ndim != 3 or obs.shape[2] % block or obs.shape[2] // block != obs.shape[1]:
            raise ShieldkitError(
                f"local shield expects gridworld observations [B, K, K*(H+W)] with H + W = "
                f"{block} for layout {layout.name}, got {list(obs.shape)}"
            )
        try:
            positions = decode_positions(layout, obs[:, 0, :])
            codes = self.view_codes(layout, positions, freeze_on_goal)
        except ValueError as exc:
            raise ShieldkitError(f"local shield: {exc}") from None
        uniq, inverse = np.unique(codes.ravel(), return_inverse=True)
        out = np.asarray(self.safety_for_views(uniq), dtype=np.float32)[inverse]
        return out.reshape(*codes.shape, NUM_ACTIONS)

    def _own_layout(self) -> Layout:
        if self.layout is None:
            raise ShieldkitError(
                "this local shield records no layout: bind it to one (bind(layout, K)) or "
                "verify it with --layout"
            )
        return self.layout

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """The Shield protocol on the recorded layout, for any K: float32 ``[B, K, A]``."""
        return self.safety_on(self._own_layout(), obs)

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """The Shield protocol on the recorded layout, for any K: bool ``[B, K, A]``."""
        return np.asarray(self.safety(obs) > self.threshold)

    @property
    def meta(self) -> ShieldMeta:
        """The recorded environment; ``agents`` is ``ANY_AGENTS`` (any K, shown as "any") and
        ``obs_dim`` 0 (it follows K): ``bind(layout, K)`` gives a K-agent meta."""
        lay = self.layout
        return ShieldMeta(
            env_id="gridworld",
            layout=self.layout_ref,
            layout_text=None if lay is None else lay.text,
            agents=ANY_AGENTS,
            num_actions=NUM_ACTIONS,
            obs_dim=0,
            state_dim=0,
            threshold=self.threshold,
            env_config={"freeze_on_goal": self.freeze_on_goal},
            architecture=self.architecture(),
            format=self.format,
        )

    def bind(
        self, layout: Layout | None = None, agents: int = 2, freeze_on_goal: bool | None = None
    ) -> BoundLocalShield:
        """This shield as a K-agent ``Shield`` on ``layout`` (default: the recorded one)."""
        lay = layout if layout is not None else self._own_layout()
        try:
            check_agents(lay, agents)
        except ValueError as exc:
            raise ShieldkitError(str(exc)) from None
        freeze = self.freeze_on_goal if freeze_on_goal is None else freeze_on_goal
        return BoundLocalShield(self, lay, agents, freeze)

    def bind_env(self, env: Any) -> BoundLocalShield | FleetBoundLocalShield:
        """This shield as a ``Shield`` for a shieldkit env: a gridworld (its layout, K and
        freeze_on_goal) or a fleet (``FleetBoundLocalShield``), given as the batched env or its
        PettingZoo view; ShieldFileError for any other environment."""
        vec = getattr(env, "vec_env", env)
        env_id = getattr(vec, "env_id", None)
        if env_id == "fleet":
            return FleetBoundLocalShield(self, vec)
        layout = getattr(vec, "layout", None)
        if env_id != "gridworld" or not isinstance(layout, Layout):
            raise ShieldFileError(
                "a local-view shield reads gridworld maps: it needs a shieldkit gridworld or "
                "fleet env"
            )
        freeze = bool(getattr(vec.config, "freeze_on_goal", True))
        return self.bind(layout, int(vec.num_agents), freeze)


def fleet_allowed(env: FleetVecEnv, shield: LocalShield) -> np.ndarray:
    """H_i of every agent of a fleet env now: bool ``[B, K, A]``. One O(B * K) pass computes
    the view codes (``env.local_codes``), and ``allowed_for_views`` runs once, on the
    distinct views."""
    return _per_view(env, shield.spec, shield.allowed_for_views)


def fleet_safety(env: FleetVecEnv, shield: LocalShield) -> np.ndarray:
    """F_i of every agent of a fleet env now: float32 ``[B, K, A]`` (as ``fleet_allowed``)."""
    return _per_view(env, shield.spec, shield.safety_for_views).astype(np.float32)


def _per_view(env: FleetVecEnv, spec: ViewSpec, fn: Any) -> np.ndarray:
    """``fn`` of every agent's view code ``[B, K]`` -> ``[B, K, A]``, evaluated per distinct
    view."""
    codes = env.local_codes(spec)
    uniq, inverse = np.unique(codes.ravel(), return_inverse=True)
    out = np.asarray(fn(uniq))[inverse.ravel()]
    return out.reshape(*codes.shape, NUM_ACTIONS)


class _BoundShield:
    """What both adapters share: the local shield, the K-agent meta, H = F > t."""

    def __init__(self, local: LocalShield, meta: ShieldMeta) -> None:
        self.local = local
        self._meta = meta

    @property
    def meta(self) -> ShieldMeta:
        """K agents of the bound environment, the local shield's format and architecture."""
        return self._meta

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i -> float32 ``[B, K, A]``."""
        raise NotImplementedError

    def allowed(self, obs: np.ndarray) -> np.ndarray:
        """H_i of ``[B, K, obs_dim]`` observations -> bool ``[B, K, A]``."""
        return np.asarray(self.safety(obs) > self.local.threshold)

    def parameters(self) -> Any:
        """The learned network's parameters (so certificates record its dtype); none for a table."""
        params = getattr(self.local, "parameters", None)
        return params() if callable(params) else iter(())


class BoundLocalShield(_BoundShield):
    """A local shield presented as a K-agent ``Shield`` on one layout (the adapter the
    exhaustive verifier, certificates and ``ShieldedParallelEnv`` use)."""

    def __init__(self, local: LocalShield, layout: Layout, agents: int, freeze: bool) -> None:
        self.layout = layout
        self.agents = agents
        self.freeze_on_goal = freeze
        dim = obs_dim(layout, agents)
        meta = ShieldMeta(
            env_id="gridworld",
            layout=layout.name,
            layout_text=layout.text,
            agents=agents,
            num_actions=NUM_ACTIONS,
            obs_dim=dim,
            state_dim=dim,
            threshold=local.threshold,
            env_config={"freeze_on_goal": freeze},
            architecture=local.architecture(),
            format=local.format,
        )
        super().__init__(local, meta)

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i of ``[B, K, obs_dim]`` observations -> float32 ``[B, K, A]``."""
        obs = np.asarray(obs)
        if obs.ndim != 3 or obs.shape[1:] != (self.agents, self._meta.obs_dim):
            raise ShieldkitError(
                f"shield expects observations of shape [B, {self.agents}, {self._meta.obs_dim}]"
                f", got {list(obs.shape)}"
            )
        return self.local.safety_on(self.layout, obs, self.freeze_on_goal)


class FleetBoundLocalShield(_BoundShield):
    """A local shield presented as a K-agent ``Shield`` of one fleet env (what
    ``ShieldedParallelEnv`` and ``ShieldedVecEnv`` use on ``fleet``).

    The fleet's observations do not hold the safety view (the square window shows no other
    agent's frozen flag or id), so ``safety(obs)`` reads the bound env's current state:
    ``obs`` must be that env's current observation ``[B, K, obs_dim]`` (only its shape is
    read), as it is when a wrapper masks the observation it has just received.
    """

    def __init__(self, local: LocalShield, env: FleetVecEnv) -> None:
        self.env = env
        meta = ShieldMeta(
            env_id="fleet",
            layout=env.layout_name,
            layout_text=None,
            agents=int(env.num_agents),
            num_actions=NUM_ACTIONS,
            obs_dim=int(env.obs_dim),
            state_dim=int(env.state_dim),
            threshold=local.threshold,
            env_config={"on_goal": env.config.on_goal},
            architecture=local.architecture(),
            format=local.format,
        )
        super().__init__(local, meta)

    def safety(self, obs: np.ndarray) -> np.ndarray:
        """F_i of the bound env's agents now -> float32 ``[B, K, A]``."""
        shape = (self.env.num_envs, self.env.num_agents, self._meta.obs_dim)
        if np.shape(obs) != shape:
            raise ShieldkitError(
                f"a fleet-bound local shield takes its env's current observations {list(shape)}"
                f", got {list(np.shape(obs))}"
            )
        return fleet_safety(self.env, self.local)


# -- the local table ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LocalRule:
    """One rule of a local table: where its pattern matches, only its actions stay allowed."""

    pattern: tuple[str, ...]
    """The 5x5 picture as written in the file."""
    allowed: int
    """5-bit mask of the actions the rule keeps."""
    own: np.ndarray
    """bool ``[n_own]``: own frozen flags the pattern admits."""
    cells: np.ndarray
    """bool ``[12, R]``: values each window cell may take."""
    note: str = ""
    """The rule's explanation, as written in the file."""


def _action_mask(value: Any, where: str) -> int:
    if value == "all":
        return ALL_MASK
    if value == "none":
        return 0
    if not isinstance(value, list) or not all(
        isinstance(a, int) and not isinstance(a, bool) and 0 <= a < NUM_ACTIONS for a in value
    ):
        raise ShieldFileError(
            f'{where}: must be "all", "none" or a list of actions 0..{NUM_ACTIONS - 1}'
        )
    mask = 0
    for a in value:
        mask |= 1 << a
    return mask


def _mask_list(mask: int) -> list[int]:
    return [a for a in range(NUM_ACTIONS) if mask >> a & 1]


class LocalTableShield(LocalShield):
    """Hand-written local rules: H(view) = default minus what matching rules do not allow."""

    kind = "local-table"
    format = LOCAL_TABLE_FORMAT

    def __init__(
        self,
        spec: ViewSpec,
        default: int,
        rules: Sequence[LocalRule],
        layout: Layout | None = None,
        freeze_on_goal: bool = True,
        layout_ref: str | None = None,
        exceptions: dict[int, int] | None = None,
    ) -> None:
        super().__init__(spec, 0.5, layout, freeze_on_goal, layout_ref)
        self.default = int(default)
        self.rules = tuple(rules)
        self.exceptions = dict(exceptions or {})

    def masks_for_views(self, codes: np.ndarray) -> np.ndarray:
        """H(view) as 5-bit masks: int64 ``[N]`` -> uint8 ``[N]`` (the rules, then the
        exception table, which replaces the rules' set in the views it lists)."""
        codes = np.asarray(codes, dtype=np.int64)
        out = np.full(len(codes), self.default, dtype=np.uint8)
        flags, values = decode(codes, self.spec)
        for rule in self.rules:
            hit = matches(flags, values, rule.own, rule.cells, self.spec)
            out[hit] &= np.uint8(rule.allowed)
        if self.exceptions:
            hit, masks = exception_lookup(self.exceptions, codes)
            out[hit] = masks.astype(np.uint8)
        return out

    def allowed_for_views(self, codes: np.ndarray) -> np.ndarray:
        """H(view): int64 ``[N]`` -> bool ``[N, A]``."""
        masks = self.masks_for_views(codes)
        return np.asarray((masks[:, None] >> np.arange(NUM_ACTIONS)) & 1, dtype=bool)

    def safety_for_views(self, codes: np.ndarray) -> np.ndarray:
        """1.0 for allowed, 0.0 for blocked actions (every decision 0.5 from t)."""
        return self.allowed_for_views(codes).astype(np.float32)

    def architecture(self) -> dict[str, Any]:
        """Kind, view, the number of rules and (when there is one) the exception count."""
        out = {**super().architecture(), "rules": len(self.rules)}
        if self.exceptions:
            out["exceptions"] = len(self.exceptions)
        return out

    def to_json(self) -> dict[str, Any]:
        """The table file form."""
        out: dict[str, Any] = {
            "format": LOCAL_TABLE_FORMAT,
            "view": self.spec.to_json(),
            "default": _mask_list(self.default),
            "rules": [
                {"pattern": list(r.pattern), "allowed": _mask_list(r.allowed), "note": r.note}
                for r in self.rules
            ],
            "env_config": {"freeze_on_goal": self.freeze_on_goal},
        }
        if self.exceptions:
            out["exceptions"] = exceptions_to_json(self.exceptions)
        if self.layout_ref is not None:
            out["layout"] = self.layout_ref
        return out

    def save(self, path: str | Path) -> Path:
        """Write the table file atomically; returns the path."""
        return atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")


def local_table_from_dict(raw: Any, source: str = "local table") -> LocalTableShield:
    """Validate a parsed local table file (ShieldFileError with one line naming the problem)."""
    if not isinstance(raw, dict):
        raise ShieldFileError(f"{source}: a local table must be a JSON object")
    if raw.get("format") != LOCAL_TABLE_FORMAT:
        raise ShieldFileError(
            f"{source}: format {raw.get('format')!r}, expected {LOCAL_TABLE_FORMAT!r}"
        )
    for key in ("default", "rules"):
        if key not in raw:
            raise ShieldFileError(f"{source}: missing field {key!r}")
    try:
        spec = ViewSpec.from_json(raw.get("view", {}))
    except (ValueError, TypeError) as exc:
        raise ShieldFileError(f"{source}: view: {exc}") from None
    default = _action_mask(raw["default"], f"{source}: default")
    if not isinstance(raw["rules"], list):
        raise ShieldFileError(f"{source}: rules must be a list")
    rules = []
    for n, entry in enumerate(raw["rules"]):
        where = f"{source}: rule {n}"
        if not isinstance(entry, dict) or "pattern" not in entry or "allowed" not in entry:
            raise ShieldFileError(f'{where}: needs "pattern" and "allowed"')
        try:
            own, cells = parse_picture(entry["pattern"], spec)
        except ValueError as exc:
            raise ShieldFileError(f"{where}: pattern {exc}") from None
        note = entry.get("note", "")
        rules.append(
            LocalRule(
                pattern=tuple(entry["pattern"]),
                allowed=_action_mask(entry["allowed"], f"{where}: allowed"),
                own=own,
                cells=cells,
                note=note if isinstance(note, str) else str(note),
            )
        )
    ref = raw.get("layout")
    if ref is not None and not isinstance(ref, str):
        raise ShieldFileError(f"{source}: layout must be a layout name or a path")
    config = raw.get("env_config", {})
    freeze = config.get("freeze_on_goal", True) if isinstance(config, dict) else None
    if not isinstance(freeze, bool):
        raise ShieldFileError(f"{source}: env_config.freeze_on_goal must be true or false")
    layout = _layout_of(ref, None, source)
    table = exceptions_from_json(raw["exceptions"], spec, source) if "exceptions" in raw else None
    return LocalTableShield(spec, default, rules, layout, freeze, ref, table)


def load_local_table(path: str | Path, data: bytes | None = None) -> LocalTableShield:
    """Read a ``shieldkit.local-table/1`` file."""
    p = Path(path)
    try:
        raw = json.loads(p.read_bytes() if data is None else data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ShieldFileError(f"{p}: not a local table (invalid JSON: {exc})") from None
    except OSError as exc:
        raise ShieldFileError(f"cannot read {p}: {exc.strerror}") from None
    return local_table_from_dict(raw, str(p))


# -- the learned local shield ------------------------------------------------------------------
class LearnedLocalShield(LocalShield):
    """One MLP g*(features(view)) -> 5 logits shared by every agent; F = normalized_safety."""

    kind = "local-learned"
    format = LOCAL_SHIELD_FORMAT

    def __init__(
        self,
        spec: ViewSpec | None = None,
        hidden: Sequence[int] = (128, 128),
        threshold: float = 0.5,
        layout: Layout | None = None,
        freeze_on_goal: bool = True,
        seed: int | None = None,
        layout_ref: str | None = None,
        device: str | None = None,
        exceptions: dict[int, int] | None = None,
        free_moves: bool = False,
    ) -> None:
        import torch

        from shieldkit.nets import mlp

        super().__init__(spec or ViewSpec(), threshold, layout, freeze_on_goal, layout_ref)
        # The exception table replaces the network's set: F = 1 on its actions, 0 elsewhere.
        self.exceptions = dict(exceptions or {})
        self.free_moves = bool(free_moves)
        """Add every free move of the view (``local_view.free_moves``) to the set, F = 1 on
        it, after the network and the exception table: safe whatever the other agents do."""
        self.hidden = tuple(int(h) for h in hidden)
        if not self.hidden or min(self.hidden) <= 0:
            raise ShieldkitError(f"hidden layer sizes must be positive, got {list(hidden)}")
        gen = torch.random.fork_rng() if seed is not None else None
        if gen is not None:
            with gen:
                torch.manual_seed(seed)
                self.net = mlp(feature_dim(self.spec), NUM_ACTIONS, self.hidden)
        else:
            self.net = mlp(feature_dim(self.spec), NUM_ACTIONS, self.hidden)
        self.net.eval()
        self.device = torch.device(device or "cpu")
        if device is not None:
            self.net.to(self.device)

    def parameters(self) -> Any:
        """The network's parameters."""
        return self.net.parameters()

    def logits(self, features: torch.Tensor) -> torch.Tensor:
        """g*(features): ``[N, feature_dim]`` -> ``[N, A]`` (with gradient)."""
        out: torch.Tensor = self.net(features)
        return out

    def safety_for_views(self, codes: np.ndarray, batch_size: int = 65_536) -> np.ndarray:
        """F(view, .) = normalized_safety(g*(features)), float32, without gradient."""
        import torch

        from shieldkit.shield import normalized_safety

        codes = np.asarray(codes, dtype=np.int64)
        out = np.empty((len(codes), NUM_ACTIONS), dtype=np.float32)
        with torch.inference_mode():
            for lo in range(0, len(codes), batch_size):
                x = torch.from_numpy(view_features(codes[lo : lo + batch_size], self.spec))
                logits = self.net(x.to(self.device))
                if torch.isnan(logits).any():
                    raise NonFiniteError("local shield logits are NaN")
                out[lo : lo + batch_size] = normalized_safety(logits).cpu().numpy()
        if self.exceptions:
            hit, masks = exception_lookup(self.exceptions, codes)
            out[hit] = ((masks[:, None] >> np.arange(NUM_ACTIONS)) & 1).astype(np.float32)
        if self.free_moves:
            out[view_free_moves(codes, self.spec)] = 1.0
        return out

    def architecture(self) -> dict[str, Any]:
        """Kind, view, hidden sizes, POSACT and (when there are) the exception count and the
        free moves."""
        out = {**super().architecture(), "hidden": list(self.hidden), "posact": "softplus"}
        if self.exceptions:
            out["exceptions"] = len(self.exceptions)
        if self.free_moves:
            out["free_moves"] = True
        return out

    def metadata(self) -> dict[str, Any]:
        """The JSON metadata of the file."""
        lay = self.layout
        return {
            "format": LOCAL_SHIELD_FORMAT,
            "view": self.spec.to_json(),
            "hidden": list(self.hidden),
            "posact": "softplus",
            "threshold": self.threshold,
            "num_actions": NUM_ACTIONS,
            "layout": self.layout_ref,
            "layout_text": None if lay is None else lay.text,
            "env_config": {"freeze_on_goal": self.freeze_on_goal},
            **({"exceptions": exceptions_to_json(self.exceptions)} if self.exceptions else {}),
            **({"free_moves": True} if self.free_moves else {}),
        }

    def save(self, path: str | Path) -> Path:
        """Write safetensors weights + metadata atomically; returns the path."""
        from safetensors.torch import save

        tensors = {k: v.detach().cpu().contiguous() for k, v in self.net.state_dict().items()}
        data = save(tensors, metadata={METADATA_KEY: json.dumps(self.metadata())})
        try:
            return atomic_write_bytes(Path(path), data)
        except OSError as exc:
            raise ShieldFileError(f"cannot write shield file {path}: {exc.strerror}") from None


def exceptions_to_json(table: dict[int, int]) -> dict[str, Any]:
    """An exception table as the metadata records it: sorted codes and their action lists."""
    codes = sorted(table)
    return {"codes": codes, "allowed": [_mask_list(table[c]) for c in codes]}


def exceptions_from_json(raw: Any, spec: ViewSpec, source: str) -> dict[int, int]:
    """Validate a recorded exception table (ShieldFileError naming the problem)."""
    if not isinstance(raw, dict) or not isinstance(raw.get("codes"), list):
        raise ShieldFileError(f"{source}: metadata exceptions must hold lists codes and allowed")
    codes, allowed = raw["codes"], raw.get("allowed")
    if not isinstance(allowed, list) or len(allowed) != len(codes):
        raise ShieldFileError(f"{source}: metadata exceptions: one allowed list per code")
    table: dict[int, int] = {}
    for code, acts in zip(codes, allowed):
        if not isinstance(code, int) or isinstance(code, bool) or not 0 <= code < spec.num_codes:
            raise ShieldFileError(
                f"{source}: metadata exceptions: view code {code!r} is not a code of the view"
            )
        if code in table:
            raise ShieldFileError(f"{source}: metadata exceptions: view code {code} twice")
        mask = _action_mask(acts, f"{source}: metadata exceptions of view {code}")
        if mask == 0:
            raise ShieldFileError(
                f"{source}: metadata exceptions: view {code} allows no action (property (2))"
            )
        table[code] = mask
    return table


def learned_local_from_header(path: Path, header: dict[str, Any]) -> LearnedLocalShield:
    """The learned local shield that a safetensors file's parsed ``header`` describes, built on
    the meta device: ``shield_io`` assigns the file's weights to its ``net``."""
    import torch

    source = str(path)
    try:
        raw = json.loads(header["__metadata__"][METADATA_KEY])
    except (json.JSONDecodeError, TypeError, KeyError):
        raise ShieldFileError(f"{source}: local shield metadata is not valid JSON") from None
    if not isinstance(raw, dict) or raw.get("format") != LOCAL_SHIELD_FORMAT:
        raise ShieldFileError(
            f"{source}: unsupported local shield format "
            f"{raw.get('format') if isinstance(raw, dict) else None!r}"
        )
    hidden = raw.get("hidden")
    threshold = raw.get("threshold")
    if (
        not isinstance(hidden, list)
        or not hidden
        or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in hidden)
    ):
        raise ShieldFileError(f"{source}: metadata hidden must list layer sizes")
    if not isinstance(threshold, int | float) or not 0.0 < float(threshold) < 1.0:
        raise ShieldFileError(f"{source}: metadata threshold must lie in (0, 1)")
    if raw.get("posact") != "softplus" or raw.get("num_actions") != NUM_ACTIONS:
        raise ShieldFileError(f"{source}: unsupported posact or action count")
    try:
        spec = ViewSpec.from_json(raw.get("view"))
    except (ValueError, TypeError) as exc:
        raise ShieldFileError(f"{source}: view: {exc}") from None
    config = raw.get("env_config") or {}
    freeze = config.get("freeze_on_goal", True) if isinstance(config, dict) else None
    if not isinstance(freeze, bool):
        raise ShieldFileError(f"{source}: env_config.freeze_on_goal must be true or false")
    layout = _layout_of(raw.get("layout"), raw.get("layout_text"), source)
    table = exceptions_from_json(raw["exceptions"], spec, source) if "exceptions" in raw else None
    free = raw.get("free_moves", False)
    if not isinstance(free, bool):
        raise ShieldFileError(f"{source}: metadata free_moves must be true or false")
    with torch.device("meta"):
        shield = LearnedLocalShield(
            spec,
            hidden,
            float(threshold),
            layout,
            freeze,
            layout_ref=raw.get("layout"),
            exceptions=table,
            free_moves=free,
        )
    return shield
