"""z3 verification: the declarative specification, and agreement with the exhaustive check."""

from __future__ import annotations

import numpy as np
import pytest
import z3
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.envs.gridworld import Layout, enumerate_states, load_layout, unsafe
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.evaluation import evaluate_shield
from shieldkit.verify.exhaustive import verify_exhaustive
from shieldkit.verify.smt import (
    GridworldSpec,
    choose_query,
    verify_both,
    verify_z3,
)

ISR = load_layout("isr")
SMALL = Layout.parse("0.1.\n.#..\n..2.\n", "small")  # 11 floor cells: 110 states for K=2
TINY = Layout.parse("0.1\n.#.\n2..\n", "tiny")  # 8 floor cells: 336 states for K=3


def random_table(layout: Layout, agents: int, seed: int, density: float) -> TableShield:
    """Every state listed with random allowed sets (each action kept with ``density``)."""
    rng = np.random.default_rng(seed)
    states = enumerate_states(layout, agents)
    masks = rng.random((len(states), agents, 5)) < density
    return TableShield(layout, agents, states, masks, np.zeros((agents, 5), dtype=bool))


def assert_agree(shield: TableShield, query: str) -> None:
    result = verify_both(shield, query=query)
    assert result.agreement is not None
    assert result.agreement.agree, result.agreement.disagreements[:3]
    z3_only = verify_z3(shield, evaluation=result.extra["evaluation"], query=query)
    assert z3_only.violations == result.violations
    assert {(e.positions, e.agent) for e in z3_only.empty} == {
        (e.positions, e.agent) for e in result.empty
    }
    for v in z3_only.violations:  # z3's witnesses are unsafe for the simulator too
        check = unsafe(shield.layout, np.array(v.positions)[None], np.array(v.joint_action)[None])
        assert check.unsafe[0]


def test_the_specification_agrees_with_the_simulator_on_random_joint_actions() -> None:
    rng = np.random.default_rng(0)
    for layout, k in ((ISR, 2), (ISR, 3), (TINY, 3)):
        spec = GridworldSpec(layout, k)
        states = enumerate_states(layout, k)
        picks = states[rng.choice(len(states), 150)]
        joints = rng.integers(0, 5, (150, k))
        # Bias towards goals so that freezing is exercised.
        picks[::5, 0] = layout.goals[0]
        picks = picks[np.array([len({tuple(p) for p in s}) == k for s in picks])]
        joints = joints[: len(picks)]
        truth = unsafe(layout, picks, joints).unsafe
        for pos, joint, expected in zip(picks, joints, truth):
            cells = [(z3.IntVal(int(r)), z3.IntVal(int(c))) for r, c in pos]
            acts = [z3.IntVal(int(a)) for a in joint]
            solver = z3.Solver()
            solver.add(*spec.floor_facts, spec.unsafe(cells, acts))
            assert (solver.check() == z3.sat) == bool(expected), (pos.tolist(), joint.tolist())


def test_z3_finds_no_violation_in_a_stay_only_shield_with_both_queries() -> None:
    for query in ("whole", "per_state"):
        result = verify_z3(stay_only(TINY, 3), query=query)
        assert result.constraint1_holds and result.constraint2_holds and result.method == "z3"
        assert not result.liveness_holds  # nobody moves


def test_z3_and_exhaustive_agree_on_isr_with_the_whole_space_query() -> None:
    everything = TableShield(
        ISR, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool)
    )
    assert choose_query(evaluate_shield(everything)) == "whole"
    assert_agree(everything, "whole")
    result = verify_exhaustive(everything)
    # Every unsafe joint action of ISR (662) is allowed, in the 217 states that have one.
    assert len(result.violations) == 662 and result.violating_states == 217


@settings(max_examples=8)
@given(
    seed=st.integers(0, 2**31 - 1),
    density=st.sampled_from([0.1, 0.4, 0.7, 1.0]),
    query=st.sampled_from(["whole", "per_state"]),
)
def test_z3_and_exhaustive_agree_on_random_two_agent_table_shields(
    seed: int, density: float, query: str
) -> None:
    assert_agree(random_table(SMALL, 2, seed, density), query)


# One K = 3 shield per run (about 13 s each); the two-agent test above draws the many.
@settings(max_examples=1)
@given(
    seed=st.integers(0, 2**31 - 1),
    density=st.sampled_from([0.2, 0.5, 0.8]),
    query=st.sampled_from(["whole", "per_state"]),
)
def test_z3_and_exhaustive_agree_on_random_three_agent_table_shields(
    seed: int, density: float, query: str
) -> None:
    assert_agree(random_table(TINY, 3, seed, density), query)


@pytest.mark.slow
@settings(max_examples=5)
@given(seed=st.integers(0, 2**31 - 1), density=st.sampled_from([0.3, 0.6, 0.9]))
def test_z3_and_exhaustive_agree_on_random_isr_table_shields(seed: int, density: float) -> None:
    assert_agree(random_table(ISR, 2, seed, density), "whole")
    assert_agree(random_table(ISR, 2, seed, density), "per_state")


def test_a_disagreement_is_reported_and_fails_the_verification() -> None:
    from dataclasses import replace

    from shieldkit.verify.exhaustive import check_evaluation
    from shieldkit.verify.smt import compare_findings, run_z3

    shield = random_table(SMALL, 2, 1, 0.6)
    ev = evaluate_shield(shield)
    found = run_z3(ev, "per_state")
    flipped = replace(found, violating=~found.violating)
    findings = check_evaluation(ev)
    agreement = compare_findings(ev.states, findings, flipped)
    assert not agreement.agree
    assert len(agreement.disagreements) == len(ev.states)
    assert {d.check for d in agreement.disagreements} == {"constraint1"}


def test_the_whole_space_query_refuses_an_evaluation_of_only_some_states() -> None:
    from shieldkit.verify.smt import z3_whole_space

    ev = evaluate_shield(stay_only(SMALL, 2), states=enumerate_states(SMALL, 2)[:10])
    assert choose_query(ev) == "per_state"
    with pytest.raises(ValueError, match="every state"):
        z3_whole_space(ev)
