"""The verification result (``verify.results``): what holds and what certifies, the verdict,
the exact counts of a cut listing, and the JSON of docs/design.md."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.envs.gridworld import load_layout
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.numerics import Numerics
from shieldkit.verify.results import (
    Agreement,
    Disagreement,
    EmptySet,
    Liveness,
    SampledStats,
    VerificationResult,
    Violation,
    by_state,
    describe_joint_action,
    positions_key,
    verdict,
)

ISR = load_layout("isr")
STATE = ((1, 1), (2, 3))
OTHER = ((4, 1), (2, 3))

JSON_KEYS = {
    "env", "layout", "agents", "method", "states_checked", "joint_actions_checked", "seconds",
    "constraint1", "constraint2", "agreement", "conservativeness", "margin",
    "float_error_bound", "numerics", "liveness",
}  # fmt: skip
"""The top-level fields of the verification JSON (module docstring of ``verify.results``)."""


def violation(positions: Any = STATE, kind: str = "same_cell", **extra: Any) -> Violation:
    return Violation(positions, (1, 2), kind, **extra)


def result(**fields: Any) -> VerificationResult:
    """A gridworld result that holds, with ``fields`` replaced."""
    base = VerificationResult(
        env="gridworld", layout="isr", agents=2, method="exhaustive", states_checked=1806,
        joint_actions_checked=1806 * 25, seconds=0.5, violations=(), empty=(),
        conservativeness_count=10, conservativeness_fraction=0.25, margin=0.1,
        liveness=Liveness(holds=True, deadlocked=(), live_states=1806, goal=STATE),
        safe_joint_actions=40,
    )  # fmt: skip
    return replace(base, **fields)


def numerics(within_error: int) -> Numerics:
    return Numerics(
        modelled=True, float_error_bound=1e-7, min_slack=0.01, within_error=within_error
    )


# -- the parts and their JSON -------------------------------------------------------------------


def test_a_violation_names_its_pair_and_its_whole_state_only_where_it_has_them() -> None:
    plain = violation()
    assert plain.to_json() == {
        "positions": [[1, 1], [2, 3]],
        "joint_action": [1, 2],
        "kind": "same_cell",
    }
    pair = violation(agents=(0, 1), actions=(1, 2))
    assert pair.to_json()["agents"] == [0, 1] and pair.to_json()["actions"] == [1, 2]
    assert "agents" not in violation(agents=(0, 1)).to_json()  # a pair needs its actions too
    cooked = violation(state={"timestep": 3})
    assert cooked.to_json()["state"] == {"timestep": 3}
    assert plain.state_key() == STATE
    assert cooked.state_key() != violation(state={"timestep": 4}).state_key()


def test_the_small_parts_write_their_json_fields() -> None:
    assert EmptySet(STATE, 1).to_json() == {"positions": [[1, 1], [2, 3]], "agent": 1}
    disagreement = Disagreement(STATE, "constraint1", exhaustive=True, z3=False)
    assert disagreement.to_json() == {
        "positions": [[1, 1], [2, 3]], "check": "constraint1", "exhaustive": True, "z3": False,
    }  # fmt: skip
    assert Agreement(10).agree and Agreement(10).to_json()["disagreements"] == []
    disagree = Agreement(10, (disagreement,))
    assert not disagree.agree and disagree.to_json()["agree"] is False
    stats = SampledStats(episodes=20, visited_states=900, violation_rate_upper_bound=0.003)
    assert stats.to_json() == {
        "episodes": 20, "visited_states": 900, "violation_rate_upper_bound": 0.003,
        "confidence": 0.95, "rollout_policy": "uniformly random actions",
        "note": "statistical, not a proof",
    }  # fmt: skip


def test_liveness_counts_are_exact_and_written_only_where_a_list_is_cut() -> None:
    full = Liveness(holds=False, deadlocked=(STATE, OTHER), map_deadlocked=(OTHER,), goal=STATE)
    assert (full.deadlocked_total, full.map_deadlocked_total) == (2, 1)
    assert "deadlocked_count" not in full.to_json() and "map_deadlocked_count" not in full.to_json()
    assert full.to_json()["deadlocked"] == [
        {"positions": [[1, 1], [2, 3]]},
        {"positions": [[4, 1], [2, 3]]},
    ]
    cut = replace(full, deadlocked=(STATE,), deadlocked_count=7, map_deadlocked_count=3)
    assert (cut.deadlocked_total, cut.map_deadlocked_total) == (7, 3)
    assert cut.to_json()["deadlocked_count"] == 7 and cut.to_json()["map_deadlocked_count"] == 3


def test_the_json_has_exactly_the_documented_fields_and_survives_a_file(tmp_path: Path) -> None:
    r = result()
    data = r.to_json()
    assert set(data) == JSON_KEYS
    assert data["constraint1"] == {"holds": True, "violations": []}
    assert data["conservativeness"] == {"count": 10, "fraction": 0.25, "most_permissive": None}
    assert data["numerics"] is None and data["float_error_bound"] is None
    sampled = result(method="sampled", liveness=None, sampled=SampledStats(5, 50, 0.1))
    assert set(sampled.to_json()) == JSON_KEYS | {"sampled"}
    assert set(result(position_audit={"ibp": {}}).to_json()) == JSON_KEYS | {"position_audit"}
    path = r.write_json(tmp_path / "deep" / "er" / "verification.json")
    text = path.read_text()
    assert text.endswith("\n") and json.loads(text) == json.loads(json.dumps(data))


def test_the_most_permissive_bound_is_a_count_and_its_fraction_of_the_safe_joint_actions() -> None:
    r = result(most_permissive_count=8)
    assert r.most_permissive_fraction == pytest.approx(0.2)
    assert r.to_json()["conservativeness"]["most_permissive"] == {"count": 8, "fraction": 0.2}
    assert result(most_permissive_count=0, safe_joint_actions=0).most_permissive_fraction == 0.0
    assert result().most_permissive_fraction is None


def test_kinds_and_violating_states_are_counted_from_the_list_unless_given() -> None:
    listed = (violation(), violation(kind="swap"), violation(OTHER))
    r = result(violations=listed)
    assert r.kind_counts == {"same_cell": 2, "swap": 1} and r.violating_states == 2
    given_counts = replace(r, violation_kinds={"same_cell": 5, "swap": 4}, violating_state_count=6)
    assert given_counts.kind_counts == {"same_cell": 5, "swap": 4}
    assert given_counts.violating_states == 6
    assert result().kind_counts == {"same_cell": 0, "swap": 0}


# -- what holds, what certifies, and the verdict ----------------------------------------------

LIVENESS = {
    "none": None,
    "holds": Liveness(holds=True, deadlocked=()),
    "deadlocked": Liveness(holds=False, deadlocked=(STATE,)),
}
AGREEMENT = {
    "none": None,
    "agree": Agreement(5),
    "disagree": Agreement(5, (Disagreement(STATE, "constraint1", True, False),)),
}


@given(
    violated=st.booleans(),
    empty=st.booleans(),
    live=st.sampled_from(sorted(LIVENESS)),
    flips=st.sampled_from([None, 0, 3]),
    agreement=st.sampled_from(sorted(AGREEMENT)),
    method=st.sampled_from(["exhaustive", "z3", "both", "sampled", "position"]),
)
def test_a_result_holds_when_every_part_does_and_certifies_only_when_every_state_was_checked(
    violated: bool, empty: bool, live: str, flips: int | None, agreement: str, method: str
) -> None:
    r = result(
        violations=(violation(),) if violated else (),
        empty=(EmptySet(STATE, 0),) if empty else (),
        liveness=LIVENESS[live],
        numerics=None if flips is None else numerics(flips),
        agreement=AGREEMENT[agreement],
        method=method,
    )
    holds = (
        not violated
        and not empty
        and live != "deadlocked"
        and not flips
        and agreement != "disagree"
    )
    assert r.holds == holds
    assert r.certified == (holds and live != "none" and method in ("exhaustive", "z3", "both"))
    said = verdict(r)
    assert said.startswith("CERTIFIED:") == r.certified
    assert (said == "VIOLATION FOUND") == (violated or empty)
    if not r.holds:
        assert said == "VIOLATION FOUND" or said.startswith("NOT CERTIFIED")


@pytest.mark.parametrize(
    ("audit", "holds"),
    [({"ibp": {"uncertified": 0, "certified": 9, "total": 9}}, True),
     ({"ibp": {"uncertified": 2, "certified": 7, "total": 9}}, False), (None, False)],
)  # fmt: skip
def test_bound_propagation_holds_only_when_it_certified_every_pair(
    audit: dict[str, Any] | None, holds: bool
) -> None:
    r = result(method="ibp", liveness=None, position_audit=audit)
    assert r.holds == holds and not r.certified
    assert verdict(r).startswith("CERTIFIED by bound propagation") == holds


# -- a listing cut to its first entries ------------------------------------------------------


@given(
    violations=st.integers(0, 6),
    empty=st.integers(0, 6),
    dead=st.integers(0, 6),
    map_dead=st.integers(0, 6),
    max_listed=st.integers(0, 7),
)
def test_a_cut_listing_keeps_its_first_entries_every_exact_count_and_the_verdict(
    violations: int, empty: int, dead: int, map_dead: int, max_listed: int
) -> None:
    cells = [((r, 1), (2, 3)) for r in range(1, 8)]
    full = result(
        violations=tuple(violation(cells[i], "swap" if i % 2 else "same_cell") for i in range(violations)),
        empty=tuple(EmptySet(cells[i], 0) for i in range(empty)),
        liveness=Liveness(holds=not dead, deadlocked=tuple(cells[:dead]), map_deadlocked=tuple(cells[:map_dead])),
    )  # fmt: skip
    cut = full.listing_first(max_listed)
    assert cut.violations == full.violations[:max_listed] and cut.empty == full.empty[:max_listed]
    assert cut.liveness is not None and full.liveness is not None
    assert cut.liveness.deadlocked == full.liveness.deadlocked[:max_listed]
    assert cut.liveness.map_deadlocked == full.liveness.map_deadlocked[:max_listed]
    exact = ("violations_total", "empty_total", "violating_states", "kind_counts", "holds")
    assert all(getattr(cut, name) == getattr(full, name) for name in exact)
    assert cut.liveness.deadlocked_total == dead and cut.liveness.map_deadlocked_total == map_dead
    assert verdict(cut) == verdict(full) and not full.truncated
    assert cut.truncated == (max(violations, empty, dead, map_dead) > max_listed)
    c1 = cut.to_json()["constraint1"]
    if violations > max_listed:
        assert (c1["count"], c1["listed"]) == (violations, max_listed)
        assert c1["kinds"] == full.kind_counts and c1["violating_states"] == violations
    else:
        assert "count" not in c1
    if not cut.truncated:
        assert cut.to_json() == full.to_json()
    if empty > max_listed:
        assert cut.to_json()["constraint2"]["count"] == empty


def test_listing_first_cuts_every_list_and_keeps_every_count_and_the_verdict() -> None:
    from shieldkit.verify.exhaustive import verify_exhaustive

    nothing = TableShield(ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.zeros((2, 5), bool))
    for shield in (stay_only(ISR, 2), nothing):
        full = verify_exhaustive(shield)
        cut = full.listing_first(1)
        assert full.liveness is not None and cut.liveness is not None
        assert full.empty_total + full.liveness.deadlocked_total > 2
        assert (cut.empty_total, cut.liveness.deadlocked_total) == (
            full.empty_total,
            full.liveness.deadlocked_total,
        )
        assert cut.empty == full.empty[:1]
        assert cut.liveness.deadlocked == full.liveness.deadlocked[:1]
        assert cut.holds == full.holds and cut.truncated
        with pytest.raises(ValueError, match="0 or more"):
            full.listing_first(-1)


# -- helpers ---------------------------------------------------------------------------------


def test_violations_are_grouped_by_state_in_order_of_first_appearance() -> None:
    a, b, c = violation(STATE), violation(OTHER), violation(STATE, "swap")
    assert by_state([a, b, c]) == [[a, c], [b]]
    one, two = violation(state={"t": 1}), violation(state={"t": 2})
    assert by_state([one, two]) == [[one], [two]]  # same chef positions, two Overcooked states
    assert by_state([]) == []


def test_positions_become_a_hashable_tuple_of_int_pairs() -> None:
    key = positions_key(np.array([[1, 2], [3, 4]], dtype=np.int64))
    assert key == ((1, 2), (3, 4)) and all(type(v) is int for pair in key for v in pair)
    assert hash(key) == hash(((1, 2), (3, 4)))


def test_a_joint_action_is_described_with_each_agents_action_name() -> None:
    assert describe_joint_action("gridworld", (0, 1)) == "agent 0 stay, agent 1 up"
    assert describe_joint_action("overcooked", (5, 4)) == "agent 0 interact, agent 1 stay"
