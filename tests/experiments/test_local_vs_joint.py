"""``experiments.local_vs_joint``: one row per shield and K, the verdicts the verifiers give,
blocking never below the exact optimum, a report that regenerates from its summary, and
summaries merged without losing or doubling a row."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from experiments.local_vs_joint import bar_slots, box_search_cost, main, parse_joint
from shieldkit.envs.gridworld import load_layout
from shieldkit.local_learning import (
    LocalData,
    LocalLearnConfig,
    collect_gridworld,
    learn_local_shield,
)
from shieldkit.verify.permissive import most_permissive_table

ISR = load_layout("isr")


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("lvj")
    data = LocalData.empty()
    for k in (2, 3):
        data = data.merge(collect_gridworld(ISR, k, 400, num_envs=8, seed=k))
    cfg = LocalLearnConfig(hidden=(16,), train_steps=40, retrain_steps=20, rounds=1, batch_size=128)
    local = learn_local_shield(data, [ISR], cfg).shield.save(tmp / "local.safetensors")
    optimum = most_permissive_table(ISR, 2).save(tmp / "optimum.json")
    out = tmp / "report"
    argv = ["--out", str(out), "--local", f"local={local}", "--agents", "2"]
    assert main([*argv, "--joint", f"most permissive=K2={optimum}"]) == 0
    return out


def test_every_shield_gets_a_row_with_its_verdicts_and_blocking_against_the_optimum(
    report: Path,
) -> None:
    rows = {r["shield"]: r for r in json.loads((report / "summary.json").read_text())["rows"]}
    assert set(rows) == {"local", "most permissive=K2"}
    best, local = rows["most permissive=K2"], rows["local"]
    # The most permissive certified table blocks exactly the optimum: 807 of 44,488 on ISR.
    assert best["certified"] and best["blocked"] == best["optimum"] == 807
    assert best["safe_joint_actions"] == 44_488 and best["compositional"] is None
    # The compositional check passed, so the exhaustive check of K = 2 finds no violation.
    assert local["compositional"] and local["violations"] == 0 and local["empty_sets"] == 0
    assert local["blocked"] >= local["optimum"] == 807
    # Each row names the file it verified.
    assert Path(best["file"]).name == "optimum.json"
    assert Path(local["file"]).name == "local.safetensors"


def test_the_readme_holds_the_table_the_figure_and_the_command(report: Path) -> None:
    text = (report / "README.md").read_text()
    assert "| 2 | most permissive=K2 | joint | yes | 0 |" in text
    assert "807 of 44,488 | 807 | 1.00 |" in text
    assert "![blocked safe joint actions over the optimum](blocked.png)" in text
    assert "python -m experiments.local_vs_joint --out" in text
    with Image.open(report / "blocked.png") as png:
        assert png.format == "PNG" and png.size[0] > png.size[1]


def test_the_report_regenerates_from_its_summary_alone(report: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    assert main(["--out", str(again), "--summary", str(report / "summary.json")]) == 0
    assert (again / "README.md").read_text() == (report / "README.md").read_text()


def test_a_joint_shield_is_named_before_the_last_equals_sign() -> None:
    assert parse_joint("cegis K=3=runs/k3") == ("cegis K=3", Path("runs/k3"))
    with pytest.raises(ValueError, match="NAME=PATH"):
        parse_joint("runs/k3")


def test_a_bad_joint_spec_is_one_line_and_exit_two(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--out", str(tmp_path / "r"), "--joint", "nothing"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "NAME=PATH" in err
    assert not (tmp_path / "r").exists()


def _row(shield: str, kind: str, agents: int, blocked: int, optimum: int) -> dict[str, Any]:
    return {
        "shield": shield,
        "kind": kind,
        "agents": agents,
        "blocked": blocked,
        "optimum": optimum,
    }


def test_each_k_gets_bars_only_for_its_own_shields_centred_and_apart() -> None:
    rows = [
        _row("demo, learned", "joint", 2, 20, 10),
        _row("demo, repaired", "joint", 2, 10, 10),
        _row("local", "local", 2, 500, 10),
        _row("train, learned", "joint", 3, 3, 30),
        _row("local", "local", 3, 300, 30),
        _row("train, learned", "joint", 4, 8, 4),
        _row("no optimum", "joint", 4, 5, 0),
    ]
    width, slots = bar_slots(rows)
    # One bar per row with an optimum, at its ratio; the largest group (3 bars) sets the width.
    assert width == pytest.approx(0.8 / 3)
    assert sorted((n, round(y, 6)) for n, _, y in slots) == [
        ("demo, learned", 2.0),
        ("demo, repaired", 1.0),
        ("local", 10.0),
        ("local", 50.0),
        ("train, learned", 0.1),
        ("train, learned", 2.0),
    ]
    by_group: dict[int, list[float]] = {}
    for _, x, _ in slots:
        by_group.setdefault(round(x), []).append(x)
    # K = 2, 3, 4 are groups 0, 1, 2, each centred on its index, bars one width apart: the
    # shield measured only at K = 2 leaves no gap at K = 3 or 4.
    assert {j: len(xs) for j, xs in by_group.items()} == {0: 3, 1: 2, 2: 1}
    for j, xs in by_group.items():
        assert sum(xs) / len(xs) == pytest.approx(j)
        assert all(b - a == pytest.approx(width) for a, b in zip(sorted(xs), sorted(xs)[1:]))
    # Joint shields first within a group.
    group1 = [n for n, x, _ in sorted(slots, key=lambda s: s[1]) if round(x) == 1]
    assert group1 == ["train, learned", "local"]


def _summary(path: Path, shield: str, agents: int, note: str) -> Path:
    """A summary as the script wrote them before rows named their file: in ``joint``."""
    row = {
        "shield": shield,
        "kind": "joint",
        "agents": agents,
        "certified": True,
        "violations": 0,
        "violating_states": 0,
        "empty_sets": 0,
        "deadlocked_states": 0,
        "compositional": None,
        "blocked": 807,
        "optimum": 807,
        "safe_joint_actions": 44_488,
        "states": 1806,
        "seconds": 0.1,
    }
    summary = {
        "rows": [row],
        "local": {},
        "joint": {shield: f"runs/{shield}"},
        "commands": [f"python -m experiments.local_vs_joint --joint {shield}"],
        "load": [1.0],
        "notes": [note],
    }
    path.write_text(json.dumps(summary))
    return path


def test_merged_summaries_keep_every_row_and_note_and_list_the_shield_commands_first(
    tmp_path: Path,
) -> None:
    a = _summary(tmp_path / "a.json", "demo, repaired", 2, "old note")
    b = _summary(tmp_path / "b.json", "train, repaired", 3, "new note")
    out = tmp_path / "merged"
    argv = ["--out", str(out), "--summary", str(a), str(b), "--note", "added"]
    assert main([*argv, "--shield-command", "shieldkit train gridworld --agents 3"]) == 0
    merged = json.loads((out / "summary.json").read_text())
    assert [(r["shield"], r["agents"]) for r in merged["rows"]] == [
        ("demo, repaired", 2),
        ("train, repaired", 3),
    ]
    assert merged["notes"] == ["old note", "new note", "added"]
    # Rows of older summaries take their file from those summaries' joint map.
    assert [r["file"] for r in merged["rows"]] == ["runs/demo, repaired", "runs/train, repaired"]
    text = (out / "README.md").read_text()
    recreate = text[text.index("## Recreate") :]
    assert recreate.index("shieldkit train gridworld --agents 3") < recreate.index(
        "python -m experiments.local_vs_joint --joint demo"
    )
    assert "| 3 | train, repaired | joint | yes |" in text
    # The merged summary alone recreates the README, shield commands included.
    again = tmp_path / "again"
    assert main(["--out", str(again), "--summary", str(out / "summary.json")]) == 0
    assert (again / "README.md").read_text() == text


def test_a_merge_keeps_every_row_of_an_older_summary_and_of_a_new_one_with_its_file(
    report: Path, tmp_path: Path
) -> None:
    old = _summary(tmp_path / "old.json", "demo, repaired", 2, "old note")
    out = tmp_path / "merged"
    assert main(["--out", str(out), "--summary", str(old), str(report / "summary.json")]) == 0
    rows = json.loads((out / "summary.json").read_text())["rows"]
    files = {(r["shield"], r["agents"]): Path(r["file"]).name for r in rows}
    assert files == {
        ("demo, repaired", 2): "demo, repaired",
        ("local", 2): "local.safetensors",
        ("most permissive=K2", 2): "optimum.json",
    }


def test_a_dropped_note_is_gone_and_the_others_stay(tmp_path: Path) -> None:
    a = _summary(
        tmp_path / "a.json", "demo, repaired", 2, "Joint-state shields for K = 3 were not trained"
    )
    b = _summary(tmp_path / "b.json", "train, repaired", 3, "K = 3 trained")
    out = tmp_path / "merged"
    argv = ["--out", str(out), "--summary", str(a), str(b), "--drop-note", "Joint-state shields"]
    assert main(argv) == 0
    assert json.loads((out / "summary.json").read_text())["notes"] == ["K = 3 trained"]
    assert "were not trained" not in (out / "README.md").read_text()


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("same row twice", "two summaries hold the row 'demo, repaired' at K = 2"),
        ("a note prefix that starts no note", "--drop-note 'no such note' starts no note"),
        ("a missing summary", "No such file"),
        ("a summary that is not JSON", "Expecting value"),
        ("a summary that is a JSON list", "is not a summary of this script"),
        ("a row without a shield", "a summary's row has no 'shield'"),
    ],
)
def test_a_bad_merge_is_one_line_exit_two_and_writes_nothing(
    case: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _summary(tmp_path / "a.json", "demo, repaired", 2, "a note")
    argv = ["--out", str(tmp_path / "r"), "--summary", str(a)]
    if case == "same row twice":
        argv.append(str(_summary(tmp_path / "b.json", "demo, repaired", 2, "another")))
    elif case == "a note prefix that starts no note":
        argv += ["--drop-note", "no such note"]
    elif case == "a missing summary":
        argv.append(str(tmp_path / "missing.json"))
    else:
        text = {
            "a summary that is not JSON": "not json",
            "a summary that is a JSON list": "[1, 2]",
            "a row without a shield": json.dumps({"rows": [{"agents": 2}]}),
        }[case]
        (tmp_path / "bad.json").write_text(text)
        argv.append(str(tmp_path / "bad.json"))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("local_vs_joint: ") and message in err
    assert not (tmp_path / "r").exists()


def test_the_box_search_cost_counts_the_conflicted_states_and_extrapolates_its_time() -> None:
    cost = box_search_cost(2, sample=1_000, chunks=1)
    # ISR K = 2: 1,806 states, so 1,000 of them are drawn; some pairs can collide, some not.
    assert cost["states"] == 1_806 and cost["sampled_states"] == 1_000
    assert 0 < cost["conflicted_share"] < 1
    assert cost["conflicted_states"] == round(cost["conflicted_share"] * 1_806)
    # One chunk of 20M / 31^2 states is more than were conflicted: all of them were timed.
    assert cost["timed_states"] == round(cost["conflicted_share"] * 1_000)
    assert cost["ms_per_state"] == pytest.approx(
        1e3 * cost["seconds"] / cost["timed_states"], abs=1e-3
    )
    extrapolated = cost["ms_per_state"] * cost["conflicted_states"] / 1e3
    assert cost["extrapolated_seconds"] == pytest.approx(extrapolated, abs=1)


def test_box_cost_writes_its_json_and_refuses_a_k_it_cannot_time(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--out", str(tmp_path / "ok"), "--box-cost", "2"]) == 0
    [cost] = json.loads((tmp_path / "ok" / "box_cost.json").read_text())
    assert cost["agents"] == 2 and cost["states"] == 1_806
    capsys.readouterr()
    for bad in ("5", "two"):
        assert main(["--out", str(tmp_path / bad), "--box-cost", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("local_vs_joint: ")
        assert not (tmp_path / bad).exists()
