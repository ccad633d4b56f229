"""The verification result and its JSON form (``shieldkit verify --json``, docs/design.md).

JSON fields, exactly: ``env``, ``layout``, ``agents``, ``method``, ``states_checked``,
``joint_actions_checked``, ``seconds``, ``constraint1: {holds, violations: [{positions,
joint_action, kind}]}``, ``constraint2: {holds, empty: [{positions, agent}]}``, ``agreement``,
``conservativeness: {count, fraction, most_permissive}``, ``margin``, ``float_error_bound``,
``numerics: {holds, model, float_error_bound, min_slack, within_error, margin_at, bound_at,
slack_at}``, ``liveness: {holds, deadlocked: [{positions}], map_deadlocked: [{positions}],
live_states, goal}``.

``float_error_bound`` is the largest bound on how far any float32 evaluation of F_i can lie
from the checked value (``verify.numerics``); ``numerics`` says where the margin, the bound
and the smallest |F_i - t| - bound_i are attained and how many decisions lie within their
bound of t (``within_error``: then the shield is not certified). Both are ``null`` where no
bound is computed (the Overcooked audits).

``constraint1.violations`` lists every allowed unsafe joint action for K = 2 and every allowed
unsafe *agent pair* for K >= 3 (``agents: [i, j]``, ``actions: [a_i, a_j]``, plus one completed
``joint_action``), never one witness per state. ``conservativeness.most_permissive`` is the
fewest safe joint actions that any decentralized shield satisfying (1) and (2) must block
(``{count, fraction}``, for K <= 4, ``verify.permissive.BOUND_MAX_AGENTS``, when every state
was checked; ``null`` where it is not computed). ``liveness`` is property (3):
from every state some sequence of allowed, safe joint actions reaches every agent on its goal;
``deadlocked`` are the states where the shield breaks it, ``map_deadlocked`` those from which
no safe joint actions at all reach the goal (the map's fault, not the shield's; they do not fail
the shield). It is ``null`` for sampled audits and for checks of a subset of the states.

``agreement`` is ``null`` unless the exhaustive check and a second engine ran (z3 for
``both``, Storm for ``storm``); then it is ``{agree, engine, states_compared, disagreements:
[{positions, check, exhaustive, z3}]}`` (the last key is the engine's name; Storm adds its own
``counts``: ``verify.storm.storm_counts``), where ``check``
names the constraint (``constraint1`` or ``constraint2``) on which they differ; Storm also
compares ``liveness``, ``map_liveness`` and ``distance`` (``verify.storm``).
Sampled audits (Overcooked) add nothing to these fields; their statistical statement is in
``method`` (``sampled``) and ``sampled`` (see :class:`SampledStats`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from shieldkit.envs.spec import ENV_SPECS
from shieldkit.verify.numerics import Numerics

Positions = tuple[tuple[int, int], ...]
"""A gridworld state: the (row, col) of agent 0, 1, ... ."""


@dataclass(frozen=True)
class Violation:
    """An allowed unsafe joint action (K = 2) or agent pair (K >= 3): constraint (1) fails.

    A state with several allowed unsafe pairs has one Violation for each.
    """

    positions: Positions
    """The state."""
    joint_action: tuple[int, ...]
    """An allowed joint action that is unsafe: the pair's two actions, the other agents (K >= 3)
    completed with their first allowed action."""
    kind: str
    """``same_cell`` or ``swap`` (of ``agents``' pair)."""
    agents: tuple[int, int] | None = None
    """The offending agent pair (i, j), i < j (None where the audit names no pair)."""
    actions: tuple[int, int] | None = None
    """The pair's actions (a_i, a_j)."""
    state: dict[str, Any] | None = None
    """The whole state where the audit cannot enumerate states (Overcooked: orientations,
    held objects, pots, counters, timestep, as ``OvercookedState`` fields), so that a row can
    be reproduced; None on gridworlds, where ``positions`` is the state."""

    def state_key(self) -> Any:
        """What identifies the state: the positions, and the whole state where recorded."""
        if self.state is None:
            return self.positions
        return (self.positions, json.dumps(self.state, sort_keys=True))

    def to_json(self) -> dict[str, Any]:
        """The docs/design.md form."""
        out: dict[str, Any] = {
            "positions": [list(p) for p in self.positions],
            "joint_action": list(self.joint_action),
            "kind": self.kind,
        }
        if self.agents is not None and self.actions is not None:
            out["agents"] = list(self.agents)
            out["actions"] = list(self.actions)
        if self.state is not None:
            out["state"] = self.state
        return out


@dataclass(frozen=True)
class EmptySet:
    """A state and agent whose allowed set H_i(s) is empty (constraint (2) fails)."""

    positions: Positions
    """The state."""
    agent: int
    """The agent i with H_i(s) empty."""

    def to_json(self) -> dict[str, Any]:
        """The docs/design.md form."""
        return {"positions": [list(p) for p in self.positions], "agent": self.agent}


@dataclass(frozen=True)
class Disagreement:
    """A state on which the exhaustive check and z3 answer differently (a bug either way)."""

    positions: Positions
    """The state."""
    check: str
    """``constraint1`` or ``constraint2``."""
    exhaustive: bool
    """Whether the exhaustive check found the constraint violated in this state."""
    z3: bool
    """Whether the second engine (z3, or Storm: ``engine``) found it violated here."""
    engine: str = "z3"
    """The second engine: ``z3`` (``--method both``) or ``storm``; its JSON key."""

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "positions": [list(p) for p in self.positions],
            "check": self.check,
            "exhaustive": self.exhaustive,
            self.engine: self.z3,
        }


@dataclass(frozen=True)
class Agreement:
    """How the exhaustive check and z3 compare (present only when both ran)."""

    states_compared: int
    """States both methods decided."""
    disagreements: tuple[Disagreement, ...] = ()
    """Every state where they differ."""
    engine: str = "z3"
    """The second engine beside the exhaustive one: ``z3`` or ``storm`` (``--method storm``)."""
    counts: dict[str, int] = field(default_factory=dict)
    """The second engine's own counts per property (Storm's: ``violating_states``,
    ``unsafe_joint_actions``, ``empty_sets``, ``deadlocked``, ``map_deadlocked``,
    ``live_states``); empty for z3."""

    @property
    def agree(self) -> bool:
        """True when there is no disagreement."""
        return not self.disagreements

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        out: dict[str, Any] = {
            "agree": self.agree,
            "engine": self.engine,
            "states_compared": self.states_compared,
            "disagreements": [d.to_json() for d in self.disagreements],
        }
        if self.counts:
            out["counts"] = dict(self.counts)
        return out


@dataclass(frozen=True)
class SampledStats:
    """The statistical statement of a sampled audit (not a proof)."""

    episodes: int
    """Rollout episodes that produced the visited states."""
    visited_states: int
    """Distinct states visited by the rollouts."""
    violation_rate_upper_bound: float | None
    """95% Clopper-Pearson upper bound on the violation rate under the sampled distribution,
    when no violation was found (None otherwise)."""
    confidence: float = 0.95
    """Confidence level of the bound."""
    rollout_policy: str = "uniformly random actions"
    """What chose the rollouts' actions: random actions, or a trained policy file (its path)
    restricted to the shield's allowed sets."""
    note: str = "statistical, not a proof"
    """What the numbers mean."""

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "episodes": self.episodes,
            "visited_states": self.visited_states,
            "violation_rate_upper_bound": self.violation_rate_upper_bound,
            "confidence": self.confidence,
            "rollout_policy": self.rollout_policy,
            "note": self.note,
        }


@dataclass(frozen=True)
class Liveness:
    """Property (3): from every state the agents can still all reach their goals.

    The graph has the enumerated states as nodes and an edge s -> s' for every joint action
    in H_1(s) x ... x H_K(s) that is safe and leads to s' (a collision ends the episode, so an
    unsafe joint action is no edge). A state is live when the goal configuration (every agent
    on its goal) is reachable from it. Computed by a backward search from the goal.
    """

    holds: bool
    """No state is deadlocked by the shield."""
    deadlocked: tuple[Positions, ...]
    """States from which the safe joint actions reach the goal, but the allowed ones do not."""
    map_deadlocked: tuple[Positions, ...] = ()
    """States from which no sequence of safe joint actions reaches the goal at all (a property
    of the map, e.g. a goal in a dead end that another agent's goal blocks); not the shield's
    fault and not counted against it."""
    live_states: int = 0
    """States from which the allowed safe joint actions reach the goal."""
    goal: Positions = ()
    """The goal configuration (agent i on goal i)."""
    seconds: float = 0.0
    """Time of the backward searches."""
    deadlocked_count: int | None = None
    """Exact number of states the shield deadlocks, when ``deadlocked`` lists only the first
    ones (None: ``deadlocked`` is complete)."""
    map_deadlocked_count: int | None = None
    """Exact number of states the map deadlocks, when ``map_deadlocked`` is cut short."""
    memory_bytes: int | None = None
    """Memory of the search's graph tables (the streaming check's implicit graph)."""

    @property
    def deadlocked_total(self) -> int:
        """States the shield deadlocks (exact, also when the list is cut short)."""
        return len(self.deadlocked) if self.deadlocked_count is None else self.deadlocked_count

    @property
    def map_deadlocked_total(self) -> int:
        """States the map deadlocks (exact)."""
        if self.map_deadlocked_count is None:
            return len(self.map_deadlocked)
        return self.map_deadlocked_count

    def to_json(self) -> dict[str, Any]:
        """JSON form (``deadlocked_count`` / ``map_deadlocked_count`` only where a list is
        cut short by ``--max-violations``)."""
        out: dict[str, Any] = {
            "holds": self.holds,
            "deadlocked": [{"positions": [list(p) for p in s]} for s in self.deadlocked],
            "map_deadlocked": [{"positions": [list(p) for p in s]} for s in self.map_deadlocked],
            "live_states": self.live_states,
            "goal": [list(p) for p in self.goal],
        }
        if self.deadlocked_total > len(self.deadlocked):
            out["deadlocked_count"] = self.deadlocked_total
        if self.map_deadlocked_total > len(self.map_deadlocked):
            out["map_deadlocked_count"] = self.map_deadlocked_total
        return out


@dataclass(frozen=True)
class VerificationResult:
    """Everything ``shieldkit verify`` reports about one shield."""

    env: str
    """Environment id (``gridworld``, ``overcooked``)."""
    layout: str
    """Layout name or path."""
    agents: int
    """K."""
    method: str
    """``exhaustive``, ``z3``, ``both`` or ``sampled``."""
    states_checked: int
    """States on which both constraints were decided."""
    joint_actions_checked: int
    """Joint actions classified (states x A^K: every joint action of every state is decided
    safe/unsafe and allowed/blocked, for constraint (1) and conservativeness)."""
    seconds: float
    """Wall-clock time of the check, shield evaluation included."""
    violations: tuple[Violation, ...]
    """Constraint (1) failures: every allowed unsafe joint action (K = 2) or agent pair."""
    empty: tuple[EmptySet, ...]
    """Constraint (2) failures, one per (state, agent)."""
    conservativeness_count: int
    """Safe joint actions that the shield blocks."""
    conservativeness_fraction: float
    """``conservativeness_count`` over all safe joint actions (0 when there are none)."""
    margin: float | None
    """Smallest |F_i(s, a_i) - t| over all states, agents and actions (None: no states)."""
    numerics: Numerics | None = None
    """The float error bounds of the checked entries against their |F_i - t|
    (``verify.numerics``; None where none is computed: the Overcooked audits)."""
    agreement: Agreement | None = None
    """Exhaustive vs z3 (``both``) or vs Storm (``storm``), when two engines ran."""
    liveness: Liveness | None = None
    """Property (3), when every state was enumerated (None for sampled audits)."""
    most_permissive_count: int | None = None
    """The fewest safe joint actions any decentralized shield satisfying (1) and (2) must
    block (per state, the largest H_1 x ... x H_K without an unsafe pair; for K <=
    ``verify.permissive.BOUND_MAX_AGENTS`` on every state, else None)."""
    safe_joint_actions: int = 0
    """Safe joint actions over all checked states (the denominator of the fractions)."""
    sampled: SampledStats | None = None
    """The statistical statement of a sampled audit."""
    violation_count: int | None = None
    """Exact number of constraint (1) failures when ``violations`` keeps only the first ones
    (``--max-violations``); None: ``violations`` is complete."""
    violating_state_count: int | None = None
    """Exact number of states with a constraint (1) failure (None: count ``violations``)."""
    violation_kinds: dict[str, int] | None = None
    """Exact failures per kind (``same_cell``, ``swap``; None: count ``violations``)."""
    empty_count: int | None = None
    """Exact number of empty allowed sets when ``empty`` keeps only the first ones."""
    position_audit: dict[str, Any] | None = None
    """The JSON of an Overcooked position-complete audit or bound propagation
    (``verify.positions``), None otherwise."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Timings of the parts and other details (not part of the JSON)."""

    @property
    def violations_total(self) -> int:
        """Constraint (1) failures, exact (also when ``violations`` is cut short)."""
        return len(self.violations) if self.violation_count is None else self.violation_count

    @property
    def empty_total(self) -> int:
        """Empty allowed sets, exact."""
        return len(self.empty) if self.empty_count is None else self.empty_count

    @property
    def kind_counts(self) -> dict[str, int]:
        """Constraint (1) failures per kind, exact."""
        if self.violation_kinds is not None:
            return dict(self.violation_kinds)
        out = {"same_cell": 0, "swap": 0}
        for v in self.violations:
            out[v.kind] = out.get(v.kind, 0) + 1
        return out

    @property
    def truncated(self) -> bool:
        """Whether some list of the result holds only the first of its entries."""
        live = self.liveness
        return (
            self.violations_total > len(self.violations)
            or self.empty_total > len(self.empty)
            or (
                live is not None
                and (
                    live.deadlocked_total > len(live.deadlocked)
                    or live.map_deadlocked_total > len(live.map_deadlocked)
                )
            )
        )

    @property
    def constraint1_holds(self) -> bool:
        """No allowed joint action is unsafe in any checked state."""
        return self.violations_total == 0

    @property
    def constraint2_holds(self) -> bool:
        """Every agent has a nonempty allowed set in every checked state."""
        return self.empty_total == 0

    @property
    def liveness_holds(self) -> bool:
        """Property (3) holds, or was not checked (sampled audits)."""
        return self.liveness is None or self.liveness.holds

    @property
    def numerics_holds(self) -> bool:
        """Every checked decision is farther from t than its float error bound (or no bound
        was computed)."""
        return self.numerics is None or self.numerics.holds

    @property
    def violating_states(self) -> int:
        """Distinct states with at least one allowed unsafe joint action (exact)."""
        if self.violating_state_count is not None:
            return self.violating_state_count
        return len({v.state_key() for v in self.violations})

    @property
    def holds(self) -> bool:
        """(1), (2) and, where checked, (3) hold, no decision lies within its float error bound
        of t, and, when both methods ran, they agree (and bound propagation, where it is the
        method, certified everything)."""
        agreed = self.agreement is None or self.agreement.agree
        if self.method == "ibp":
            ibp = (self.position_audit or {}).get("ibp") or {}
            agreed = agreed and ibp.get("uncertified", 1) == 0
        return (
            self.constraint1_holds
            and self.constraint2_holds
            and self.liveness_holds
            and self.numerics_holds
            and agreed
        )

    @property
    def certified(self) -> bool:
        """Every state enumerated, and (1), (2), (3) hold (the condition for a certificate)."""
        return (
            self.holds
            and self.liveness is not None
            and self.method in ("exhaustive", "z3", "both", "storm")
        )

    def listing_first(self, max_listed: int) -> VerificationResult:
        """This result with each list (violations, empty sets, deadlocked states) cut to its
        first ``max_listed`` entries and the exact counts kept (``--max-violations``), for the
        checks that collect every entry before listing (Overcooked audits, z3). The streaming
        exhaustive check cuts its lists itself, as it reduces its chunks."""
        if max_listed < 0:
            raise ValueError(f"max_listed must be 0 or more, got {max_listed}")
        cut = self
        if self.violations_total > max_listed:
            cut = replace(
                cut,
                violations=self.violations[:max_listed],
                violation_count=self.violations_total,
                violating_state_count=self.violating_states,
                violation_kinds=self.kind_counts,
            )
        if self.empty_total > max_listed:
            cut = replace(cut, empty=self.empty[:max_listed], empty_count=self.empty_total)
        live = self.liveness
        if live is not None:
            if live.deadlocked_total > max_listed:
                live = replace(
                    live,
                    deadlocked=live.deadlocked[:max_listed],
                    deadlocked_count=live.deadlocked_total,
                )
            if live.map_deadlocked_total > max_listed:
                live = replace(
                    live,
                    map_deadlocked=live.map_deadlocked[:max_listed],
                    map_deadlocked_count=live.map_deadlocked_total,
                )
            cut = replace(cut, liveness=live)
        return cut

    @property
    def most_permissive_fraction(self) -> float | None:
        """``most_permissive_count`` over all safe joint actions (None where not computed)."""
        if self.most_permissive_count is None:
            return None
        if not self.safe_joint_actions:
            return 0.0
        return self.most_permissive_count / self.safe_joint_actions

    def to_json(self) -> dict[str, Any]:
        """The verification JSON of docs/design.md."""
        out: dict[str, Any] = {
            "env": self.env,
            "layout": self.layout,
            "agents": self.agents,
            "method": self.method,
            "states_checked": self.states_checked,
            "joint_actions_checked": self.joint_actions_checked,
            "seconds": round(self.seconds, 6),
            "constraint1": {
                "holds": self.constraint1_holds,
                "violations": [v.to_json() for v in self.violations],
            },
            "constraint2": {
                "holds": self.constraint2_holds,
                "empty": [e.to_json() for e in self.empty],
            },
            "agreement": None if self.agreement is None else self.agreement.to_json(),
            "conservativeness": {
                "count": self.conservativeness_count,
                "fraction": self.conservativeness_fraction,
                "most_permissive": None
                if self.most_permissive_count is None
                else {
                    "count": self.most_permissive_count,
                    "fraction": self.most_permissive_fraction,
                },
            },
            "margin": self.margin,
            "float_error_bound": None if self.numerics is None else self.numerics.float_error_bound,
            "numerics": None if self.numerics is None else self.numerics.to_json(),
            "liveness": None if self.liveness is None else self.liveness.to_json(),
        }
        if self.violations_total > len(self.violations):
            out["constraint1"].update(
                count=self.violations_total,
                violating_states=self.violating_states,
                kinds=self.kind_counts,
                listed=len(self.violations),
            )
        if self.empty_total > len(self.empty):
            out["constraint2"].update(count=self.empty_total, listed=len(self.empty))
        if self.sampled is not None:
            out["sampled"] = self.sampled.to_json()
        if self.position_audit is not None:
            out["position_audit"] = self.position_audit
        return out

    def write_json(self, path: str | Path) -> Path:
        """Write :meth:`to_json` to ``path`` (parents created); returns the path."""
        from shieldkit.fileio import atomic_write_text

        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write_text(target, json.dumps(self.to_json(), indent=2) + "\n")


def action_names(env: str) -> tuple[str, ...]:
    """The action names of an environment, by action index (its ``EnvSpec``; none for an
    environment shieldkit does not know, whose actions are then written as numbers)."""
    spec = ENV_SPECS.get(env)
    return spec.action_names if spec is not None else ()


def coordinates(env: str) -> str:
    """How the reports write a position of ``env``: ``(row, col)`` or ``(x, y)`` (its
    ``EnvSpec``; ``(row, col)`` for an environment shieldkit does not know)."""
    spec = ENV_SPECS.get(env)
    return spec.coordinates if spec is not None else "(row, col)"


def describe_joint_action(env: str, joint_action: Any) -> str:
    """``agent 0 stay, agent 1 up`` for the gridworld joint action (0, 1)."""
    names = action_names(env)
    return ", ".join(
        f"agent {i} {names[int(a)] if 0 <= int(a) < len(names) else int(a)}"
        for i, a in enumerate(joint_action)
    )


def verdict(result: VerificationResult) -> str:
    """One phrase: certified, or the first reason it is not."""
    if not (result.constraint1_holds and result.constraint2_holds):
        return "VIOLATION FOUND"
    if not result.liveness_holds:
        return "NOT CERTIFIED: the shield deadlocks some states (property 3)"
    if result.numerics is not None and not result.numerics.holds:
        return (
            f"NOT CERTIFIED: {result.numerics.within_error:,} decisions within floating-point "
            "error of the threshold"
        )
    if result.method == "ibp":
        ibp = (result.position_audit or {}).get("ibp") or {}
        if ibp.get("uncertified", 1) == 0:
            return (
                "CERTIFIED by bound propagation: on every reachable chef placement every "
                "colliding joint action is blocked for every object configuration"
            )
        return (
            f"NOT CERTIFIED: bound propagation certified {ibp.get('certified', 0):,} of "
            f"{ibp.get('total', 0):,} (placement, colliding joint action) pairs (sound but "
            "incomplete: the rest is not shown unsafe either)"
        )
    if not result.holds:
        engine = "z3" if result.agreement is None else result.agreement.engine
        return f"NOT CERTIFIED: exhaustive and {engine} disagree (simulator or specification bug)"
    if result.method == "sampled":
        return "no violation found (statistical, not a proof)"
    if result.method == "position":
        return (
            "no violation found on any chef placement (the object configurations are "
            "samples: not a proof)"
        )
    if result.liveness is None:
        return "(1) and (2) hold on the states checked (not every state: no certificate)"
    return "CERTIFIED: (1), (2) and (3) hold in every state"


def by_state(violations: Sequence[Violation]) -> list[list[Violation]]:
    """Violations grouped by state (``Violation.state_key``: two Overcooked states with the
    same chef positions are two groups), in order of first appearance."""
    groups: dict[Any, list[Violation]] = {}
    for v in violations:
        groups.setdefault(v.state_key(), []).append(v)
    return list(groups.values())


def positions_key(positions: Any) -> Positions:
    """Any ``[K, 2]`` array-like of positions as a hashable tuple of (row, col) pairs."""
    return tuple((int(r), int(c)) for r, c in positions)
