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

Also reported: conservativeness, the safe joint actions the shield blocks (counted exactly
agent by agent, ``verify.statespace.safe_box_counts``), and the margin, the smallest
|F_i(s, a_i) - t|: decisions that sit on the threshold can flip on other hardware or batch
sizes, so a small margin is worth knowing.

One engine does the work: ``verify.streaming`` classifies chunks of states
(``classify_chunk``) and decides liveness over the implicit state graph. ``verify_exhaustive``
streams over the states; ``check_evaluation`` runs the same classifier and liveness search
on an evaluation held in memory (the z3 and both methods, repair, the cegis search).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from shieldkit.contract import DEFAULT_CHUNK_SIZE
from shieldkit.envs.gridworld import NUM_ACTIONS, Layout
from shieldkit.shield_meta import Shield
from shieldkit.verify.evaluation import (
    ShieldEvaluation,
    covers_all_states,
)
from shieldkit.verify.liveness import LivenessFindings, check_liveness, liveness_summary
from shieldkit.verify.numerics import ChunkNumerics, Numerics, reduce_numerics
from shieldkit.verify.results import EmptySet, VerificationResult, Violation
from shieldkit.verify.statespace import tables_for
from shieldkit.verify.streaming import (
    ChunkPlan,
    StreamOptions,
    bound_total,
    classify_chunk,
    empty_list,
    verify_streaming,
    violation_list,
)

__all__ = ["ExhaustiveFindings", "build_result", "check_evaluation", "verify_exhaustive"]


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
    """Safe joint actions the most permissive shield satisfying (1) and (2) blocks (every
    state evaluated, K <= ``verify.permissive.BOUND_MAX_AGENTS``; else None)."""
    numerics: Numerics | None = None
    """The float error bounds against the margins (``verify.numerics``)."""


def check_evaluation(ev: ShieldEvaluation, chunk: int = DEFAULT_CHUNK_SIZE) -> ExhaustiveFindings:
    """Constraints (1) and (2), liveness (3), conservativeness and margin of an evaluation:
    the streaming classifier (``verify.streaming.classify_chunk``) on ``chunk`` states at a
    time, and the implicit graph's liveness search.

    Liveness and the most permissive bound need every state of the layout; on a subset of the
    states (``evaluate_shield(..., states=...)``) they are None, and so is the bound for K >
    ``verify.permissive.BOUND_MAX_AGENTS``.
    """
    n, k = ev.states.shape[:2]
    complete = covers_all_states(ev)
    space, _ = tables_for(ev.layout, ev.agents, ev.freeze_on_goal)
    cells = space.floor_index(ev.states)
    plan = ChunkPlan(
        layout=ev.layout,
        agents=k,
        threshold=ev.threshold,
        freeze_on_goal=ev.freeze_on_goal,
        count=n,
        chunk_size=chunk,
        max_listed=None,
        want_jsonl=False,
        keep_evaluation=False,
        bound=complete,
    )
    violating = np.zeros(n, dtype=bool)
    violations: list[Violation] = []
    empty_sets: list[EmptySet] = []
    totals = {"safe_total": 0, "blocked": 0}
    bounds: list[int] = []
    margin: float | None = None
    parts: list[ChunkNumerics] = []
    eb = ev.error_bound
    for lo, hi in plan.ranges():
        res, violating[lo:hi] = classify_chunk(
            plan, cells[lo:hi], ev.safety[lo:hi], ev.allowed[lo:hi], lo,
            None if eb is None else eb[lo:hi],
        )  # fmt: skip
        if res.numerics is not None:
            parts.append(res.numerics)
        violations += violation_list(res.violations, ev.states[res.violations["state"]])
        empty_sets += empty_list(res.empty, ev.states[res.empty[:, 0]])
        for key in totals:
            totals[key] += res.counts[key]
        margin = res.margin if margin is None else min(margin, res.margin)
        bounds.append(res.counts["most_permissive"])
    return ExhaustiveFindings(
        violating=violating,
        empty=~np.any(ev.allowed, axis=-1),
        violations=tuple(violations),
        empty_sets=tuple(empty_sets),
        blocked_safe=totals["blocked"],
        safe_total=totals["safe_total"],
        margin=margin,
        liveness=check_liveness(ev) if complete else None,
        most_permissive=bound_total(bounds),
        numerics=reduce_numerics(parts, lambda rows: ev.states[rows]),
    )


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
        numerics=findings.numerics,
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
    options: StreamOptions | None = None,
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
        return verify_streaming(shield, options, layout)
    findings = check_evaluation(evaluation)
    return build_result(evaluation, findings, "exhaustive", time.perf_counter() - start)
