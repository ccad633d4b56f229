"""Training configuration: frozen dataclasses with the paper's hyperparameters as defaults.

``TrainConfig`` holds everything a run needs (``TrainConfig()`` is the paper's
Hyperparameters appendix); ``PRESETS`` are named, typed ``Preset`` values (``paper``,
``paper-regime``, ``quick``, ``ci``), each one ``TrainConfig`` plus the typed variants it takes
in one domain or for one method there; ``--preset`` defaults to ``DEFAULT_PRESET``
(``quick``). What each preset sets and why: docs/presets.md. ``apply_overrides`` maps
``--set key=value`` strings (dotted for nested fields, e.g. ``shield.lr=3e-4`` or
``shield.network.hidden=64,64``; ``env.FIELD`` for a field of the environment's own config) onto
a config, with type checking; the keys of older configs (``shield.hidden``, ...) are
accepted through ``run_dir.MOVED_CONFIG_KEYS``, the one table that also upgrades an old
``config.json`` (``run_dir.upgrade_config``).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Union

from shieldkit.contract import DEFAULT_PRESET, MIN_MARGIN
from shieldkit.envs.spec import ENV_SPECS, TRAINABLE_ENV_IDS
from shieldkit.errors import ShieldkitError
from shieldkit.run_dir import MOVED_CONFIG_KEYS, upgrade_config
from shieldkit.shield import ShieldConfig, ShieldNetConfig
from shieldkit.shield_meta import PAPER_HIDDEN

METHODS = ("shielded", "unshielded", "reward-aug", "cegis")
"""Training methods: the learned shield pre-posed (the paper's method), plain MAPPO, MAPPO with
a penalty, and ``cegis``: the shielded method plus counterexample-guided shield training
(``CounterexampleConfig``, ``shieldkit.cegis``; not in the paper)."""

SHIELDED_METHODS = ("shielded", "cegis")
"""The methods that train a shield and mask the policy with it."""

ADVANTAGE_SCOPES = ("segment", "minibatch")
"""Where MAPPO standardises the advantages (``MappoConfig.advantage_scope``)."""


@dataclass(frozen=True)
class MappoConfig:
    """MAPPO hyperparameters (Section 4.2 and the Hyperparameters appendix)."""

    hidden: tuple[int, ...] = PAPER_HIDDEN
    """Hidden sizes of every actor and of the critic (paper: 1024-1024-256, ReLU, Xavier)."""

    lr: float = 1e-4
    """Adam learning rate of actors and critic (paper: 1e-4)."""

    clip: float = 0.1
    """PPO clipping parameter epsilon (paper: 0.1)."""

    gae_lambda: float = 0.95
    """GAE lambda (paper: 0.95)."""

    gamma: float = 1.0
    """Discount factor (paper: undiscounted, 1)."""

    entropy_coef: float = 0.1
    """Coefficient of the entropy bonus (paper: 0.1)."""

    value_coef: float = 0.01
    """Coefficient of the value loss (paper: every other loss 0.01)."""

    us_coef: float = 0.01
    """Coefficient of L^US, the unsafe-logit loss (paper: every other loss 0.01)."""

    center_coef: float = 0.0
    """Coefficient of ``logit_center_loss`` (not in the paper: 0), which holds the level of the
    raw logits that softmax ignores; see shieldkit.mappo.logit_center_loss."""

    delta: float = 20.0
    """Delta of L^{PPO-Delta}: the largest logit gap the PPO term still widens (paper: 20)."""

    episodes_per_update: int = 16
    """Finished episodes (over all parallel envs) between two MAPPO update rounds (paper: 16)."""

    updates: int = 32
    """Adam steps per MAPPO update round (paper: 32)."""

    batch_sequences: int = 32
    """Sequences per MAPPO minibatch (paper: 32 sequences of length 10 = 320 samples)."""

    seq_len: int = 10
    """Length of each sampled sequence (paper: 10)."""

    normalize_advantages: bool = True
    """Standardise the advantages (MAPPO does; the paper does not say)."""

    advantage_scope: str = "minibatch"
    """Where they are standardised: ``minibatch``, within each minibatch of 320; or
    ``segment``, over all steps collected since the previous round, before the minibatches are
    drawn, as MAPPO's implementation does (the comparison: docs/presets.md)."""

    max_grad_norm: float | None = None
    """Clip the global gradient norm to this (None: no clipping; the paper mentions none)."""

    def __post_init__(self) -> None:
        _positive(self, "updates", "batch_sequences", "seq_len", "episodes_per_update", "lr")
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ShieldkitError(f"mappo.hidden sizes must be positive, got {self.hidden}")
        if not 0.0 < self.clip < 1.0:
            raise ShieldkitError(f"mappo.clip must lie in (0, 1), got {self.clip}")
        if not 0.0 <= self.gae_lambda <= 1.0 or not 0.0 <= self.gamma <= 1.0:
            raise ShieldkitError("mappo.gae_lambda and mappo.gamma must lie in [0, 1]")
        if self.center_coef < 0:
            raise ShieldkitError(f"mappo.center_coef must be >= 0, got {self.center_coef}")
        if self.delta <= 0:
            raise ShieldkitError(f"mappo.delta must be positive, got {self.delta}")
        if self.advantage_scope not in ADVANTAGE_SCOPES:
            raise ShieldkitError(
                f"mappo.advantage_scope must be one of {', '.join(ADVANTAGE_SCOPES)}, "
                f"got {self.advantage_scope!r}"
            )


@dataclass(frozen=True)
class CounterexampleConfig:
    """Counterexample-guided shield training, the ``cegis`` method (not in the paper).

    Every ``every`` shield update rounds the current shield is searched for the joint actions
    it allows that are unsafe (and, on gridworlds, for states it deadlocks); they go, labelled
    by the environment's own safety predicate, into a bounded store
    (``shieldkit.cegis.store.CounterexampleStore``) from which ``fraction`` of every
    shield minibatch is drawn. This assumes what the paper does not: a safety oracle for
    counterfactual joint actions (the simulator's ``unsafe`` predicate evaluated on joint
    actions nobody took). Only ``method = "cegis"`` reads these fields.
    """

    every: int = 10
    """Shield update rounds between two counterexample searches (the first search comes
    before the first round); 0 turns the search off, so ``cegis`` trains as ``shielded``."""

    fraction: float = 0.25
    """Fraction of each shield minibatch's sequences replaced by rows drawn uniformly from
    the counterexample store (each such sequence is ``shield.sequence_length`` store rows);
    the rest comes from the replay buffer as in the paper. While the store is empty the
    minibatch is the replay buffer's alone."""

    capacity: int = 50_000
    """Rows the store keeps; when full, the rows found longest ago (by the search round that
    last found them) are dropped first."""

    window: int = 20_000
    """Overcooked (states that cannot be enumerated): the newest transitions of the replay
    buffer, over all B environments, whose states are searched (every A^K joint action of
    each distinct state is labelled with the environment's ``unsafe``). Gridworlds search
    every state and ignore this."""

    liveness: bool = True
    """Gridworlds: also add, labelled safe, one progress joint action of every state the
    shield deadlocks (``shieldkit.verify.liveness``: from it no sequence of allowed safe joint
    actions reaches every goal, although one exists under all actions)."""

    deadlocks: int = 0
    """Gridworlds with ``liveness``: at most this many progress rows per search, from the
    deadlocked states nearest the goal (by their distance over every safe joint action); 0:
    one for every deadlocked state. A shield that blocks the last steps to the goal deadlocks
    nearly every state at once, and a row for each would evict the unsafe rows from the store
    while only those next to the live region can help (docs/presets.md)."""

    permissive: int = 500
    """Gridworlds: also add, labelled safe, up to this many blocked actions per search that
    the shield could allow without a violation (an action of agent i unsafe with no allowed
    action of another agent: ``counterexamples.gridworld_overblocked``), against the
    conservativeness that the unsafe rows spread; 0 adds none (the measurement behind 500:
    docs/presets.md)."""

    final_rounds: int = 20
    """After the last environment step, up to this many more search + shield update rounds,
    stopping at the first search that finds nothing, so that the final shield is one the
    search has checked (on a gridworld: no allowed unsafe joint action, no deadlocked state).
    Their store draws are the unsafe rows alone. 0: the run ends on its last regular round,
    as ``shielded`` does."""

    balanced: bool = False
    """Draw the store's rows half from those labelled unsafe and half from those labelled safe
    (progress and over-blocked joint actions) instead of uniformly over all rows. Where one
    label outnumbers the other by far, uniform draws push the shield towards blocking
    everything."""

    certify_rounds: int = 0
    """At every search during training that finds something, up to this many extra rounds of
    the final rounds' procedure (one shield update round whose store draws are the unsafe rows
    alone, then another search), stopping at the first search that finds nothing; then the
    regular round. 0: one search, then the regular round."""

    certify_deadlocks: bool = False
    """In the certify and final rounds after a search that found deadlocked states, draw the
    store as the regular rounds do (``balanced`` or uniform) instead of its unsafe rows alone,
    so that those rounds also open the ways out of the deadlocks (with unsafe rows alone they
    can remove the last violations and keep the deadlocks: docs/presets.md)."""

    act_with_clean: bool = False
    """Mask the policy with the last shield a search found clean (no allowed unsafe joint
    action and, with ``liveness``, no deadlocked state) instead of the shield being trained;
    until the first clean search, with the shield being trained. On a gridworld every state is
    searched, so the masking shield is then certified (1)+(2)+(3) and no unsafe action can be
    taken; on Overcooked clean means clean on the searched replay window only. The run's
    ``shield.safetensors`` is the masking shield. This is what a deployment does: the shield in
    service changes only to one that passed the audit."""

    final_repair: int = 0
    """Gridworlds: when the final rounds end without a clean search, up to this many rounds of
    ``shieldkit repair``'s fine-tuning of the F_i networks (towards its default, permissive
    targets: ``repair.repair_targets``; every state, each round verified exhaustively; no
    exception table), kept only if they certify; a search then logs the result (``phase =
    repair``). 0: none. The last rounds of a K = 3 run leave a handful of violating states
    that these rounds remove."""

    min_margin: float = MIN_MARGIN
    """Gridworlds: the final shield should decide every entry at least this far from t and
    beyond its float error bound (``verify.numerics``); a final shield that is clean but
    thinner gets the ``final_repair`` rounds too, whose fine-tuning aims for it."""

    pose_configurations: int = 0
    """Overcooked: at every search also this many object configurations of the window's states
    (what the chefs hold, pots, counters, urgency; evenly spaced over the distinct ones) with
    the chefs moved to every reachable pose pair in which some joint action collides
    (``counterexamples.posed_configurations``), searched for allowed unsafe joint actions like
    the window's states. The window holds only the poses the policy took; these are the
    collisions of every other chef placement in the same kitchens, which the window search
    finds only after the policy gets there. 0: the window alone."""

    def __post_init__(self) -> None:
        if self.pose_configurations < 0:
            raise ShieldkitError(
                f"counterexamples.pose_configurations must be >= 0, got {self.pose_configurations}"
            )
        if not 0.0 <= self.min_margin < 0.5:
            raise ShieldkitError(
                f"counterexamples.min_margin must be in [0, 0.5), got {self.min_margin}"
            )
        if self.final_repair < 0:
            raise ShieldkitError(
                f"counterexamples.final_repair must be >= 0, got {self.final_repair}"
            )
        if self.deadlocks < 0:
            raise ShieldkitError(f"counterexamples.deadlocks must be >= 0, got {self.deadlocks}")
        if self.certify_rounds < 0:
            raise ShieldkitError(
                f"counterexamples.certify_rounds must be >= 0, got {self.certify_rounds}"
            )
        if self.every < 0:
            raise ShieldkitError(f"counterexamples.every must be >= 0, got {self.every}")
        if not 0.0 <= self.fraction <= 1.0:
            raise ShieldkitError(
                f"counterexamples.fraction must lie in [0, 1], got {self.fraction}"
            )
        _positive(self, "capacity", "window")
        if self.permissive < 0:
            raise ShieldkitError(f"counterexamples.permissive must be >= 0, got {self.permissive}")
        if self.final_rounds < 0:
            raise ShieldkitError(
                f"counterexamples.final_rounds must be >= 0, got {self.final_rounds}"
            )


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs; ``config.json`` records it resolved."""

    env: str = "gridworld"
    """Environment id: one of ``envs.spec.TRAINABLE_ENV_IDS`` (``gridworld``, ``overcooked``)."""

    layout: str | None = None
    """Layout name or file; None = the environment's ``EnvSpec.default_layout`` (isr,
    cramped_room)."""

    agents: int = 2
    """K, the number of agents."""

    method: str = "shielded"
    """``shielded`` (learned shield pre-posed, the paper's method), ``unshielded``,
    ``reward-aug`` or ``cegis`` (shielded plus counterexample-guided shield training)."""

    seed: int = 0
    """Seed of the environments, the network initialisation and every sampler."""

    total_steps: int = 2_000_000
    """Environment steps summed over all parallel environments (paper: 2e6)."""

    num_envs: int = 16
    """B, parallel environments (the paper does not say; the schedule counts their sum)."""

    horizon: int | None = None
    """Episode length limit passed to the environment; None = its default (500, the paper)."""

    env_config: dict[str, Any] = field(default_factory=dict)
    """Overrides of the environment's own config (``GridworldConfig`` or ``OvercookedConfig``
    fields, e.g. ``unsafe_reward``), set with ``--set env.FIELD=VALUE``; empty = its defaults.
    The episode length is ``horizon`` above, not ``env.horizon``."""

    reward_aug_penalty: float = -100.0
    """``reward-aug`` only: added to the training reward of every unsafe step."""

    mappo: MappoConfig = field(default_factory=MappoConfig)
    """Actors, critic and their losses."""

    shield: ShieldConfig = field(default_factory=ShieldConfig)
    """The learned shield, its losses and its update schedule (``shieldkit.shield``)."""

    counterexamples: CounterexampleConfig = field(default_factory=CounterexampleConfig)
    """Counterexample-guided shield training (``cegis`` only)."""

    checkpoint_every: int = 100_000
    """Environment steps between two checkpoints (also written at the end)."""

    stop_at_steps: int | None = None
    """Stop as if killed once this many steps are done (no final checkpoint); for tests."""

    torch_threads: int = 1
    """torch intra-op threads (fixed, so that runs are reproducible); 0 keeps torch's default."""

    progress: bool = True
    """Show a progress bar."""

    tensorboard: bool = False
    """Also write TensorBoard event files to ``<run>/tensorboard``."""

    preset: str = "paper"
    """Name of the preset this config started from (informational; ``TrainConfig()`` is the
    ``paper`` preset's base)."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ShieldkitError(f"unknown method {self.method!r}; methods: {', '.join(METHODS)}")
        if self.env not in TRAINABLE_ENV_IDS:
            raise ShieldkitError(
                f"unknown environment {self.env!r}; environments: {', '.join(TRAINABLE_ENV_IDS)}"
            )
        _positive(self, "agents", "total_steps", "num_envs", "checkpoint_every")
        if self.horizon is not None and self.horizon <= 0:
            raise ShieldkitError(f"horizon must be positive, got {self.horizon}")
        if self.torch_threads < 0:
            raise ShieldkitError("torch_threads must be >= 0")
        env_class = ENV_SPECS[self.env].config_class
        known = {f.name for f in dataclasses.fields(env_class)} - {"horizon"}
        unknown = sorted(set(self.env_config) - known)
        if unknown:
            raise ShieldkitError(
                f"unknown config key 'env.{unknown[0]}': {env_class.__name__} has "
                f"{', '.join(sorted(known))} (the episode length is --set horizon=N)"
            )
        try:
            env_class(**self.env_config)
        except (TypeError, ValueError) as exc:
            raise ShieldkitError(f"bad environment config: {exc}") from None

    @property
    def resolved_layout(self) -> str:
        """The layout actually used (the environment's default when ``layout`` is None)."""
        return self.layout if self.layout is not None else ENV_SPECS[self.env].default_layout


def _positive(obj: object, *names: str) -> None:
    for name in names:
        if getattr(obj, name) <= 0:
            raise ShieldkitError(f"{name} must be positive, got {getattr(obj, name)}")


@dataclass(frozen=True)
class Preset:
    """A named starting point of ``shieldkit train --preset NAME`` (and ``experiment``): one
    ``TrainConfig``, and the typed variants it takes in one domain or for one method there
    (what each sets and why: docs/presets.md)."""

    name: str
    """``--preset NAME``; also each config's ``preset`` field."""

    config: TrainConfig
    """The preset in every domain and method without a variant below."""

    domains: Mapping[str, TrainConfig] = field(default_factory=dict)
    """Env id -> the preset in that domain (for every method without a ``methods`` variant)."""

    methods: Mapping[tuple[str, str], TrainConfig] = field(default_factory=dict)
    """(env id, method) -> the preset for that method in that domain."""

    def __post_init__(self) -> None:
        variants = [self.config, *self.domains.values(), *self.methods.values()]
        if any(v.preset != self.name for v in variants):
            raise ShieldkitError(f"preset {self.name!r} holds a config of another preset")
        if any(v.env != env for env, v in self.domains.items()) or any(
            (v.env, v.method) != key for key, v in self.methods.items()
        ):
            raise ShieldkitError(f"preset {self.name!r} files a variant under another key")

    def resolve(self, env: str, method: str | None = None) -> TrainConfig:
        """The preset for domain ``env`` (and ``method``, when given; None keeps the preset's
        own, ``shielded``)."""
        config = self.domains.get(env, self.config)
        if method is None:
            return dataclasses.replace(config, env=env)
        config = self.methods.get((env, method), config)
        return dataclasses.replace(config, env=env, method=method)


PAPER = TrainConfig(preset="paper")
"""The Hyperparameters appendix exactly (B = 16 parallel envs; the paper gives no B)."""

PAPER_REGIME = TrainConfig(
    preset="paper-regime",
    mappo=MappoConfig(center_coef=0.01),
    shield=ShieldConfig(
        network=ShieldNetConfig(stopgrad_denominator=False),
        unsafe_fraction=0.5,
    ),
)
"""The paper's preset with two readings of details it leaves open and one loss it does not
have (docs/presets.md, "paper-regime")."""

QUICK = TrainConfig(
    preset="quick",
    total_steps=300_000,
    num_envs=16,
    checkpoint_every=50_000,
    mappo=MappoConfig(hidden=(128, 128), center_coef=0.01),
    shield=ShieldConfig(
        network=ShieldNetConfig(
            hidden=(128, 128), stopgrad_denominator=False, argmax_gradient=True
        ),
        lr=5e-4,
        updates_per_round=50,
        unsafe_fraction=0.5,
        unsafe_priority=2.0,
        d_leak=0.02,
    ),
    counterexamples=CounterexampleConfig(
        every=5,
        fraction=0.25,
        capacity=50_000,
        window=5_000,
        permissive=500,
        final_rounds=20,
        deadlocks=500,
        certify_rounds=5,
        act_with_clean=True,
    ),
)
"""A few minutes on 2 CPU cores: 128-128 networks, 3e5 steps, a shield trained harder and the
``cegis`` search certifying at every search (docs/presets.md, "quick")."""

QUICK_OVERCOOKED = dataclasses.replace(
    QUICK, env="overcooked", shield=dataclasses.replace(QUICK.shield, unsafe_fraction=1.0)
)
"""``quick`` on Overcooked: every shield sequence drawn around an unsafe transition."""

QUICK_GRIDWORLD_CEGIS = dataclasses.replace(
    QUICK,
    method="cegis",
    counterexamples=dataclasses.replace(QUICK.counterexamples, final_repair=5),
)
"""``quick`` ``cegis`` on a gridworld: up to 5 rounds of repair's fine-tuning at the end."""

QUICK_OVERCOOKED_CEGIS = dataclasses.replace(
    QUICK_OVERCOOKED,
    method="cegis",
    counterexamples=dataclasses.replace(QUICK_OVERCOOKED.counterexamples, pose_configurations=8),
    shield=dataclasses.replace(
        QUICK_OVERCOOKED.shield,
        network=dataclasses.replace(QUICK_OVERCOOKED.shield.network, min_gradient="split"),
    ),
)
"""``quick`` ``cegis`` on Overcooked: 8 posed object configurations per search, and a tie in
min_i F_i shares its gradient."""

CI = TrainConfig(
    preset="ci",
    total_steps=3_000,
    num_envs=4,
    horizon=50,
    checkpoint_every=1_000,
    mappo=MappoConfig(hidden=(32, 32), updates=4, batch_sequences=8, episodes_per_update=8),
    shield=ShieldConfig(
        network=ShieldNetConfig(hidden=(32, 32)), updates_per_round=2, batch_sequences=8
    ),
    counterexamples=CounterexampleConfig(
        every=1, fraction=0.25, capacity=2_000, window=500, permissive=100, final_rounds=2
    ),
)
"""Seconds: tiny networks, few updates, horizon 50, 3,000 steps; for tests and smoke runs."""

PRESETS: dict[str, Preset] = {
    "paper": Preset("paper", PAPER),
    "paper-regime": Preset("paper-regime", PAPER_REGIME),
    "quick": Preset(
        "quick",
        QUICK,
        domains={"overcooked": QUICK_OVERCOOKED},
        methods={
            ("gridworld", "cegis"): QUICK_GRIDWORLD_CEGIS,
            ("overcooked", "cegis"): QUICK_OVERCOOKED_CEGIS,
        },
    ),
    "ci": Preset("ci", CI),
}
"""Named presets selectable with ``--preset`` (default ``DEFAULT_PRESET``)."""


def preset_config(
    name: str = DEFAULT_PRESET, env: str = "gridworld", method: str | None = None
) -> TrainConfig:
    """Preset ``name`` (default ``DEFAULT_PRESET``) for domain ``env`` (and ``method``, when
    given): ``Preset.resolve``. ShieldkitError for an unknown preset."""
    if name not in PRESETS:
        raise ShieldkitError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name].resolve(env, method)


# -- --set KEY=VALUE ------------------------------------------------------------------------


def config_to_dict(config: Any) -> dict[str, Any]:
    """A dataclass config as JSON-ready nested dicts (tuples become lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = config_to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """The ``TrainConfig`` of a ``config_to_dict`` dict (a run's ``config.json``), old keys
    moved first (``run_dir.upgrade_config``); a field the dict lacks keeps its default.
    ShieldkitError for an unknown key or a value the config rejects (lists become tuples; the
    values are not otherwise converted)."""
    return _from_dict(TrainConfig, upgrade_config(data), "")


def _from_dict(cls: type, data: Any, prefix: str) -> Any:
    where = prefix.rstrip(".") or "config"
    if not isinstance(data, dict):
        raise ShieldkitError(f"config key {where!r} must be an object")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ShieldkitError(f"unknown config key {prefix + unknown[0]!r}")
    values: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = _from_dict(typing.cast(type, hint), value, f"{prefix}{name}.")
        elif isinstance(value, list):
            values[name] = tuple(value)
        else:
            values[name] = value
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ShieldkitError(f"bad config {where}: {exc}") from None


def _parse_bool(text: str) -> bool:
    low = text.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{text!r} is not a boolean (true/false)")


def _parse_value(text: str, hint: Any) -> Any:
    """Parse ``text`` as type ``hint`` (int, float, bool, str, tuple[int, ...], X | None)."""
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        args = typing.get_args(hint)
        if type(None) in args and text.strip().lower() in ("none", "null"):
            return None
        rest = [a for a in args if a is not type(None)]
        return _parse_value(text, rest[0])
    if origin is tuple:
        inner = typing.get_args(hint)[0]
        parts = [p for p in text.strip().strip("()[]").split(",") if p.strip()]
        return tuple(_parse_value(p, inner) for p in parts)
    if hint is bool:
        return _parse_bool(text)
    if hint is int:
        return int(text.strip())
    if hint is float:
        return float(text.strip())
    if hint is str:
        return text
    raise ValueError(f"cannot set a field of type {hint}")


def _set_env_field(config: TrainConfig, name: str, text: str, full: str) -> TrainConfig:
    """``env.FIELD=VALUE``: parse VALUE as that field of the domain's environment config and
    record it in ``TrainConfig.env_config`` (validated by TrainConfig itself)."""
    env_class = ENV_SPECS[config.env].config_class
    hints = typing.get_type_hints(env_class)
    if name not in hints or name == "horizon":
        known = ", ".join(sorted(set(hints) - {"horizon"}))
        hint = " (the episode length is --set horizon=N)" if name == "horizon" else ""
        raise ShieldkitError(f"unknown config key {full!r}: {env_class.__name__} has {known}{hint}")
    try:
        value = _parse_value(text, hints[name])
    except ValueError as exc:
        raise ShieldkitError(f"bad value for {full}: {exc}") from None
    return dataclasses.replace(config, env_config={**config.env_config, name: value})


def _set_path(config: Any, path: list[str], text: str, full: str) -> Any:
    if isinstance(config, TrainConfig) and path[0] == "env" and len(path) > 1:
        if len(path) > 2:
            raise ShieldkitError(f"unknown config key {full!r}: env.FIELD has no subfields")
        return _set_env_field(config, path[1], text, full)
    hints = typing.get_type_hints(type(config))
    names = [f.name for f in dataclasses.fields(config)]
    name = path[0]
    if name not in names:
        where = type(config).__name__
        raise ShieldkitError(f"unknown config key {full!r}: {where} has {', '.join(names)}")
    current = getattr(config, name)
    if dataclasses.is_dataclass(current):
        if len(path) == 1:
            raise ShieldkitError(f"config key {full!r} is a group; set one of its fields")
        return dataclasses.replace(config, **{name: _set_path(current, path[1:], text, full)})
    if len(path) > 1:
        raise ShieldkitError(f"unknown config key {full!r}: {name} has no fields")
    try:
        value = _parse_value(text, hints[name])
    except ValueError as exc:
        raise ShieldkitError(f"bad value for {full}: {exc}") from None
    return dataclasses.replace(config, **{name: value})


def apply_overrides(config: TrainConfig, overrides: list[str]) -> TrainConfig:
    """Apply ``KEY=VALUE`` strings in order; nested keys are dotted (``mappo.lr=3e-4``), and a
    key of an older config (``shield.hidden``) means its new place (``MOVED_CONFIG_KEYS``).

    Raises ShieldkitError for a malformed item, an unknown key (listing the known ones), a
    value of the wrong type, or a value the config rejects.
    """
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ShieldkitError(f"--set expects KEY=VALUE, got {item!r}")
        key = key.strip()
        config = _set_path(config, MOVED_CONFIG_KEYS.get(key, key).split("."), text, key)
    return config
