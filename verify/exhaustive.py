"""Exhaustive verification of a gridworld shield: every state, every joint action.

A finite gridworld has finitely many states (ordered placements of K agents on distinct floor
cells: 1,806 for ISR with K = 2, 74,046 with K = 3), so evaluating the shield on all of them,
in the dtype it is deployed in, and checking the allowed sets is a complete check of

- constraint (1): no joint action in H_1(s) x ... x H_K(s) is unsafe, and
- constraint (2): every H_i(s) is nonempty,

against the environment's own ground-truth predicate (``pair_unsafe_tables`` /
``unsafe`` of ``shieldkit.envs.gridworld``, the functions the simulator steps with).

Why checking agent *pairs* is exact (no enumeration of A^K joint actions per state):
U(s, a) is a disjunction over pairs (i, j) of "same next cell or swapped cells", and agent
i's next position depends only on s and its own action a_i (walls and goal freezing are per
agent). So when every H_k(s) is nonempty, some a in H_1 x ... x H_K is unsafe iff some pair
(i, j) has an unsafe (a_i, a_j) in H_i x H_j: given such a pair, complete a with any allowed
action of every other agent (possible because the sets are nonempty) and the disjunct for
(i, j) still holds; conversely an unsafe a has an unsafe pair by definition. When some
H_k(s) is empty the product is empty and constraint (1) holds vacuously in s (the state fails
constraint (2) instead). This costs K^2 * A^2 checks per state instead of A^K.

Also reported: conservativeness, the safe joint actions the shield blocks (counted by
enumerating the A^K joint actions per state in chunks: 125 per state for K = 3), and the
margin, the smallest |F_i(s, a_i) - t|: decisions that sit on the threshold can flip on other
hardware or batch sizes, so a small margin is worth knowing.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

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
from shieldkit.shield_io import Shield
from shieldkit.verify.liveness import LivenessFindings, check_liveness, liveness_summary
from shieldkit.verify.permissive import most_permissive_blocked
from shieldkit.verify.results import EmptySet, VerificationResult, Violation, positions_key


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


@dataclass(frozen=True)
class ExhaustiveFindings:
    """Per-state outcome of the exhaustive check."""

    violating: np.ndarray
    """bool ``[N]``: constraint (1) fails in state n."""
    empty: np.ndarray
    """bool ``[N, K]``: H_k(s_n) is empty."""
    violations: tuple[Violation, ...]
    """Every allowed unsafe joint action (K = 2) or agent pair (K >= 3)."""
    empty_sets: tuple[EmptySet, ...]
    """Every (state, agent) with an empty allowed set."""
    blocked_safe: int
    """Safe joint actions outside H_1 x ... x H_K, over all states."""
    safe_total: int
    """Safe joint actions, over all states."""
    margin: float | None
    """min |F - t| (None without states)."""
    liveness: LivenessFindings | None = None
    """Property (3), when every state was evaluated."""
    most_permissive: int | None = None
    """Safe joint actions the most permissive shield satisfying (1) and (2) blocks (K = 2)."""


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
    if meta.env_id != "gridworld":
        raise ShieldkitError(f"shield is for env {meta.env_id!r}, not 'gridworld'")
    try:
        check_agents(layout, meta.agents)
    except ValueError as exc:
        raise ShieldkitError(f"shield does not fit layout: {exc}") from None
    if meta.num_actions != NUM_ACTIONS:
        raise ShieldkitError(
            f"shield has {meta.num_actions} actions per agent, the gridworld has {NUM_ACTIONS}"
        )
    expected = obs_dim(layout, meta.agents)
    if meta.obs_dim != expected:
        raise ShieldkitError(
            f"shield observation size {meta.obs_dim} does not fit layout {layout.name} with "
            f"{meta.agents} agents (expected {expected})"
        )


def evaluate_shield(
    shield: Shield,
    layout: Layout | None = None,
    states: np.ndarray | None = None,
    batch_size: int = 8192,
) -> ShieldEvaluation:
    """Evaluate ``shield`` on every state of its layout (or on ``states`` int ``[N, K, 2]``).

    One ``safety`` call per batch of ``batch_size`` states; H_i is taken as F_i > t, which
    is how ``LearnedShield.allowed`` and the table shield decide.
    """
    start = time.perf_counter()
    lay = layout if layout is not None else shield_layout(shield)
    check_shield_fits(shield, lay)
    k = shield.meta.agents
    pos = enumerate_states(lay, k) if states is None else np.asarray(states, dtype=np.int64)
    t = float(shield.meta.threshold)
    safety = np.empty((len(pos), k, NUM_ACTIONS), dtype=np.float32)
    for lo in range(0, len(pos), batch_size):
        chunk = pos[lo : lo + batch_size]
        out = np.asarray(shield.safety(encode_obs(lay, chunk)))
        if out.shape != (len(chunk), k, NUM_ACTIONS):
            raise ShieldkitError(
                f"shield.safety returned shape {list(out.shape)}, expected "
                f"{[len(chunk), k, NUM_ACTIONS]}"
            )
        safety[lo : lo + batch_size] = out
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


def all_violations(
    layout: Layout, pos: np.ndarray, allowed: np.ndarray, freeze: bool
) -> list[Violation]:
    """Every allowed unsafe pair of the states ``pos`` int ``[M, K, 2]`` (allowed bool
    ``[M, K, A]``), in order of state, i, j, a_i, a_j.

    K = 2: one Violation per allowed unsafe joint action. K >= 3: one per allowed unsafe agent
    pair and pair of actions, the other agents completed with their first allowed action
    (states with an empty set are skipped: their product is empty). The kind is the pair's;
    every completed joint action is re-checked with the simulator's ``unsafe``.
    """
    if not len(pos):
        return []
    va = violation_arrays(layout, pos, allowed, freeze)
    keys = [positions_key(p) for p in pos]
    names = ("same_cell", "swap")
    return [
        Violation(
            keys[int(n)],
            tuple(int(a) for a in ja),
            names[int(kd)],
            (int(ii), int(jj)),
            (int(ai), int(aj)),
        )
        for n, ja, kd, ii, jj, ai, aj in zip(
            va["state"], va["joint"], va["kind"], va["i"], va["j"], va["a_i"], va["a_j"]
        )
    ]


def joint_action_counts(
    layout: Layout,
    states: np.ndarray,
    allowed: np.ndarray,
    freeze_on_goal: bool = True,
    chunk_cells: int = 4_000_000,
) -> tuple[int, int, int]:
    """(safe joint actions, safe ones the shield blocks, allowed unsafe ones) over all states.

    Enumerates the A^K joint actions of each state, ``chunk_cells`` (state, joint action)
    entries at a time; the unsafe table of a joint action is the OR of its pairs' tables.
    The third count is a full-enumeration cross-check of the pairwise constraint (1) test.
    """
    n, k = states.shape[:2]
    per_state = NUM_ACTIONS**k
    step = max(1, chunk_cells // per_state)
    safe_total = blocked = allowed_unsafe = 0
    for lo in range(0, n, step):
        pos, al = states[lo : lo + step], allowed[lo : lo + step]
        same, swap = pair_unsafe_tables(layout, pos, freeze_on_goal)
        bad = same | swap
        m = len(pos)
        shape = (m,) + (NUM_ACTIONS,) * k
        joint_unsafe = np.zeros(shape, dtype=bool)
        joint_allowed = np.ones(shape, dtype=bool)
        for i in range(k):
            view = [m] + [1] * k
            view[1 + i] = NUM_ACTIONS
            joint_allowed &= al[:, i].reshape(view)
            for j in range(i + 1, k):
                view = [m] + [1] * k
                view[1 + i], view[1 + j] = NUM_ACTIONS, NUM_ACTIONS
                joint_unsafe |= bad[:, i, j].reshape(view)
        safe = ~joint_unsafe
        safe_total += int(safe.sum())
        blocked += int((safe & ~joint_allowed).sum())
        allowed_unsafe += int((joint_unsafe & joint_allowed).sum())
    return safe_total, blocked, allowed_unsafe


def check_evaluation(ev: ShieldEvaluation, chunk: int = 8192) -> ExhaustiveFindings:
    """Constraints (1) and (2), liveness (3), conservativeness and margin of an evaluation.

    Liveness and the most permissive bound need every state of the layout; on a subset of the
    states (``evaluate_shield(..., states=...)``) they are None.
    """
    n = ev.states.shape[0]
    violating = np.zeros(n, dtype=bool)
    empty: np.ndarray = ~np.any(ev.allowed, axis=-1)
    violations: list[Violation] = []
    for lo in range(0, n, chunk):
        pos, al = ev.states[lo : lo + chunk], ev.allowed[lo : lo + chunk]
        pairs = pair_violations(ev.layout, pos, al, ev.freeze_on_goal)
        hit = pairs.reshape(len(pos), -1).any(axis=1) & ~empty[lo : lo + chunk].any(axis=1)
        violating[lo : lo + chunk] = hit
        if hit.any():
            violations += all_violations(ev.layout, pos[hit], al[hit], ev.freeze_on_goal)
    empty_sets = tuple(EmptySet(positions_key(ev.states[s]), int(a)) for s, a in np.argwhere(empty))
    safe_total, blocked, _ = joint_action_counts(
        ev.layout, ev.states, ev.allowed, ev.freeze_on_goal
    )
    margin = float(np.abs(ev.safety.astype(np.float64) - ev.threshold).min()) if n else None
    complete = covers_all_states(ev)
    liveness = check_liveness(ev) if complete else None
    permissive = None
    if complete and ev.agents == 2:
        permissive, _ = most_permissive_blocked(ev.layout, ev.states, ev.freeze_on_goal)
    return ExhaustiveFindings(
        violating=violating,
        empty=empty,
        violations=tuple(violations),
        empty_sets=empty_sets,
        blocked_safe=blocked,
        safe_total=safe_total,
        margin=margin,
        liveness=liveness,
        most_permissive=permissive,
    )


def covers_all_states(ev: ShieldEvaluation) -> bool:
    """Whether ``ev`` holds every state of its layout: floor! / (floor - K)! of them."""
    floor = int((~ev.layout.walls).sum())
    return len(ev.states) == math.perm(floor, ev.agents)


def build_result(
    ev: ShieldEvaluation,
    findings: ExhaustiveFindings,
    method: str,
    seconds: float,
    *,
    violations: tuple[Violation, ...] | None = None,
    empty: tuple[EmptySet, ...] | None = None,
    extra: dict[str, Any] | None = None,
) -> VerificationResult:
    """The VerificationResult of a check of every state (exhaustive, z3 or both).

    ``violations`` / ``empty`` replace the exhaustive check's own (z3's, for ``method="z3"``);
    liveness, conservativeness and margin always come from the evaluation itself.
    """
    n = len(ev.states)
    frac = findings.blocked_safe / findings.safe_total if findings.safe_total else 0.0
    live = None if findings.liveness is None else liveness_summary(ev, findings.liveness)
    return VerificationResult(
        env="gridworld",
        layout=ev.layout.name,
        agents=ev.agents,
        method=method,
        states_checked=n,
        joint_actions_checked=n * NUM_ACTIONS**ev.agents,
        seconds=seconds,
        violations=findings.violations if violations is None else violations,
        empty=findings.empty_sets if empty is None else empty,
        conservativeness_count=findings.blocked_safe,
        conservativeness_fraction=frac,
        margin=findings.margin,
        liveness=live,
        most_permissive_count=findings.most_permissive,
        safe_joint_actions=findings.safe_total,
        extra={
            "evaluation": ev,
            "findings": findings,
            "evaluation_seconds": ev.seconds,
            **(extra or {}),
        },
    )


def verify_exhaustive(
    shield: Shield,
    layout: Layout | None = None,
    *,
    evaluation: ShieldEvaluation | None = None,
    options: Any = None,
) -> VerificationResult:
    """Check (1), (2) and (3) of ``shield`` on every state of its gridworld layout.

    ``layout`` defaults to the shield's own (``shield_layout``). Without ``evaluation`` the
    check streams over the states in chunks (``verify.streaming``, ``options``: its
    ``StreamOptions``); for at most one chunk of states ``result.extra["evaluation"]`` holds
    the ``ShieldEvaluation``, as before. Pass ``evaluation`` to check a materialised
    evaluation in one pass (the ``seconds`` then count only the check; ``extra`` also holds
    the ``ExhaustiveFindings``). Both give the same result.
    """
    start = time.perf_counter()
    if evaluation is None:
        from shieldkit.verify.streaming import verify_streaming

        return verify_streaming(shield, options, layout)
    findings = check_evaluation(evaluation)
    return build_result(evaluation, findings, "exhaustive", time.perf_counter() - start)
