"""A shield evaluated on gridworld states, and the allowed unsafe agent pairs of those states.

``evaluate_shield`` computes F_i(s, a_i) on every state of a layout (or on given states), in
the dtype the shield is deployed in, and H_i(s) = {a_i : F_i(s, a_i) > t}. ``pair_violations``
and ``violation_arrays`` find the allowed unsafe action pairs of agent pairs with the
simulator's own ``pair_unsafe_tables``; ``verify.exhaustive`` says why pairs decide
constraint (1). The exhaustive, streaming and z3 checks, repair and the cegis search all
start from here.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from shieldkit.envs.gridworld import (
    NUM_ACTIONS,
    Layout,
    check_agents,
    encode_obs,
    enumerate_states,
    load_layout,
    obs_dim,
    pair_unsafe_tables,
    unsafe,
)
from shieldkit.errors import ShieldkitError
from shieldkit.shield_meta import Shield, fit_problems


@dataclass(frozen=True)
class ShieldEvaluation:
    """A shield evaluated on a set of gridworld states (normally all of them)."""

    layout: Layout
    """The layout."""
    agents: int
    """K."""
    states: np.ndarray
    """int ``[N, K, 2]`` positions."""
    safety: np.ndarray
    """float32 ``[N, K, A]``: F_i(s, a_i) as the shield computes it."""
    allowed: np.ndarray
    """bool ``[N, K, A]``: H_i(s) = {a_i : F_i(s, a_i) > t}."""
    threshold: float
    """t."""
    freeze_on_goal: bool
    """Whether an agent on its goal ignores its actions (the env config of the shield)."""
    seconds: float
    """Time to enumerate the states and evaluate the shield."""
    env_config: dict[str, object] = field(default_factory=dict)
    """The shield's recorded environment config."""
    error_bound: np.ndarray | None = None
    """float64 ``[N, K, A]``: how far any float32 evaluation of F_i may lie from ``safety``
    (``verify.numerics.safety_error_bound``; 0 where the shield decides exactly); None: the
    shield's arithmetic is not modelled."""


def shield_layout(shield: Shield) -> Layout:
    """The gridworld layout a shield was made for (its recorded grid text first).

    Raises ShieldkitError when the shield is not a gridworld shield or its layout is unknown.
    """
    layout = getattr(shield, "layout", None)
    if isinstance(layout, Layout):
        return layout
    meta = shield.meta
    if meta.env_id != "gridworld":
        raise ShieldkitError(
            f"exhaustive and z3 verification need a gridworld shield; this shield is for "
            f"{meta.env_id!r} (Overcooked shields get a sampled audit)"
        )
    try:
        if meta.layout_text:
            return Layout.parse(meta.layout_text, meta.layout or "<recorded>")
        return load_layout(meta.layout or "")
    except ValueError as exc:
        raise ShieldkitError(f"shield layout: {exc}") from None


def check_shield_fits(shield: Shield, layout: Layout) -> None:
    """ShieldkitError unless the shield's metadata matches ``layout``'s gridworld."""
    meta = shield.meta
    problems = fit_problems(meta, env_id="gridworld", num_actions=NUM_ACTIONS)
    if not problems:
        try:
            check_agents(layout, meta.agents)
        except ValueError as exc:
            raise ShieldkitError(f"shield does not fit layout: {exc}") from None
        problems = fit_problems(meta, obs_dim=obs_dim(layout, meta.agents))
    if problems:
        raise ShieldkitError(
            f"shield does not fit layout {layout.name} with {meta.agents} agents: it is for "
            f"{'; '.join(problems)}"
        )


def evaluate_shield(
    shield: Shield,
    layout: Layout | None = None,
    states: np.ndarray | None = None,
    batch_size: int = 8192,
) -> ShieldEvaluation:
    """Evaluate ``shield`` on every state of its layout (or on ``states`` int ``[N, K, 2]``).

    One ``safety`` call per batch of ``batch_size`` states; H_i is taken as F_i > t, which
    is how ``LearnedShield.allowed`` and the table shield decide. Every entry also gets its
    float error bound (``ShieldEvaluation.error_bound``).
    """
    from shieldkit.verify.numerics import safety_error_bound

    start = time.perf_counter()
    lay = layout if layout is not None else shield_layout(shield)
    check_shield_fits(shield, lay)
    k = shield.meta.agents
    pos = enumerate_states(lay, k) if states is None else np.asarray(states, dtype=np.int64)
    t = float(shield.meta.threshold)
    safety = np.empty((len(pos), k, NUM_ACTIONS), dtype=np.float32)
    bound: np.ndarray | None = np.empty((len(pos), k, NUM_ACTIONS), dtype=np.float64)
    for lo in range(0, len(pos), batch_size):
        chunk = pos[lo : lo + batch_size]
        obs = encode_obs(lay, chunk)
        out = np.asarray(shield.safety(obs))
        if out.shape != (len(chunk), k, NUM_ACTIONS):
            raise ShieldkitError(
                f"shield.safety returned shape {list(out.shape)}, expected "
                f"{[len(chunk), k, NUM_ACTIONS]}"
            )
        safety[lo : lo + batch_size] = out
        part = safety_error_bound(shield, obs)
        if part is None or bound is None:
            bound = None
        else:
            bound[lo : lo + batch_size] = part
    freeze = bool(shield.meta.env_config.get("freeze_on_goal", True))
    return ShieldEvaluation(
        layout=lay,
        agents=k,
        states=pos,
        safety=safety,
        allowed=safety > t,
        threshold=t,
        freeze_on_goal=freeze,
        seconds=time.perf_counter() - start,
        env_config=dict(shield.meta.env_config),
        error_bound=bound,
    )


def pair_violations(
    layout: Layout, states: np.ndarray, allowed: np.ndarray, freeze_on_goal: bool = True
) -> np.ndarray:
    """Allowed unsafe individual-action pairs: bool ``[N, K, K, A, A]`` (only i < j set).

    ``states`` int ``[N, K, 2]``, ``allowed`` bool ``[N, K, A]``. Entry ``[n, i, j, a, b]``:
    a in H_i, b in H_j, and (a, b) is unsafe for agents i and j in state n.
    """
    same, swap = pair_unsafe_tables(layout, states, freeze_on_goal)
    both = allowed[:, :, None, :, None] & allowed[:, None, :, None, :]
    k = states.shape[1]
    upper = np.triu(np.ones((k, k), dtype=bool), 1)[None, :, :, None, None]
    return (same | swap) & both & upper


def violation_arrays(
    layout: Layout, pos: np.ndarray, allowed: np.ndarray, freeze: bool
) -> dict[str, np.ndarray]:
    """Every allowed unsafe pair of the states ``pos`` int ``[M, K, 2]`` (allowed bool
    ``[M, K, A]``) as arrays, in order of state, i, j, a_i, a_j: ``state`` [V] (row of
    ``pos``), ``i``, ``j``, ``a_i``, ``a_j`` [V], ``joint`` [V, K] (the pair's actions, the
    other agents on their first allowed action), ``kind`` [V] (0 same_cell, 1 swap).

    States with an empty set are skipped (their product is empty); every completed joint
    action is re-checked with the simulator's ``unsafe``.
    """
    k = pos.shape[1] if pos.ndim == 3 else 0
    if not len(pos):
        z = np.zeros(0, dtype=np.int64)
        return {
            "state": z, "i": z, "j": z, "a_i": z, "a_j": z,
            "joint": np.zeros((0, k), dtype=np.int64), "kind": z,
        }  # fmt: skip
    same, swap = pair_unsafe_tables(layout, pos, freeze)
    both = allowed[:, :, None, :, None] & allowed[:, None, :, None, :]
    upper = np.triu(np.ones((k, k), dtype=bool), 1)[None, :, :, None, None]
    nonempty: np.ndarray = np.asarray(allowed.any(axis=-1).all(axis=-1))[:, None, None, None, None]
    hits = (same | swap) & both & upper & nonempty
    s, i, j, a_i, a_j = np.nonzero(hits)
    joint = allowed[s].argmax(axis=-1).astype(np.int64)
    rows = np.arange(len(s))
    joint[rows, i] = a_i
    joint[rows, j] = a_j
    res = unsafe(layout, pos[s], joint, freeze)
    if not res.unsafe.all():
        bad = int(np.flatnonzero(~res.unsafe)[0])
        raise AssertionError(
            f"pairwise check and unsafe() disagree at {pos[s[bad]].tolist()}, {joint[bad].tolist()}"
        )
    kind = swap[s, i, j, a_i, a_j].astype(np.int64)
    return {"state": s, "i": i, "j": j, "a_i": a_i, "a_j": a_j, "joint": joint, "kind": kind}


def covers_all_states(ev: ShieldEvaluation) -> bool:
    """Whether ``ev`` holds every state of its layout: floor! / (floor - K)! of them."""
    floor = int((~ev.layout.walls).sum())
    return len(ev.states) == math.perm(floor, ev.agents)
