"""Exhaustive verification: planted violations are found exactly, safe shields verify clean."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from shieldkit.envs.gridworld import enumerate_states, load_layout, unsafe
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.evaluation import evaluate_shield, pair_violations
from shieldkit.verify.exhaustive import check_evaluation, verify_exhaustive
from tests.verify.reference import joint_action_counts

ISR = load_layout("isr")
STAY, UP, DOWN, LEFT, RIGHT = range(5)

# Planted states on ISR (goals: agent 0 at (6, 3), agent 1 at (7, 0)), each with allowed
# sets, the unsafe joint actions they admit, and their kind.
PLANTED = {
    # Both step into (1, 2).
    "same_cell": (((1, 1), (1, 3)), [[STAY, RIGHT], [STAY, LEFT]], [(RIGHT, LEFT)], "same_cell"),
    # The agents exchange (1, 4) and (1, 5).
    "swap": (((1, 4), (1, 5)), [[RIGHT], [LEFT]], [(RIGHT, LEFT)], "swap"),
    # Agent 1 at (0, 1) bumps off the grid and stays; agent 0 steps up into it.
    "wall_blocked": (((1, 1), (0, 1)), [[UP], [UP]], [(UP, UP)], "same_cell"),
    # Agent 0 is frozen on its goal (6, 3), whatever it does; agent 1 steps up onto it.
    "frozen_goal": (
        ((6, 3), (7, 3)),
        [[STAY, UP, DOWN, LEFT, RIGHT], [UP]],
        [(a, UP) for a in range(5)],
        "same_cell",
    ),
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


def test_a_stay_only_shield_satisfies_one_and_two_but_is_not_live_and_not_certified() -> None:
    for k in (2, 3):
        result = verify_exhaustive(stay_only(ISR, k))
        assert result.constraint1_holds and result.constraint2_holds
        assert not result.violations and not result.empty
        assert result.states_checked == len(enumerate_states(ISR, k))
        assert result.margin == pytest.approx(0.5)
        # Nobody ever moves: every state but the goal configuration is deadlocked.
        assert result.liveness is not None and not result.liveness.holds
        goal = tuple(ISR.goals[:k])
        assert result.liveness.goal == goal and result.liveness.live_states == 1
        assert set(result.liveness.deadlocked) == {
            tuple(map(tuple, s)) for s in enumerate_states(ISR, k)
        } - {goal}
        assert not result.liveness.map_deadlocked
        assert not result.holds and not result.certified


@pytest.mark.parametrize("name", sorted(PLANTED))
def test_each_planted_violation_is_reported_exactly(name: str) -> None:
    positions, allowed, joints, kind = PLANTED[name]
    result = verify_exhaustive(stay_default_with({positions: allowed}))
    assert [(v.positions, v.joint_action, v.kind) for v in result.violations] == [
        (positions, joint, kind) for joint in joints
    ]
    for violation in result.violations:
        check = unsafe(ISR, np.array(positions)[None], np.array(violation.joint_action)[None])
        assert check.unsafe[0]
        assert violation.agents == (0, 1) and violation.actions == violation.joint_action
    assert result.violating_states == 1


def test_all_planted_violations_together_are_reported_as_the_planted_set() -> None:
    result = verify_exhaustive(stay_default_with({p: a for p, a, _, _ in PLANTED.values()}))
    assert reported(result) == {(p, kind) for p, _, _, kind in PLANTED.values()}
    assert result.violating_states == len(PLANTED)
    assert not result.holds


def test_a_state_with_two_planted_violations_lists_both() -> None:
    # Side by side on the top corridor: agent 0 stepping right lands on agent 1 if it stays,
    # and swaps with it if it steps left.
    state = ((1, 2), (1, 3))
    result = verify_exhaustive(stay_default_with({state: [[RIGHT], [STAY, LEFT]]}))
    assert [(v.joint_action, v.kind) for v in result.violations] == [
        ((RIGHT, STAY), "same_cell"),
        ((RIGHT, LEFT), "swap"),
    ]
    assert result.violating_states == 1


def test_the_most_permissive_table_is_certified_live_and_blocks_exactly_the_bound() -> None:
    from shieldkit.verify.permissive import most_permissive_table

    result = verify_exhaustive(most_permissive_table(ISR, 2))
    assert result.certified and result.liveness is not None and result.liveness.holds
    assert result.most_permissive_count == result.conservativeness_count == 807
    assert result.safe_joint_actions == 44_488


def test_a_priority_table_is_certified_and_live_and_its_blocked_count_is_exact() -> None:
    from shieldkit.verify.permissive import most_permissive_table

    shield = most_permissive_table(ISR, 2, priority=True)
    result = verify_exhaustive(shield)
    assert result.certified
    # Count the blocked safe joint actions by brute force over all 25 joint actions.
    states = enumerate_states(ISR, 2)
    allowed = shield.allowed_for_positions(states)
    blocked = 0
    for a0, a1 in itertools.product(range(5), repeat=2):
        joint = np.tile([a0, a1], (len(states), 1))
        safe = ~unsafe(ISR, states, joint).unsafe
        blocked += int((safe & ~(allowed[:, 0, a0] & allowed[:, 1, a1])).sum())
    assert result.conservativeness_count == blocked
    assert result.conservativeness_count > result.most_permissive_count
    # Agent 0 keeps every action wherever some action of agent 1 is safe with all of them.
    assert allowed[:, 0].sum(axis=1).mean() > allowed[:, 1].sum(axis=1).mean()


def test_a_planted_stay_only_state_is_reported_deadlocked_exactly() -> None:
    from shieldkit.verify.permissive import most_permissive_table

    base = most_permissive_table(ISR, 2)
    states = enumerate_states(ISR, 2)
    masks = base.allowed_for_positions(states)
    # Agent 0 on the top corridor, agent 1 next to its goal (7, 0): only staying is allowed
    # there. Every other state can still avoid it, so exactly that state is deadlocked.
    state = ((1, 1), (7, 1))
    n = next(i for i, s in enumerate(states) if tuple(map(tuple, s)) == state)
    masks[n] = False
    masks[n, :, STAY] = True
    result = verify_exhaustive(TableShield(ISR, 2, states, masks, np.zeros((2, 5), bool)))
    assert result.constraint1_holds and result.constraint2_holds
    assert result.liveness is not None and result.liveness.deadlocked == (state,)
    assert not result.holds


def test_a_state_the_map_deadlocks_does_not_fail_the_shield() -> None:
    from shieldkit.envs.gridworld import Layout
    from shieldkit.verify.permissive import most_permissive_table

    # Agent 1's goal sits at the end of a dead end behind agent 0's goal: once agent 0 is
    # home, agent 1 can never pass, whatever the shield allows.
    corridor = Layout.parse("###\n#1#\n#0#\n#.#\n#.#\n###\n", "corridor")
    result = verify_exhaustive(most_permissive_table(corridor, 2))
    assert result.liveness is not None
    assert ((2, 1), (3, 1)) in result.liveness.map_deadlocked
    assert result.liveness.holds and not result.liveness.deadlocked
    assert result.certified


def test_an_agent_frozen_on_its_goal_may_be_allowed_any_action() -> None:
    # Agent 0 on its goal (6, 3): its "down" would reach (7, 3), where agent 1 steps left.
    state = ((6, 3), (7, 4))
    shield = stay_default_with({state: [[STAY, UP, DOWN, LEFT, RIGHT], [STAY, LEFT]]})
    assert verify_exhaustive(shield).constraint1_holds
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
        "float_error_bound", "numerics", "liveness",
    }  # fmt: skip
    assert data["float_error_bound"] == 0.0 and data["numerics"]["holds"] is True
    assert data["constraint1"] == {
        "holds": False,
        "violations": [
            {
                "positions": [[1, 4], [1, 5]],
                "joint_action": [4, 3],
                "kind": "swap",
                "agents": [0, 1],
                "actions": [4, 3],
            }
        ],
    }
    assert data["liveness"]["holds"] is False
    assert set(data["liveness"]) == {"holds", "deadlocked", "map_deadlocked", "live_states", "goal"}
    assert data["constraint2"] == {"holds": True, "empty": []}
    assert data["agreement"] is None
    assert data["joint_actions_checked"] == 1806 * 25
    assert set(data["conservativeness"]) == {"count", "fraction", "most_permissive"}
    assert data["conservativeness"]["most_permissive"]["count"] == 807
