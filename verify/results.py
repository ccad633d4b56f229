"""The verification result and its JSON form (``shieldkit verify --json``, DESIGN.md).

JSON fields, exactly: ``env``, ``layout``, ``agents``, ``method``, ``states_checked``,
``joint_actions_checked``, ``seconds``, ``constraint1: {holds, violations: [{positions,
joint_action, kind}]}``, ``constraint2: {holds, empty: [{positions, agent}]}``, ``agreement``,
``conservativeness: {count, fraction}``, ``margin``.

``agreement`` is ``null`` unless both the exhaustive and the z3 check ran; then it is
``{agree, states_compared, disagreements: [{positions, check, exhaustive, z3}]}``, where
``check`` names the constraint (``constraint1`` or ``constraint2``) on which they differ.
Sampled audits (Overcooked) add nothing to these fields; their statistical statement is in
``method`` (``sampled``) and ``sampled`` (see :class:`SampledStats`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

Positions = tuple[tuple[int, int], ...]
"""A gridworld state: the (row, col) of agent 0, 1, ... ."""


@dataclass(frozen=True)
class Violation:
    """A state where the shield allows an unsafe joint action (constraint (1) fails)."""

    positions: Positions
    """The state."""
    joint_action: tuple[int, ...]
    """An allowed joint action that is unsafe (one per state: the first offending pair, the
    other agents completed with their first allowed action)."""
    kind: str
    """``same_cell`` or ``swap``."""

    def to_json(self) -> dict[str, Any]:
        """The DESIGN.md form."""
        return {
            "positions": [list(p) for p in self.positions],
            "joint_action": list(self.joint_action),
            "kind": self.kind,
        }


@dataclass(frozen=True)
class EmptySet:
    """A state and agent whose allowed set H_i(s) is empty (constraint (2) fails)."""

    positions: Positions
    """The state."""
    agent: int
    """The agent i with H_i(s) empty."""

    def to_json(self) -> dict[str, Any]:
        """The DESIGN.md form."""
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
    """Whether z3 found the constraint violated in this state."""

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "positions": [list(p) for p in self.positions],
            "check": self.check,
            "exhaustive": self.exhaustive,
            "z3": self.z3,
        }


@dataclass(frozen=True)
class Agreement:
    """How the exhaustive check and z3 compare (present only when both ran)."""

    states_compared: int
    """States both methods decided."""
    disagreements: tuple[Disagreement, ...] = ()
    """Every state where they differ."""

    @property
    def agree(self) -> bool:
        """True when there is no disagreement."""
        return not self.disagreements

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "agree": self.agree,
            "states_compared": self.states_compared,
            "disagreements": [d.to_json() for d in self.disagreements],
        }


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
    """Constraint (1) failures, one per violating state."""
    empty: tuple[EmptySet, ...]
    """Constraint (2) failures, one per (state, agent)."""
    conservativeness_count: int
    """Safe joint actions that the shield blocks."""
    conservativeness_fraction: float
    """``conservativeness_count`` over all safe joint actions (0 when there are none)."""
    margin: float | None
    """Smallest |F_i(s, a_i) - t| over all states, agents and actions (None: no states)."""
    agreement: Agreement | None = None
    """Exhaustive vs z3, when both ran."""
    sampled: SampledStats | None = None
    """The statistical statement of a sampled audit."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Timings of the parts and other details (not part of the JSON)."""

    @property
    def constraint1_holds(self) -> bool:
        """No allowed joint action is unsafe in any checked state."""
        return not self.violations

    @property
    def constraint2_holds(self) -> bool:
        """Every agent has a nonempty allowed set in every checked state."""
        return not self.empty

    @property
    def holds(self) -> bool:
        """Both constraints hold and, when both methods ran, they agree."""
        agreed = self.agreement is None or self.agreement.agree
        return self.constraint1_holds and self.constraint2_holds and agreed

    def to_json(self) -> dict[str, Any]:
        """The verification JSON of DESIGN.md."""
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
            },
            "margin": self.margin,
        }
        if self.sampled is not None:
            out["sampled"] = self.sampled.to_json()
        return out

    def write_json(self, path: str | Path) -> Path:
        """Write :meth:`to_json` to ``path`` (parents created); returns the path."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(self.to_json(), indent=2) + "\n")
        return target


def positions_key(positions: Any) -> Positions:
    """Any ``[K, 2]`` array-like of positions as a hashable tuple of (row, col) pairs."""
    return tuple((int(r), int(c)) for r, c in positions)
