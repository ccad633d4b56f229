"""``shieldkit verify``: exit codes, JSON, learned shields end to end, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from shieldkit.cli import main
from shieldkit.envs.gridworld import load_layout
from shieldkit.shield_io import save_shield
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.permissive import most_permissive_table
from tests.helpers import isr_learned_shield, one_line_error

ISR = load_layout("isr")


def test_a_certified_table_shield_exits_zero_with_every_method(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = most_permissive_table(ISR, 2).save(tmp_path / "best.json")
    for method in ("exhaustive", "z3", "both"):
        out = tmp_path / f"{method}.json"
        assert main(["verify", str(path), "--method", method, "--json", str(out)]) == 0
        data = json.loads(out.read_text())
        assert data["method"] == method and data["constraint1"]["holds"]
        assert data["liveness"]["holds"] and data["states_checked"] == 1806
        assert (data["agreement"] is not None) == (method == "both")
    out = capsys.readouterr().out
    assert "CERTIFIED" in out and "must block 807" in out


def test_a_stay_only_table_is_not_certified_and_exits_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = stay_only(ISR, 2).save(tmp_path / "stay.json")
    assert main(["verify", str(path), "--method", "both"]) == 1
    out = capsys.readouterr().out
    assert "1,805 states deadlocked by the shield" in out and "NOT CERTIFIED" in out
    assert not (tmp_path / "stay.certificate.json").exists()


def test_a_certificate_round_trips_and_a_changed_byte_breaks_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    # A table shield stands in for a run's shield file: load_shield reads either.
    shield_path = run / "shield.safetensors"
    shield_path.write_text(json.dumps(most_permissive_table(ISR, 2).to_json()))
    assert main(["verify", str(run), "--method", "both"]) == 0
    cert_path = run / "certificate.json"
    cert = json.loads(cert_path.read_text())
    assert cert["format"] == "shieldkit.certificate/1" and cert["verdict"] == "certified"
    assert cert["methods"] == ["exhaustive", "z3"] and cert["agreement"] is True
    assert cert["properties"] == {"constraint1": True, "constraint2": True, "liveness": True}
    assert cert["layout_text"] == ISR.text and cert["agents"] == 2 and cert["threshold"] == 0.5
    assert cert["states_checked"] == 1806 and cert["shield"]["dtype"] == "table"
    assert {"shieldkit", "torch", "z3-solver", "numpy"} <= set(cert["versions"])
    capsys.readouterr()
    assert main(["verify", str(run), "--certificate", str(cert_path)]) == 0
    assert "re-checked" in capsys.readouterr().out
    # One byte changed (a space added to the JSON) is another file: refused, exit 1.
    shield_path.write_text(shield_path.read_text() + " ")
    assert main(["verify", str(run), "--certificate", str(cert_path)]) == 1
    err = capsys.readouterr().err
    assert "SHA-256" in err and err.count("\n") == 1


def test_a_certificate_of_a_learned_shield_records_its_dtype(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.verify.certificate import build_certificate
    from shieldkit.verify.command import verify_shield

    table = most_permissive_table(ISR, 2)
    path = table.save(tmp_path / "t.json")
    result = verify_shield(table, "exhaustive")
    cert = build_certificate(result, table, path)
    assert cert["methods"] == ["exhaustive"] and cert["agreement"] is None
    with pytest.raises(ValueError, match="certified"):
        build_certificate(verify_shield(stay_only(ISR, 2)), stay_only(ISR, 2), path)
    learned = isr_learned_shield()
    assert next(learned.parameters()).dtype == torch.float32
    from shieldkit.verify.certificate import shield_dtype

    assert shield_dtype(learned) == "float32"


def test_a_bad_certificate_file_is_exit_two_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = most_permissive_table(ISR, 2).save(tmp_path / "t.json")
    bad = tmp_path / "cert.json"
    bad.write_text("{not json")
    assert main(["verify", str(path), "--certificate", str(bad)]) == 2
    assert "not a certificate" in one_line_error(capsys)
    assert main(["verify", str(path), "--certificate", str(tmp_path / "none.json")]) == 2
    assert "not found" in one_line_error(capsys)


def test_a_violating_table_shield_exits_one_and_lists_the_violation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    states = np.array([[[1, 4], [1, 5]]])
    masks = np.zeros((1, 2, 5), dtype=bool)
    masks[0, 0, 4] = masks[0, 1, 3] = True
    default = np.zeros((2, 5), dtype=bool)
    default[:, 0] = True
    path = TableShield(ISR, 2, states, masks, default).save(tmp_path / "swap.json")
    out = tmp_path / "v.json"
    assert main(["verify", str(path), "--method", "both", "--json", str(out)]) == 1
    data = json.loads(out.read_text())
    assert data["constraint1"]["violations"] == [
        {
            "positions": [[1, 4], [1, 5]],
            "joint_action": [4, 3],
            "kind": "swap",
            "agents": [0, 1],
            "actions": [4, 3],
        }
    ]
    assert data["agreement"]["agree"] is True
    assert "VIOLATION FOUND" in capsys.readouterr().out


def test_z3_lists_the_first_max_violations_with_the_exact_counts_of_the_exhaustive_check(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = save_shield(isr_learned_shield(), tmp_path / "s.safetensors")
    full, cut, every = tmp_path / "full.json", tmp_path / "cut.json", tmp_path / "every.jsonl"
    assert main(["verify", str(path), "--max-violations", "-1", "--json", str(full)]) == 1
    args = ["verify", str(path), "--method", "z3", "--max-violations", "2", "--json", str(cut),
            "--all-violations", str(every)]  # fmt: skip
    assert main(args) == 1
    expected = json.loads(full.read_text())["constraint1"]["violations"]
    listed = json.loads(cut.read_text())["constraint1"]
    assert len(expected) > 2 and len(listed["violations"]) == 2
    assert (listed["listed"], listed["count"]) == (2, len(expected))
    assert listed["violating_states"] == len({json.dumps(v["positions"]) for v in expected})
    written = [json.loads(line) for line in every.read_text().splitlines()]
    key = json.dumps
    assert sorted(map(key, written)) == sorted(map(key, expected))
    assert f"every one in {every}" in capsys.readouterr().out


def test_a_learned_shield_from_a_ci_training_run_round_trips_through_both_methods(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert main(["train", "gridworld", "--preset", "ci", "--out", str(run), "--no-progress"]) == 0
    results = {}
    # ``both`` runs z3 and the exhaustive check and records their agreement, so a third run of
    # z3 alone would repeat its z3 query (z3 alone against the exhaustive lists:
    # test_z3_lists_the_first_max_violations_with_the_exact_counts_of_the_exhaustive_check).
    for target, method in ((run, "both"), (run / "shield.safetensors", "exhaustive")):
        out = tmp_path / f"{method}.json"
        code = main(["verify", str(target), "--method", method, "--json", str(out)])
        data = json.loads(out.read_text())
        holds = all(data[k]["holds"] for k in ("constraint1", "constraint2", "liveness"))
        assert code == (0 if holds else 1)
        results[method] = data
    keys = lambda d: sorted(map(str, d["constraint1"]["violations"]))  # noqa: E731
    assert keys(results["exhaustive"]) == keys(results["both"])
    assert results["both"]["agreement"]["agree"] is True
    assert 0.0 <= results["both"]["margin"] <= 0.5
    capsys.readouterr()


def test_a_saved_learned_shield_verifies_the_same_as_in_memory(tmp_path: Path) -> None:
    from shieldkit.verify.command import verify_shield

    shield = isr_learned_shield(seed=3)
    path = save_shield(shield, tmp_path / "s.safetensors")
    out = tmp_path / "v.json"
    code = main(["verify", str(path), "--json", str(out)])
    direct = verify_shield(shield, "exhaustive")
    data = json.loads(out.read_text())
    assert code == (0 if direct.holds else 1)
    assert data["constraint1"] == direct.to_json()["constraint1"]
    assert data["margin"] == pytest.approx(direct.margin)


def test_a_missing_path_is_exit_two_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(tmp_path / "nothing.safetensors")]) == 2
    assert "nothing.safetensors" in one_line_error(capsys)


def test_a_corrupted_shield_file_is_exit_two_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = save_shield(isr_learned_shield(), tmp_path / "shield.safetensors")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert main(["verify", str(path)]) == 2
    one_line_error(capsys)
    path.write_bytes(b"\x00garbage" * 10)
    assert main(["verify", str(path), "--method", "z3"]) == 2
    one_line_error(capsys)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        (
            {"states": [{"positions": [[0, 0], [1, 1]], "allowed": [[0], [0]]}]},
            "state 0: agent 0 at (0, 0) is on a wall",
        ),
        ({"layout": "atlantis"}, "unknown gridworld layout 'atlantis'"),
    ],
)
def test_a_bad_table_is_exit_two_naming_the_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], table: dict[str, object], message: str
) -> None:
    raw = {"format": "shieldkit.table/1", "env": "gridworld", "layout": "isr", "agents": 2,
           "default": "all", "states": []}  # fmt: skip
    raw.update(table)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(raw))
    assert main(["verify", str(path), "--method", "both"]) == 2
    assert message in one_line_error(capsys)


def test_a_shield_whose_environment_does_not_match_is_exit_two(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Observation size that does not fit ISR with two agents.
    path = save_shield(isr_learned_shield(dim=30), tmp_path / "odd.safetensors")
    assert main(["verify", str(path)]) == 2
    assert "observation size 30" in one_line_error(capsys)
    # A run directory whose config.json names another environment.
    run = tmp_path / "run"
    run.mkdir()
    save_shield(isr_learned_shield(), run / "shield.safetensors")
    (run / "config.json").write_text(json.dumps({"env": "overcooked", "agents": 2}))
    assert main(["verify", str(run)]) == 2
    assert "env 'overcooked'" in one_line_error(capsys)


def test_the_handler_accepts_a_z3_query_choice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import argparse

    from shieldkit.verify.command import run_verify_command

    # An 11-cell map (110 states): z3's per-state query on ISR's 1,806 states takes seconds.
    (tmp_path / "small.txt").write_text("0.1.\n.#..\n..2.\n")
    path = most_permissive_table(load_layout(str(tmp_path / "small.txt")), 2).save(
        tmp_path / "best.json"
    )
    out = tmp_path / "v.json"
    args = argparse.Namespace(
        path=str(path), method="z3", json=str(out), report=None, episodes=None, seed=0,
        z3_query="per_state", certificate=None, certificate_out=str(tmp_path / "c.json"),
    )  # fmt: skip
    assert run_verify_command(args) == 0
    assert json.loads(out.read_text())["method"] == "z3"
    args.z3_query = "sideways"
    with pytest.raises(ValueError, match="unknown z3 query"):
        run_verify_command(args)
    capsys.readouterr()


def test_episodes_on_a_gridworld_shield_is_refused_with_a_hint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = most_permissive_table(ISR, 2).save(tmp_path / "best.json")
    assert main(["verify", str(path), "--episodes", "5"]) == 2
    assert "enumerates every state" in one_line_error(capsys)
