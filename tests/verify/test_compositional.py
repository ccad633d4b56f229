"""The compositional check of local-view shields, cross-checked with the exhaustive verifier."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from shieldkit.cli import main
from shieldkit.envs.gridworld import Layout, load_layout, unsafe
from shieldkit.envs.local_view import ViewSpec
from shieldkit.local_shield import (
    LearnedLocalShield,
    LocalShield,
    local_table_from_dict,
)
from shieldkit.shield_io import load_shield
from shieldkit.verify.compositional import CompositionalResult, verify_compositional
from shieldkit.verify.exhaustive import verify_exhaustive
from shieldkit.verify.streaming import StreamOptions
from tests.helpers import RULE_FILE, planted_table, rule_table

ISR = load_layout("isr")


@cache
def checked(name: str) -> tuple[LocalShield, CompositionalResult]:
    shield: LocalShield = {
        "rule": rule_table,
        "planted": planted_table,
        "learned": lambda: LearnedLocalShield(ViewSpec(), (32, 32), seed=3),
    }[name]()
    return shield, verify_compositional(shield, ISR, max_listed=50)


def exhaustive_patterns(
    shield: LocalShield, k: int, folder: Path
) -> tuple[bool, set[tuple[int, ...]]]:
    """(1) of the exhaustive check of K agents (every violation streamed to a JSON-lines file
    in ``folder``, none kept in memory: K = 4 has millions), and its violations as
    compositional pair patterns (p, q, frozen p, frozen q, p's id lower, a_p, a_q), p before q."""
    every = folder / f"violations-{k}.jsonl"
    options = StreamOptions(max_listed=0, all_violations=every, liveness=False)
    result = verify_exhaustive(shield.bind(ISR, k), options=options)
    w = ISR.width
    goals = np.asarray(ISR.goals[:k])
    out = set()
    streamed = 0
    with every.open() as lines:
        for line in lines:
            streamed += 1
            v = json.loads(line)
            pos = np.asarray(v["positions"])
            i, j = v["agents"]
            a_i, a_j = v["actions"]
            ci, cj = int(pos[i, 0] * w + pos[i, 1]), int(pos[j, 0] * w + pos[j, 1])
            fi, fj = (bool(np.all(pos[n] == goals[n])) for n in (i, j))
            if ci < cj:
                out.add((ci, cj, int(fi), int(fj), 0, int(a_i), int(a_j)))
            else:
                out.add((cj, ci, int(fj), int(fi), 0, int(a_j), int(a_i)))
    assert streamed == result.violations_total
    return result.constraint1_holds, out


@pytest.mark.parametrize(
    ("name", "k"),
    [
        ("rule", 2),
        ("planted", 2),
        ("learned", 2),
        ("rule", 3),
        pytest.param("planted", 3, marks=pytest.mark.slow),
        pytest.param("learned", 3, marks=pytest.mark.slow),
        # K = 4: 2.96M states; the learned shield's 5.1M violations, each streamed and read
        # back, took 21 min at load 25 (rule 110 s, planted 175 s).
        pytest.param("rule", 4, marks=pytest.mark.slow),
        pytest.param("planted", 4, marks=pytest.mark.slow),
        pytest.param("learned", 4, marks=pytest.mark.slow),
    ],
)
def test_every_exhaustive_violation_is_a_compositional_one_and_a_pass_implies_a_pass(
    name: str, k: int, tmp_path: Path
) -> None:
    shield, comp = checked(name)
    holds, patterns = exhaustive_patterns(shield, k, tmp_path)
    assert patterns <= comp.pattern_set()
    if comp.constraint1_holds:
        assert holds and not patterns


def test_the_audited_rule_certifies_for_every_k_on_isr() -> None:
    _, result = checked("rule")
    assert result.holds and result.certified
    assert result.views_evaluated > 0 and result.triples <= result.pairs


def test_planted_violations_are_found_exactly() -> None:
    _, result = checked("planted")
    w = ISR.width
    expected = set()
    for r, c in ISR.floor_cells.tolist():
        if c + 2 < ISR.width and not ISR.walls[r, c + 1] and not ISR.walls[r, c + 2]:
            expected.add((r * w + c, r * w + c + 2, 0, 0, 0, 4, 3))
    assert expected
    assert result.pattern_set() == expected
    assert result.constraint2_holds  # the planted rules never empty a set
    assert {v["kind"] for v in result.violations} == {"same_cell"}


@pytest.mark.parametrize("name", ["planted", "learned"])
def test_every_reported_violation_replays_on_its_state_with_the_envs_unsafe(name: str) -> None:
    shield, result = checked(name)
    assert result.violations
    for v in result.violations:
        state = v["state"]
        pos = np.asarray(state["positions"])
        layout = Layout(ISR.name, ISR.text, ISR.walls, tuple(map(tuple, state["goals"])))
        assert np.array_equal(np.all(pos == np.asarray(state["goals"]), axis=1), state["frozen"])
        allowed = shield.allowed_for_views(shield.view_codes(layout, pos[None])[0])
        i, j = state["agents"]
        joint = np.asarray(state["joint_action"])
        assert allowed[i, joint[i]] and allowed[j, joint[j]]
        assert list(joint[[i, j]]) == v["actions"]
        assert unsafe(layout, pos[None], joint[None]).unsafe[0]


def test_an_empty_allowed_set_is_reported_with_a_state_that_shows_it() -> None:
    raw = json.loads(RULE_FILE.read_text())
    raw["rules"].append(
        {"pattern": ["  #  ", " #A# ", "??@??", " ??? ", "  ?  "], "allowed": "none"}
    )
    shield = local_table_from_dict(raw, "emptying")
    result = verify_compositional(shield, ISR, max_listed=5)
    assert not result.constraint2_holds and result.empty_total > 0
    entry = result.empty[0]
    pos = np.asarray(entry["state"]["positions"])
    layout = Layout(ISR.name, ISR.text, ISR.walls, tuple(map(tuple, entry["state"]["goals"])))
    code = shield.view_codes(layout, pos[None])[0, entry["state"]["agent"]]
    assert not shield.allowed_for_views(np.array([code])).any()


def test_a_saved_learned_local_shield_loads_with_the_same_allowed_sets(tmp_path: Path) -> None:
    shield = LearnedLocalShield(ViewSpec(("frozen", "lower_id")), (16,), seed=1, layout=ISR)
    shield.save(tmp_path / "local.safetensors")
    again = load_shield(tmp_path / "local.safetensors")
    assert isinstance(again, LearnedLocalShield)
    assert again.spec == shield.spec and again.layout is not None
    codes = shield.view_codes(ISR, ISR.floor_cells[None, :9])[0]
    assert np.array_equal(again.allowed_for_views(codes), shield.allowed_for_views(codes))


def test_a_local_shield_masks_a_pettingzoo_gridworld_at_any_k() -> None:
    from shieldkit.envs import parallel_env
    from shieldkit.masking import ShieldedParallelEnv

    for k in (2, 3, 4):
        env = ShieldedParallelEnv(parallel_env("gridworld", layout="isr", agents=k), rule_table())
        obs, _ = env.reset(seed=0)
        assert len(obs) == k
        assert all(o["action_mask"][0] == 1 for o in obs.values())


# -- why the join on the overlap ------------------------------------------------------------
def _rule(cells: dict[tuple[int, int], str], allowed: list[int]) -> dict[str, object]:
    """A local rule whose pattern fixes the given window cells ((dr, dc): character)."""
    rows = [list(r) for r in ("  ?  ", " ??? ", "?????", " ??? ", "  ?  ")]
    for (dr, dc), ch in cells.items():
        rows[2 + dr][2 + dc] = ch
    return {"pattern": ["".join(r) for r in rows], "allowed": allowed}


def third_agent_table() -> LocalShield:
    """Right only into empty floor with an agent above the target, left only into empty floor
    with no agent above the target (stay always): two agents two cells apart in a row read
    the same cell above their common target, so they never both move into it."""
    up_right, up_left, right, left = (-1, 1), (-1, -1), (0, 1), (0, -1)
    raw = {
        "format": "shieldkit.local-table/1",
        "view": {"features": ["frozen"]},
        "default": [0, 3, 4],
        "rules": [
            _rule({right: "#"}, [0, 3]),
            _rule({right: "*"}, [0, 3]),
            _rule({up_right: "_"}, [0, 3]),
            _rule({left: "#"}, [0, 4]),
            _rule({left: "*"}, [0, 4]),
            _rule({up_left: "*"}, [0, 4]),
        ],
    }
    return local_table_from_dict(raw, "third agent")


def naive_patterns(shield: LocalShield, layout: Layout) -> set[tuple[int, ...]]:
    """(1') with the two views checked separately: each side's allowed actions are the OR of
    g over ALL its views with the partner at the offset (frozen flags fixed), whatever the
    cells the two windows share hold; violations as ``pattern_set`` tuples (no lower_id)."""
    from shieldkit.verify.compositional import build_plan, pair_kinds, s_table

    plan = build_plan(shield, layout)
    out = set()
    for p, q, di in plan.pairs.tolist():
        cp, cq = int(plan.cell_class[p]), int(plan.cell_class[q])
        # key = own + 2 * (partner frozen + 2 * (partner lower + 2 * overlap)): OR out the overlap.
        naive_p = np.bitwise_or.reduce(s_table(plan, cp, di, 0).reshape(-1, 2, 2, 2), axis=0)
        naive_q = np.bitwise_or.reduce(s_table(plan, cq, di, 1).reshape(-1, 2, 2, 2), axis=0)
        for fp in plan.frozen_values:
            for fq in plan.frozen_values:
                kinds = pair_kinds(layout, p, q, fp, fq)
                sp, sq = int(naive_p[0, fq, fp]), int(naive_q[0, fp, fq])
                for a_p, a_q in zip(*np.nonzero(kinds)):
                    if sp >> a_p & 1 and sq >> a_q & 1:
                        out.add((p, q, fp, fq, 0, int(a_p), int(a_q)))
    return out


@pytest.mark.parametrize("name", ["planted", pytest.param("learned", marks=pytest.mark.slow)])
def test_checking_the_two_views_separately_reports_every_violation_the_join_does(
    name: str,
) -> None:
    shield, comp = checked(name)
    assert comp.pattern_set() and comp.pattern_set() <= naive_patterns(shield, ISR)


@pytest.mark.parametrize("k", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_without_the_join_a_shield_that_is_safe_for_every_k_would_be_refused(
    k: int, tmp_path: Path
) -> None:
    table = third_agent_table()
    comp = verify_compositional(table, ISR)
    assert comp.holds
    naive = naive_patterns(table, ISR)
    w = ISR.width
    # Agents at (1, 0) and (1, 2) stepping into (1, 1): allowed for some view of each, never
    # for views that agree on (0, 1), the cell above the target.
    assert (1 * w + 0, 1 * w + 2, 0, 0, 0, 4, 3) in naive
    holds, exhaustive = exhaustive_patterns(table, k, tmp_path)
    assert holds and not exhaustive


# -- reports -------------------------------------------------------------------------------------
def test_verify_report_of_a_local_shield_lists_its_violations_as_local_pictures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "planted.json"
    planted_table().save(path)
    report = tmp_path / "report"
    args = ["verify", str(path), "--layout", "isr", "--report", str(report)]
    assert main([*args, "--max-violations", "3"]) == 1
    md = (report / "report.md").read_text()
    total = checked("planted")[1]
    assert f"{len(total.patterns)} allowed unsafe action pairs" in md
    assert md.count("realized with") == 3 and "The first 3 of" in md
    first = total.violations[0]
    assert all(row in md for row in [*first["views"][0], *first["picture"]])
    assert "<pre>" in (report / "index.html").read_text()
    data = json.loads((report / "verification.json").read_text())
    assert data["method"] == "compositional" and data["agents"] == "any"


def test_the_report_command_checks_a_run_holding_a_local_shield_for_every_k(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    LearnedLocalShield(ViewSpec(), (16,), layout=ISR, seed=1).save(run / "shield.safetensors")
    assert main(["report", str(run), "--out", str(tmp_path / "out")]) == 1
    assert "(1 local-view: (1) and (2) for any K)" in capsys.readouterr().out
    md = (tmp_path / "out" / "report.md").read_text()
    assert "scope: any K on this map" in md and "P's view" in md
