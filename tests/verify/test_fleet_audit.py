"""The statistical liveness audit of a local-view shield on the fleet env."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.cli import main
from shieldkit.envs.fleet import transition_tables
from shieldkit.envs.gridworld import load_layout
from shieldkit.envs.local_view import views
from shieldkit.envs.maps import GridMap
from shieldkit.local_shield import LocalShield, load_local_table, local_table_from_dict
from shieldkit.verify.fleet_audit import audit_fleet, wilson_interval
from tests.helpers import one_line

RULE_FILE = Path(__file__).parents[2] / "examples" / "local_rules" / "yield_contested_cells.json"
ISR = load_layout("isr")
ISR_MAP = GridMap("isr", ISR.walls)


def rule() -> LocalShield:
    return load_local_table(RULE_FILE)


def table(default: object) -> LocalShield:
    """A rule-less local table: every view gets ``default``."""
    raw = {"format": "shieldkit.local-table/1", "default": default, "rules": []}
    return local_table_from_dict(raw, "test")


def test_the_wilson_interval_of_nine_in_fifty_is_the_textbook_one() -> None:
    # p = 0.18, z = 1.95996: centre 0.20283, half-width 0.10513 (computed by hand).
    lo, hi = wilson_interval(9, 50)
    assert lo == pytest.approx(0.09770, abs=1e-4) and hi == pytest.approx(0.30796, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


@given(st.integers(1, 10_000), st.data())
def test_the_wilson_interval_holds_the_observed_rate(trials: int, data: st.DataObject) -> None:
    successes = data.draw(st.integers(0, trials))
    lo, hi = wilson_interval(successes, trials)
    assert 0.0 <= lo <= successes / trials <= hi <= 1.0


def test_the_audit_finds_the_rules_dead_end_deadlock_on_isr() -> None:
    audit = audit_fleet(rule(), ISR_MAP, agents=2, episodes=60, steps=100, seed=0)
    assert audit.deadlocked > 0 and not audit.holds and audit.unsafe_steps == 0
    target, _ = transition_tables(ISR.walls)
    for state in audit.deadlocks:
        # Replay each listed state: no agent off its goal has an allowed move.
        pos = np.array([state["positions"]])
        frozen = np.array([state["frozen"]])
        allowed = rule().allowed_for_views(views(ISR.walls, pos, frozen)[0])
        cells = pos[0, :, 0] * ISR.width + pos[0, :, 1]
        moves = allowed & (target[cells] != cells[:, None])
        assert not moves[~frozen[0]].any()


def test_a_lone_agent_under_the_rule_always_reaches_its_goal() -> None:
    audit = audit_fleet(rule(), ISR_MAP, agents=1, episodes=20, steps=3000, seed=1)
    assert audit.successes == 20 and audit.holds and audit.deadlocked == 0
    assert audit.interval[0] > 0.8 and audit.mean_steps_to_success is not None


def test_without_rules_the_audit_counts_unsafe_steps_and_with_stay_only_deadlocks() -> None:
    loose = audit_fleet(table("all"), ISR_MAP, agents=4, episodes=10, steps=50, seed=0)
    assert loose.unsafe_steps > 0 and not loose.holds
    still = audit_fleet(table([0]), ISR_MAP, agents=2, episodes=7, steps=50, seed=0)
    assert still.deadlocked == 7 and still.successes == 0
    assert all(state["step"] == 0 for state in still.deadlocks)


def test_a_given_policy_chooses_the_actions_and_is_named_in_the_result() -> None:
    def stay(obs: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        assert obs.shape[:2] == allowed.shape[:2] and obs.dtype == np.uint8
        return np.zeros(allowed.shape[:2], dtype=np.int64)

    audit = audit_fleet(rule(), ISR_MAP, 2, 5, 30, seed=0, policy=stay, policy_name="stay")
    # Staying is always allowed and never moves anyone home: no success, nothing unsafe.
    assert audit.successes == 0 and audit.unsafe_steps == 0
    assert audit.to_json()["policy"] == "stay"
    random = audit_fleet(rule(), ISR_MAP, 2, 5, 30, seed=0).to_json()["policy"]
    assert random == "uniform random over each agent's allowed set"


def test_a_policy_that_leaves_the_allowed_set_is_refused() -> None:
    def up(obs: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        return np.ones(allowed.shape[:2], dtype=np.int64)

    with pytest.raises(ValueError, match="outside the allowed set"):
        audit_fleet(table([0, 2, 3, 4]), ISR_MAP, 2, 3, 10, seed=0, policy=up)


def test_the_audit_is_reproducible_from_its_seed() -> None:
    first = audit_fleet(rule(), ISR_MAP, agents=3, episodes=12, steps=60, seed=5).to_json()
    again = audit_fleet(rule(), ISR_MAP, agents=3, episodes=12, steps=60, seed=5).to_json()
    del first["seconds"], again["seconds"]
    assert first == again


def test_the_audit_on_a_joint_state_shield_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.table import stay_only

    path = tmp_path / "stay.json"
    stay_only("isr", 2).save(path)
    assert main(["verify", str(path), "--audit-agents", "2"]) == 2
    assert "--audit-agents is for local-view shields" in one_line(capsys)
