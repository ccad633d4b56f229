"""Exhaustive verification: planted violations are found exactly, safe shields verify clean."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from shieldkit.envs.gridworld import enumerate_states, load_layout, unsafe
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.exhaustive import (
    check_evaluation,
    evaluate_shield,
    joint_action_counts,
    pair_violations,
    verify_exhaustive,
)

ISR = load_layout("isr")
STAY, UP, DOWN, LEFT, RIGHT = range(5)

# Planted states on ISR (goals: agent 0 at (6, 3), agent 1 at (7, 0)), each with allowed
# sets that admit exactly one unsafe joint action, and its kind.
PLANTED = {
    # Both step into (1, 2).
    "same_cell": (((1, 1), (1, 3)), [[STAY, RIGHT], [STAY, LEFT]], "same_cell"),
    # The agents exchange (1, 4) and (1, 5).
    "swap": (((1, 4), (1, 5)), [[RIGHT], [LEFT]], "swap"),
    # Agent 1 at (0, 1) bumps off the grid and stays; agent 0 steps up into it.
    "wall_blocked": (((1, 1), (0, 1)), [[UP], [UP]], "same_cell"),
    # Agent 0 is frozen on its goal (6, 3); agent 1 steps up onto it.
    "frozen_goal": (((6, 3), (7, 3)), [[STAY, UP, DOWN, LEFT, RIGHT], [UP]], "same_cell"),
}


def stay_default_with(entries: dict[tuple[tuple[int, int], ...], list[list[int]]]) -> TableShield:
    """A stay-only table shield except for the listed states."""
    states = np.array(list(entries), dtype=np.int64).reshape(-1, 2, 2)
    masks = np.zeros((len(states), 2, 5), dtype=bool)
    for n, lists in enumerate(entries.values()):
        for i, acts in enumerate(lists):
            masks[n, i, acts] = True
    default = np.zeros((2, 5), dtype=bool)
    default[:, STAY] = True
    return TableShield(ISR, 2, states, masks, default)


def reported(result) -> set[tuple[tuple[tuple[int, int], ...], str]]:
    return {(v.positions, v.kind) for v in result.violations}


def test_stay_only_shield_verifies_clean_for_two_and_three_agents() -> None:
    for k in (2, 3):
        result = verify_exhaustive(stay_only(ISR, k))
        assert result.holds and not result.violations and not result.empty
        assert result.states_checked == len(enumerate_states(ISR, k))
        assert result.margin == pytest.approx(0.5)


@pytest.mark.parametrize("name", sorted(PLANTED))
def test_each_planted_violation_is_reported_exactly(name: str) -> None:
    positions, allowed, kind = PLANTED[name]
    result = verify_exhaustive(stay_default_with({positions: allowed}))
    assert reported(result) == {(positions, kind)}
    (violation,) = result.violations
    check = unsafe(ISR, np.array(positions)[None], np.array(violation.joint_action)[None])
    assert check.unsafe[0]
    assert all(a in allowed[i] for i, a in enumerate(violation.joint_action))


def test_all_planted_violations_together_are_reported_as_the_planted_set() -> None:
    result = verify_exhaustive(stay_default_with({p: a for p, a, _ in PLANTED.values()}))
    assert reported(result) == {(p, kind) for p, _, kind in PLANTED.values()}
    assert not result.holds


def test_an_agent_frozen_on_its_goal_may_be_allowed_any_action() -> None:
    # Agent 0 on its goal (6, 3): its "down" would reach (7, 3), where agent 1 steps left.
    state = ((6, 3), (7, 4))
    shield = stay_default_with({state: [[STAY, UP, DOWN, LEFT, RIGHT], [STAY, LEFT]]})
    assert verify_exhaustive(shield).holds
    # Without goal freezing the same allowed sets would collide: the freeze is what is safe.
    ev = evaluate_shield(shield)
    n = next(i for i, s in enumerate(ev.states) if tuple(map(tuple, s)) == state)
    frozen = pair_violations(ISR, ev.states[n : n + 1], ev.allowed[n : n + 1], True)
    moving = pair_violations(ISR, ev.states[n : n + 1], ev.allowed[n : n + 1], False)
    assert not frozen.any() and moving[0, 0, 1, DOWN, LEFT]


def test_empty_allowed_sets_are_reported_per_agent_and_make_constraint_one_vacuous() -> None:
    state = ((1, 1), (1, 3))
    shield = stay_default_with({state: [[], [STAY, LEFT]]})
    result = verify_exhaustive(shield)
    assert [(e.positions, e.agent) for e in result.empty] == [(state, 0)]
    assert not result.violations and not result.holds


def test_pairwise_check_agrees_with_full_enumeration_for_three_agents() -> None:
    rng = np.random.default_rng(3)
    states = enumerate_states(ISR, 3)[rng.choice(74046, 400, replace=False)]
    masks = rng.random((400, 3, 5)) < 0.5
    masks[:, :, STAY] |= ~masks.any(axis=-1)  # nonempty sets
    shield = TableShield(ISR, 3, states, masks, np.zeros((3, 5), dtype=bool))
    findings = check_evaluation(evaluate_shield(shield, states=states))
    joints = np.array(list(itertools.product(range(5), repeat=3)))
    full = np.zeros(400, dtype=bool)
    for n in range(400):
        ok = masks[n, 0][joints[:, 0]] & masks[n, 1][joints[:, 1]] & masks[n, 2][joints[:, 2]]
        sel = joints[ok]
        bad = unsafe(ISR, np.repeat(states[n][None], len(sel), 0), sel).unsafe
        full[n] = bad.any()
    assert np.array_equal(findings.violating, full)
    assert full.any() and not full.all()
    _, _, allowed_unsafe = joint_action_counts(ISR, states, masks)
    assert (allowed_unsafe > 0) == full.any()


def test_conservativeness_counts_safe_joint_actions_the_shield_blocks() -> None:
    states = enumerate_states(ISR, 2)
    safe_total, blocked_by_stay, _ = joint_action_counts(
        ISR, states, stay_only(ISR, 2).allowed_for_positions(states)
    )
    result = verify_exhaustive(stay_only(ISR, 2))
    # "stay, stay" is the only allowed joint action and always safe.
    assert result.conservativeness_count == blocked_by_stay == safe_total - len(states)
    assert result.conservativeness_fraction == pytest.approx(blocked_by_stay / safe_total)
    everything = TableShield(
        ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool)
    )
    assert verify_exhaustive(everything).conservativeness_count == 0


def test_result_json_has_exactly_the_design_fields() -> None:
    data = verify_exhaustive(stay_default_with({PLANTED["swap"][0]: PLANTED["swap"][1]})).to_json()
    assert set(data) == {
        "env", "layout", "agents", "method", "states_checked", "joint_actions_checked",
        "seconds", "constraint1", "constraint2", "agreement", "conservativeness", "margin",
    }  # fmt: skip
    assert data["constraint1"] == {
        "holds": False,
        "violations": [{"positions": [[1, 4], [1, 5]], "joint_action": [4, 3], "kind": "swap"}],
    }
    assert data["constraint2"] == {"holds": True, "empty": []}
    assert data["agreement"] is None
    assert data["joint_actions_checked"] == 1806 * 25
    assert set(data["conservativeness"]) == {"count", "fraction"}
