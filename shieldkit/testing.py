"""Contract checks, shipped with the package: ``check_vec_env`` and ``check_shield``.

The way PettingZoo ships ``parallel_api_test`` and Gymnasium ``check_env``: a user who writes
an environment for the trainer, or a shield for the wrapper and the verifier, runs these to find
out whether it keeps the contract the rest of shieldkit relies on. Each raises ``AssertionError``
with one sentence naming the broken rule, and returns None when everything holds.

``check_vec_env`` (the ``VecEnv`` contract of ``shieldkit.envs.base``): shapes and dtypes of
``reset`` / ``step`` / ``state``; same-step auto-reset (``final_obs`` / ``final_state`` of an
environment that goes on are its returned observation and state; the horizon truncates);
``info["unsafe"]`` equal to the environment's ground-truth predicate on the state before the
step; seeding (the same seed and actions give the same trajectory); bad actions refused.

``check_shield`` (the ``Shield`` protocol of ``shieldkit.shield_meta``): ``safety`` float32
``[B, K, A]`` in [0, 1], ``allowed`` equal to ``safety > threshold``, decisions that do not
depend on the batch they are evaluated in, and metadata (and, given a path, the file) that
survive a round trip.

Neither imports torch; a learned shield brings it along.
"""

from __future__ import annotations

import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.envs.base import VecEnv
from shieldkit.shield_meta import Shield, ShieldMeta

UnsafeFn = Callable[[Any, np.ndarray], np.ndarray]
"""``(env, joint actions [B, K]) -> bool [B]``: whether each joint action is unsafe in the
env's current state (called before ``step``)."""

BATCH_TOLERANCE = 1e-4
"""|F_i - t| below which ``check_shield`` does not compare decisions across batches: learned
shields give batch-size-dependent float32 rounding (about 3e-7), which may flip a decision
that close to the threshold without breaking any contract."""


def ground_truth_unsafe(env: Any, actions: np.ndarray) -> np.ndarray:
    """The ground-truth ``unsafe`` of shieldkit's own environments (gridworld, Overcooked,
    fleet), on the state before the step: bool ``[B]``. TypeError for another environment
    (pass ``unsafe_fn`` instead)."""
    from shieldkit.envs import fleet, gridworld, overcooked

    if isinstance(env, gridworld.GridworldVecEnv):
        return gridworld.unsafe(
            env.layout, env.positions, actions, env.config.freeze_on_goal
        ).unsafe
    if isinstance(env, overcooked.OvercookedVecEnv):
        return overcooked.unsafe(env.layout, env.get_states(), actions)
    if isinstance(env, fleet.FleetVecEnv):
        return fleet.unsafe(env.positions, actions, env.frozen, env.grid.walls).unsafe
    raise TypeError(
        f"no ground-truth unsafe predicate known for {type(env).__name__}; pass unsafe_fn"
    )


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise AssertionError(message)


def _check_array(value: Any, shape: tuple[int, ...], kinds: str, name: str) -> np.ndarray:
    _check(isinstance(value, np.ndarray), f"{name} must be a numpy array, got {type(value)}")
    _check(value.shape == shape, f"{name} must have shape {shape}, got {value.shape}")
    _check(value.dtype.kind in kinds, f"{name} has dtype {value.dtype}, expected kind {kinds!r}")
    return np.asarray(value)


def _rollout(
    env: VecEnv, seed: int, steps: int, unsafe_fn: UnsafeFn | None
) -> list[tuple[np.ndarray, ...]]:
    """Random play from ``reset(seed)``, checking every step; the trajectory for comparison."""
    b, k, a = env.num_envs, env.num_agents, env.num_actions
    obs_shape = (b, k, env.obs_dim)
    obs, info = env.reset(seed=seed)
    obs = _check_array(obs, obs_shape, "u", "reset()'s obs")
    _check(isinstance(info, dict), "reset() must return (obs, info) with info a dict")
    rng = np.random.default_rng(seed)
    length = np.zeros(b, dtype=np.int64)
    trajectory: list[tuple[np.ndarray, ...]] = [(obs.copy(),)]
    for _ in range(steps):
        actions = rng.integers(0, a, size=(b, k))
        expected_unsafe = None if unsafe_fn is None else np.asarray(unsafe_fn(env, actions))
        obs, reward, terminated, truncated, info = env.step(actions)
        obs = _check_array(obs, obs_shape, "u", "step()'s obs")
        reward = _check_array(reward, (b,), "f", "reward")
        terminated = _check_array(terminated, (b,), "b", "terminated")
        truncated = _check_array(truncated, (b,), "b", "truncated")
        _check(bool(np.isfinite(reward).all()), "rewards must be finite")
        for key in ("unsafe", "final_obs", "final_state"):
            _check(key in info, f"step()'s info must hold {key!r}")
        unsafe = _check_array(info["unsafe"], (b,), "b", 'info["unsafe"]')
        final_obs = _check_array(info["final_obs"], obs_shape, "u", 'info["final_obs"]')
        final_state = _check_array(
            info["final_state"], (b, env.state_dim), "u", 'info["final_state"]'
        )
        state = _check_array(env.state(), (b, env.state_dim), "u", "state()")
        if expected_unsafe is not None:
            _check(
                np.array_equal(unsafe, expected_unsafe.astype(bool)),
                'info["unsafe"] must equal the ground-truth unsafe predicate of the state '
                f"before the step (differs in envs {np.flatnonzero(unsafe != expected_unsafe)})",
            )
        done = terminated | truncated
        going = ~done
        _check(
            np.array_equal(final_obs[going], obs[going]),
            'info["final_obs"] of an environment that goes on must be its returned obs',
        )
        _check(
            np.array_equal(final_state[going], state[going]),
            'info["final_state"] of an environment that goes on must be its state()',
        )
        length += 1
        _check(
            bool(np.all(length <= env.horizon)),
            f"an episode ran past the horizon ({env.horizon}) without truncating",
        )
        _check(
            bool(np.all(truncated[length == env.horizon] | terminated[length == env.horizon])),
            "the horizon must truncate an episode that reaches it",
        )
        _check(
            not np.any(truncated & (length < env.horizon)),
            "an episode was truncated before the horizon",
        )
        length[done] = 0
        trajectory.append(
            (obs.copy(), reward.copy(), terminated.copy(), truncated.copy(), unsafe.copy())
        )
    return trajectory


def check_vec_env(
    env: VecEnv,
    *,
    seed: int = 0,
    steps: int = 300,
    unsafe_fn: UnsafeFn | str | None = "auto",
) -> None:
    """Check that ``env`` keeps the ``VecEnv`` contract (module docstring).

    ``steps`` random joint steps from ``reset(seed)``, twice, must give identical
    trajectories. ``unsafe_fn``: the ground truth that ``info["unsafe"]`` must equal;
    ``"auto"`` uses ``ground_truth_unsafe`` for shieldkit's environments and skips the
    comparison for others; None skips it. Raises AssertionError naming the broken rule.
    """
    _check(isinstance(env, VecEnv), f"{type(env).__name__} does not implement VecEnv")
    for name in ("num_envs", "num_agents", "num_actions", "obs_dim", "state_dim", "horizon"):
        value = getattr(env, name)
        _check(isinstance(value, int) and value > 0, f"env.{name} must be a positive int")
    fn: UnsafeFn | None
    if unsafe_fn == "auto":
        try:
            ground_truth_unsafe(env, np.zeros((env.num_envs, env.num_agents), dtype=np.int64))
            fn = ground_truth_unsafe
        except TypeError:
            fn = None
    else:
        fn = unsafe_fn if callable(unsafe_fn) else None
    first = _rollout(env, seed, steps, fn)
    second = _rollout(env, seed, steps, fn)
    for t, (x, y) in enumerate(zip(first, second)):
        _check(
            all(np.array_equal(p, q) for p, q in zip(x, y)),
            f"reset(seed={seed}) and the same actions gave another trajectory at step {t}",
        )
    b, k, a = env.num_envs, env.num_agents, env.num_actions
    env.reset(seed=seed)
    for bad, why in (
        (np.zeros((b, k + 1), dtype=np.int64), "a joint action of the wrong shape"),
        (np.full((b, k), a, dtype=np.int64), "an action out of range"),
        (np.full((b, k), -1, dtype=np.int64), "a negative action"),
        (np.full((b, k), 0.5), "a non-integer action"),
    ):
        try:
            env.step(bad)
        except ValueError:
            continue
        raise AssertionError(f"step() must raise ValueError for {why}")
    picture = env.render(0)
    _check(
        isinstance(picture, np.ndarray)
        and picture.ndim == 3
        and picture.shape[2] == 3
        and picture.dtype == np.uint8,
        "render() must return an RGB picture uint8 [H, W, 3]",
    )


def _meta_round_trip(meta: ShieldMeta) -> None:
    """A learned shield's metadata through its JSON (a table's goes through its file)."""
    from shieldkit.shield_meta import SHIELD_FORMAT

    if meta.format != SHIELD_FORMAT:
        return
    again = ShieldMeta.from_json(meta.to_json())
    _check(again == meta, "the shield's metadata must survive ShieldMeta.to_json / from_json")


def check_shield(
    shield: Shield,
    obs: np.ndarray,
    *,
    path: str | Path | None = None,
    normalized: bool | None = None,
) -> None:
    """Check that ``shield`` keeps the ``Shield`` protocol on observations ``obs``
    ``[B, K, obs_dim]`` (module docstring).

    ``path``: a file to save the shield to and load it back from (learned shields through
    ``shieldkit.shield_io``, tables through their ``save``); None: a temporary file, when the
    shield can be saved. ``normalized``: whether max_a F_i(s, a) must be exactly 1 (the
    paper's normalization, learned shields without exceptions); None decides by the shield's
    format. Raises AssertionError naming the broken rule.
    """
    from shieldkit.shield_meta import SHIELD_FORMAT

    _check(isinstance(shield, Shield), f"{type(shield).__name__} does not implement Shield")
    meta = shield.meta
    _check(isinstance(meta, ShieldMeta), "shield.meta must be a ShieldMeta")
    b = len(obs)
    shape = (b, meta.agents, meta.num_actions)
    safety = _check_array(np.asarray(shield.safety(obs)), shape, "f", "safety(obs)")
    _check(safety.dtype == np.float32, f"safety(obs) must be float32, got {safety.dtype}")
    _check(bool(np.isfinite(safety).all()), "safety(obs) must be finite")
    _check(bool(((safety >= 0) & (safety <= 1)).all()), "safety(obs) must lie in [0, 1]")
    allowed = _check_array(np.asarray(shield.allowed(obs)), shape, "b", "allowed(obs)")
    _check(
        np.array_equal(allowed, safety > meta.threshold),
        "allowed(obs) must equal safety(obs) > meta.threshold",
    )
    if normalized is None:
        # Only the paper's networks normalize; an exception table overrides with 0 / 1.
        learned = sys.modules.get("shieldkit.shield")
        normalized = (
            learned is not None
            and isinstance(shield, learned.LearnedShield)
            and meta.format == SHIELD_FORMAT
        )
    if normalized:
        _check(
            bool(np.all(safety.max(axis=2) == 1.0)),
            "max_a F_i(s, a) must be exactly 1 (the normalization POSACT / max POSACT)",
        )
    clear = np.abs(safety - meta.threshold) > BATCH_TOLERANCE
    singles = np.concatenate([np.asarray(shield.allowed(obs[i : i + 1])) for i in range(b)])
    _check(
        np.array_equal(singles[clear], allowed[clear]),
        "allowed() must not depend on the batch a state is evaluated in",
    )
    _meta_round_trip(meta)
    _check_file_round_trip(shield, obs, allowed, path)


def _check_file_round_trip(
    shield: Shield, obs: np.ndarray, allowed: np.ndarray, path: str | Path | None
) -> None:
    """Save, load, compare metadata and decisions (skipped for a shield that cannot be saved)."""
    from shieldkit.shield_io import load_shield, save_shield

    def save(target: Path) -> bool:
        own = getattr(shield, "save", None)
        if callable(own):
            own(target)
            return True
        try:
            save_shield(shield, target)  # type: ignore[arg-type]
        except (TypeError, AttributeError):
            return False
        return True

    with tempfile.TemporaryDirectory() as tmp:
        suffix = ".json" if callable(getattr(shield, "save", None)) else ".safetensors"
        target = Path(path) if path is not None else Path(tmp) / f"shield{suffix}"
        if not save(target):
            return
        again = load_shield(target)
    _check(
        again.meta == shield.meta,
        f"the metadata of the shield loaded back from {target.name} differs from the original",
    )
    clear = np.abs(np.asarray(shield.safety(obs)) - shield.meta.threshold) > BATCH_TOLERANCE
    _check(
        np.array_equal(np.asarray(again.allowed(obs))[clear], allowed[clear]),
        f"the shield loaded back from {target.name} allows other actions than the original",
    )
