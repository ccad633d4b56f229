"""``shieldkit repair`` of a local-view shield: an exception table keyed by view code that
makes it certified for every K on a map, removing only what the violations need."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shieldkit.cli import main
from shieldkit.envs.gridworld import NUM_ACTIONS, load_layout
from shieldkit.envs.local_view import ViewSpec
from shieldkit.local_shield import (
    ALL_MASK,
    LearnedLocalShield,
    LocalShield,
    LocalTableShield,
    exception_lookup,
    load_local_table,
)
from shieldkit.repair import repair_local
from shieldkit.shield_io import load_shield
from shieldkit.verify.compositional import build_plan
from shieldkit.verify.exhaustive import verify_exhaustive
from tests.helpers import RULE_FILE, one_line, planted_table, rule_table

ISR = load_layout("isr")
STAY = 1 << 0


def map_views(shield: LocalShield) -> np.ndarray:
    """Every view that can occur on ISR."""
    return np.concatenate(build_plan(shield, ISR).codes)


def assert_only_removed(before: LocalShield, after: LocalShield) -> None:
    """Every view keeps its set, except the table's, whose sets are the old ones less some
    actions ({stay} where nothing is left)."""
    codes = map_views(before)
    old = before.masks_for_views(codes).astype(np.int64)
    new = after.masks_for_views(codes).astype(np.int64)
    listed = np.isin(codes, np.fromiter(after.exceptions, np.int64, len(after.exceptions)))
    assert np.array_equal(old[~listed], new[~listed])
    narrowed = (new & ~old) == 0
    emptied = new == STAY
    assert np.all((narrowed | emptied)[listed]) and np.all(new > 0)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.slow
def test_a_random_learned_local_shield_repaired_on_isr_verifies_for_every_k(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "local.safetensors"
    LearnedLocalShield(ViewSpec(), (32, 32), layout=ISR, seed=3).save(source)
    digest = sha(source)
    out, report = tmp_path / "repaired.safetensors", tmp_path / "repair.json"
    assert main(["repair", str(source), "--out", str(out), "--json", str(report)]) == 0
    assert sha(source) == digest and not (tmp_path / "local.certificate.json").exists()
    data = json.loads(report.read_text())
    assert data["before"]["violations"] > 0 and not data["before"]["certified"]
    assert data["after"] == data["after"] | {"certified": True, "violations": 0, "empty_views": 0}
    assert data["after"]["allowed_view_actions"] < data["before"]["allowed_view_actions"]
    assert data["scope"] == "any K on this map" and data["exception_views"] > 0
    repaired = load_shield(out)
    assert isinstance(repaired, LearnedLocalShield)
    assert len(repaired.exceptions) == data["exception_views"]
    original = load_shield(source)
    assert isinstance(original, LearnedLocalShield)
    assert_only_removed(original, repaired)
    cert = tmp_path / "repaired.certificate.json"
    assert json.loads(cert.read_text())["agents"] == "any"
    capsys.readouterr()
    assert main(["verify", str(out)]) == 0
    assert "CERTIFIED (1) and (2) for any number of agents" in capsys.readouterr().out
    assert main(["verify", str(out), "--certificate", str(cert)]) == 0


def test_a_rule_table_with_planted_violations_is_repaired_into_a_table_that_passes_at_k_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "planted.json"
    planted_table().save(source)
    out = tmp_path / "fixed.json"
    assert main(["repair", str(source), "--out", str(out), "--layout", "isr"]) == 0
    assert "CERTIFIED: (1) and (2) hold for any number of agents" in capsys.readouterr().out
    fixed = load_local_table(out)
    assert json.loads(out.read_text())["exceptions"]["codes"] == sorted(fixed.exceptions)
    assert fixed.architecture()["exceptions"] == len(fixed.exceptions) > 0
    assert_only_removed(planted_table(), fixed)
    assert verify_exhaustive(fixed.bind(ISR, 2)).constraint1_holds
    assert main(["verify", str(out), "--layout", "isr"]) == 0


def test_a_certified_rule_table_is_left_as_it_is() -> None:
    outcome = repair_local(rule_table(), ISR)
    assert outcome.before.certified and outcome.certified
    assert outcome.exception_views == 0 and outcome.iterations == 0
    assert outcome.allowed_before == outcome.allowed_after


def test_a_table_whose_sets_are_empty_gets_stay_there_and_is_certified() -> None:
    raw = json.loads(RULE_FILE.read_text())
    table = LocalTableShield(rule_table().spec, 0, (), ISR, True)
    assert raw["default"] == "all" and table.masks_for_views(map_views(table)).max() == 0
    outcome = repair_local(table, ISR)
    assert outcome.before.empty_total > 0 and outcome.certified
    assert np.all(outcome.shield.masks_for_views(map_views(table)) == STAY)


@settings(max_examples=50, deadline=None)
@given(
    st.dictionaries(st.integers(0, 10_000), st.integers(1, ALL_MASK), max_size=20),
    st.lists(st.integers(0, 10_000), max_size=50),
)
def test_an_exception_table_replaces_the_set_of_exactly_the_views_it_lists(
    table: dict[int, int], codes: list[int]
) -> None:
    arr = np.asarray(codes, dtype=np.int64)
    hit, masks = exception_lookup(table, arr)
    assert hit.tolist() == [c in table for c in codes]
    assert masks.tolist() == [table[c] for c in codes if c in table]
    shield = LocalTableShield(ViewSpec(), ALL_MASK, (), None, True, exceptions=table)
    got = shield.allowed_for_views(arr)
    want = [[(table.get(c, ALL_MASK) >> a) & 1 for a in range(NUM_ACTIONS)] for c in codes]
    assert got.astype(int).tolist() == want


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--layout", "nosuch"], "unknown gridworld layout"),
        ([], "records no map"),
        (["--layout", "isr", "--rounds", "2"], "--rounds is for shields of K agents"),
        (["--layout", "isr", "--steps", "9"], "--steps is for shields of K agents"),
        (["--layout", "isr", "--min-margin", "0.1"], "--min-margin is for shields of K"),
        (["--layout", "isr", "--method", "both"], "--method is for shields of K agents"),
    ],
)
def test_bad_local_repair_input_is_exit_two_with_one_line_and_writes_nothing(
    tmp_path: Path, extra: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out.json"
    assert main(["repair", str(RULE_FILE), "--out", str(out), *extra]) == 2
    assert needle in one_line(capsys)
    assert not out.exists() and not (tmp_path / "out.certificate.json").exists()


def test_a_local_table_with_a_bad_exception_table_is_exit_two_naming_the_view(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw = json.loads(RULE_FILE.read_text())
    raw["exceptions"] = {"codes": [5], "allowed": [[]]}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(raw))
    assert main(["repair", str(path), "--out", str(tmp_path / "o.json"), "--layout", "isr"]) == 2
    assert "view 5 allows no action" in one_line(capsys)


def test_layout_is_refused_for_a_shield_of_k_agents(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.table import stay_only

    path = tmp_path / "stay.json"
    stay_only("isr", 2).save(path)
    assert main(["repair", str(path), "--out", str(tmp_path / "o.json"), "--layout", "isr"]) == 2
    assert "--layout is for local-view shields" in one_line(capsys)


def test_a_local_repair_may_not_overwrite_its_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "planted.json"
    planted_table().save(path)
    digest = sha(path)
    assert main(["repair", str(path), "--out", str(path), "--layout", "isr"]) == 2
    one_line(capsys)
    assert sha(path) == digest


def test_an_unbound_local_shield_serves_any_number_of_agents_and_says_so() -> None:
    from shieldkit.shield_meta import ANY_AGENTS, fit_problems

    meta = rule_table().meta
    assert meta.agents == ANY_AGENTS and meta.agents_label == "any"
    assert not fit_problems(meta, agents=7, env_id="gridworld")
    bound = rule_table().bind(ISR, 3).meta
    assert bound.agents_label == "3" and fit_problems(bound, agents=2) == ["3 agents, not 2"]


def test_an_unknown_blame_rule_is_refused() -> None:
    from shieldkit.errors import ShieldkitError
    from shieldkit.local_learning import compositional_counterexamples

    with pytest.raises(ShieldkitError, match="unknown blame rule 'both'"):
        compositional_counterexamples(rule_table(), ISR, blame="both")
