"""``experiments.local_vs_joint``: one row per shield and K, the verdicts the verifiers give,
blocking never below the exact optimum, and a report that regenerates from its summary."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from PIL import Image

from experiments.local_vs_joint import main, parse_joint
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
