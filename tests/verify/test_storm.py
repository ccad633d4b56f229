"""``--method storm``: Storm, built from the allowed sets alone, against the built-in engine."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from shieldkit.cli import main
from shieldkit.envs.gridworld import NUM_ACTIONS, load_layout
from shieldkit.repair import RepairConfig, repair
from shieldkit.shield_meta import Shield
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.command import verify_shield
from shieldkit.verify.evaluation import ShieldEvaluation, evaluate_shield
from shieldkit.verify.permissive import most_permissive_table
from shieldkit.verify.results import VerificationResult
from tests.helpers import isr_learned_shield, one_line_error

ISR = load_layout("isr")


def storm_result(shield: Shield) -> VerificationResult:
    """``verify_shield(shield, "storm")``, skipped where stormpy is not installed."""
    pytest.importorskip("stormpy")
    return verify_shield(shield, "storm")


def assert_engines_agree(result: VerificationResult) -> None:
    """Storm's per-state sets and counts equal the built-in engine's."""
    from shieldkit.verify.storm import StormFindings

    assert result.agreement is not None and result.agreement.engine == "storm"
    assert result.agreement.agree, result.agreement.disagreements[:3]
    storm = result.extra["storm"]
    assert isinstance(storm, StormFindings)
    assert int(storm.violating.sum()) == result.violating_states
    assert int(storm.empty.sum()) == result.empty_total
    live = result.liveness
    assert live is not None
    assert int(storm.deadlocked.sum()) == live.deadlocked_total
    assert int((~storm.map_live).sum()) == live.map_deadlocked_total
    assert int(storm.live.sum()) == live.live_states
    if result.agents == 2:  # K = 2 lists every allowed unsafe joint action
        assert storm.unsafe_joint_actions == result.violations_total


def test_storm_agrees_with_the_built_in_engine_on_a_learned_shield_with_violations() -> None:
    result = storm_result(isr_learned_shield(seed=0))
    assert_engines_agree(result)
    assert not result.constraint1_holds and not result.holds and not result.certified


def test_storm_agrees_on_the_most_permissive_table_and_it_is_certified() -> None:
    result = storm_result(most_permissive_table(ISR, 2))
    assert_engines_agree(result)
    assert result.certified and result.method == "storm"


def test_storm_agrees_on_a_repaired_shield_of_networks_and_an_exception_table() -> None:
    pytest.importorskip("stormpy")
    outcome = repair(isr_learned_shield(seed=1), RepairConfig(rounds=0))
    assert outcome.exception_states > 0
    result = storm_result(outcome.shield)
    assert_engines_agree(result)
    assert result.certified


def test_a_planted_unsafe_pair_and_a_planted_empty_set_are_found_by_both_engines() -> None:
    ev = evaluate_shield(most_permissive_table(ISR, 2))
    states, sets = ev.states, ev.allowed.copy()
    goals = np.asarray(ISR.goals[:2])
    # Agents 0 and 1 side by side, neither on its goal: allow only moving into each other's
    # cell (a swap).
    row = next(
        r
        for r, s in enumerate(states)
        if s[0][0] == s[1][0] and s[1][1] == s[0][1] + 1 and not (s == goals).all(1).any()
    )
    sets[row] = False
    sets[row, 0, 4] = True  # right
    sets[row, 1, 3] = True  # left
    sets[(row + 1) % len(sets), 1, :] = False  # agent 1 has nothing allowed
    planted = TableShield(ISR, 2, states, sets, np.zeros((2, NUM_ACTIONS), bool))
    result = storm_result(planted)
    assert_engines_agree(result)
    assert result.violating_states == 1 and result.empty_total == 1
    assert result.violations[0].positions == tuple(map(tuple, states[row]))


def test_a_stay_only_table_deadlocks_the_same_states_for_both_engines() -> None:
    result = storm_result(stay_only(ISR, 2))
    assert_engines_agree(result)
    assert result.liveness is not None and result.liveness.deadlocked_total == 1805


def test_a_disagreement_lists_the_differing_states_and_fails_the_verification() -> None:
    pytest.importorskip("stormpy")
    from shieldkit.verify.exhaustive import check_evaluation
    from shieldkit.verify.storm import check_with_storm, compare_storm

    ev = evaluate_shield(most_permissive_table(ISR, 2))
    findings = check_evaluation(ev)
    storm = check_with_storm(ev)
    assert findings.liveness is not None
    flipped = storm.violating.copy()
    flipped[[3, 7]] = True
    wrong = dataclasses.replace(storm, violating=flipped)
    agreement = compare_storm(ev.states, findings, wrong)
    assert not agreement.agree
    assert [(d.check, d.exhaustive, d.z3) for d in agreement.disagreements] == [
        ("constraint1", False, True)
    ] * 2
    assert agreement.to_json()["disagreements"][0]["storm"] is True


def test_verify_method_storm_writes_a_certificate_naming_both_engines_that_re_checks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("stormpy")
    path = most_permissive_table(ISR, 2).save(tmp_path / "best.json")
    out = tmp_path / "v.json"
    assert main(["verify", str(path), "--method", "storm", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["method"] == "storm" and data["agreement"]["engine"] == "storm"
    assert data["agreement"]["agree"] is True
    assert data["agreement"]["counts"] == {
        "violating_states": 0,
        "unsafe_joint_actions": 0,
        "empty_sets": 0,
        "deadlocked": 0,
        "map_deadlocked": 0,
        "live_states": 1806,
    }
    text = capsys.readouterr().out
    assert "exhaustive vs storm: agree (1,806 states compared)" in text
    assert "1,807 MDP states" in text
    cert_path = tmp_path / "best.certificate.json"
    cert = json.loads(cert_path.read_text())
    assert cert["methods"] == ["exhaustive", "storm"] and cert["agreement"] is True
    assert main(["verify", str(path), "--certificate", str(cert_path)]) == 0
    assert "re-checked" in capsys.readouterr().out


def test_verify_method_storm_exits_one_with_the_differing_states_when_the_engines_disagree(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("stormpy")
    from shieldkit.verify import storm as storm_mod

    real = storm_mod.check_with_storm

    def off_by_one(ev: ShieldEvaluation) -> storm_mod.StormFindings:
        found = real(ev)
        live = found.live.copy()
        live[5] = False
        return dataclasses.replace(found, live=live)

    monkeypatch.setattr(storm_mod, "check_with_storm", off_by_one)
    path = most_permissive_table(ISR, 2).save(tmp_path / "best.json")
    assert main(["verify", str(path), "--method", "storm"]) == 1
    out = capsys.readouterr().out
    assert "exhaustive vs storm: DISAGREE on 1 state" in out
    state = evaluate_shield(most_permissive_table(ISR, 2)).states[5].tolist()
    assert f"{state}: liveness violated by exhaustive False, by storm True" in out
    assert (
        "NOT CERTIFIED: exhaustive and storm disagree" in out
        and not (tmp_path / "best.certificate.json").exists()
    )


def test_verify_method_storm_without_stormpy_is_one_line_and_exit_two(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "stormpy", None)  # import stormpy raises ImportError
    path = most_permissive_table(ISR, 2).save(tmp_path / "best.json")
    assert main(["verify", str(path), "--method", "storm"]) == 2
    assert "pip install 'shieldkit[storm]'" in one_line_error(capsys)
    assert not (tmp_path / "best.certificate.json").exists()


def test_method_storm_is_refused_for_a_model_too_large_to_build_explicitly(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    pytest.importorskip("stormpy")
    from shieldkit.errors import ShieldkitError
    from shieldkit.verify import storm as storm_mod

    monkeypatch.setattr(storm_mod, "MAX_JOINT_ACTIONS", 1806 * NUM_ACTIONS**2 - 1)
    with pytest.raises(ShieldkitError, match="use --method exhaustive"):
        verify_shield(most_permissive_table(ISR, 2), "storm")


@pytest.mark.slow
def test_storm_agrees_with_the_built_in_engine_for_three_agents() -> None:
    pytest.importorskip("stormpy")
    result = storm_result(isr_learned_shield(agents=3, seed=0))
    assert_engines_agree(result)
    assert result.states_checked == 74_046
    table = storm_result(most_permissive_table(ISR, 3))
    assert_engines_agree(table)
    assert table.constraint1_holds and table.constraint2_holds
