"""``shieldkit verify`` of a local-view shield (``verify.local_command``): the compositional
check from the command line, its "any K on this map" certificate and its re-check, and every
flag it refuses (exit 2, one line)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shieldkit.cli import main
from shieldkit.verify.fleet_audit import KIND
from tests.helpers import RULE_FILE, one_line, planted_table

SHELVES = "type octile\nheight 4\nwidth 7\nmap\n.......\n.@@.@@.\n.@@.@@.\n.......\n"
"""A MovingAI map of two shelf pairs between aisles (few window classes: a fast check)."""


@pytest.mark.parametrize(("table", "code"), [(RULE_FILE, 0), (None, 1)])
def test_verify_checks_a_local_shield_on_a_movingai_map(
    table: Path | None, code: int, tmp_path: Path
) -> None:
    path = table
    if path is None:
        path = tmp_path / "planted.json"
        planted_table().save(path)
    (tmp_path / "shelves.map").write_text(SHELVES)
    out = tmp_path / "result.json"
    args = [
        "verify", str(path), "--layout", str(tmp_path / "shelves.map"), "--json", str(out),
        "--certificate-out", str(tmp_path / "cert.json"), "--max-violations", "3",
    ]  # fmt: skip
    assert main(args) == code
    result = json.loads(out.read_text())
    assert result["constraint1"]["holds"] is (code == 0)
    assert result["floor_cells"] == 20
    assert (tmp_path / "cert.json").exists() is (code == 0)


def test_an_unknown_layout_names_both_kinds_of_map(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["verify", str(RULE_FILE), "--layout", "nowhere-9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown gridworld layout" in err[0] and "fleet map" in err[0]


def test_a_broken_movingai_map_is_exit_two_naming_its_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "bad.map").write_text(SHELVES.replace("height 4", "height 5"))
    assert main(["verify", str(RULE_FILE), "--layout", str(tmp_path / "bad.map")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.map" in err[0] and "octile" not in err[0].split(":")[0]


def test_verify_certifies_the_rule_for_any_k_and_writes_a_scoped_certificate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "rule.json"
    target.write_text(RULE_FILE.read_text())
    assert main(["verify", str(target), "--layout", "isr", "--json", str(tmp_path / "v.json")]) == 0
    cert = json.loads((tmp_path / "rule.certificate.json").read_text())
    assert cert["scope"] == "any K on this map" and cert["agents"] == "any"
    assert cert["view"]["features"] == ["frozen"] and len(cert["conditions"]) == 2
    assert json.loads((tmp_path / "v.json").read_text())["constraint1"]["holds"]
    args = ["verify", str(target), "--certificate", str(tmp_path / "rule.certificate.json")]
    assert main(args) == 0
    target.write_text(RULE_FILE.read_text().replace('"default": "all"', '"default": [0, 1]'))
    assert main(args) == 1


def test_verify_with_agents_checks_every_state_and_reports_liveness(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The rule deadlocks two agents in facing dead ends (ISR [[0, 1], [1, 0]]): exit 1.
    assert main(["verify", str(RULE_FILE), "--layout", "isr", "--agents", "2"]) == 1
    out = capsys.readouterr().out
    assert "K=2" in out and "deadlocked" in out


def test_verify_of_a_violating_local_table_exits_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "planted.json"
    planted_table().save(path)
    assert main(["verify", str(path), "--layout", "isr"]) == 1
    assert "VIOLATED" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--layout", "nosuch"], "unknown gridworld layout"),
        (["--layout", "isr", "--agents", "9"], "supports 1 to 4 agents"),
        (["--layout", "isr", "--method", "z3"], "--agents K"),
        ([], "records no map"),
    ],
)
def test_bad_local_verify_input_is_exit_two_with_one_line(
    extra: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(RULE_FILE), *extra]) == 2
    assert needle in one_line(capsys)


def test_a_local_table_with_a_bad_pattern_is_exit_two_naming_the_rule(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw = json.loads(RULE_FILE.read_text())
    raw["rules"][3]["pattern"][1] = " ?Z? "
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(raw))
    assert main(["verify", str(path), "--layout", "isr"]) == 2
    assert "rule 3: pattern row 2, column 3" in one_line(capsys)


def test_layout_on_a_joint_state_shield_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.table import stay_only

    path = tmp_path / "stay.json"
    stay_only("isr", 2).save(path)
    assert main(["verify", str(path), "--layout", "isr"]) == 2
    assert "local-view shields" in one_line(capsys)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("env_config", {"freeze_on_goal": False}),
        ("verdict", "NOT certified"),
        ("pairs_checked", 1),
        ("views_evaluated", 7),
        ("view", {"radius": 1}),
        ("conditions", ["anything"]),
        ("threshold", 0.25),
        ("properties", {"constraint1": True, "constraint2": False, "liveness": None}),
    ],
)
def test_every_field_of_an_any_k_certificate_is_re_derived(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], field: str, value: object
) -> None:
    target = tmp_path / "rule.json"
    target.write_text(RULE_FILE.read_text())
    assert main(["verify", str(target), "--layout", "isr"]) == 0
    cert_path = tmp_path / "rule.certificate.json"
    cert = json.loads(cert_path.read_text())
    cert[field] = value
    cert_path.write_text(json.dumps(cert))
    capsys.readouterr()
    assert main(["verify", str(target), "--certificate", str(cert_path)]) == 1
    assert field in one_line(capsys)


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--chunk-size", "0"], "--chunk-size must be a positive number of triples"),
        (["--address", "127.0.0.1:1"], "--address is for --backend ray"),
        (["--audit-agents", "3", "--backend", "ray"], "not an option of the liveness audit"),
        (["--audit-agents", "2", "--address", "127.0.0.1:1"], "--address is not an option"),
        (["--audit-agents", "2", "--chunk-size", "4"], "--chunk-size is not an option"),
        (["--chunk-size", "-3"], "got -3"),
    ],
)
def test_bad_sharding_flags_of_the_compositional_check_are_exit_two(
    extra: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(RULE_FILE), "--layout", "isr", *extra]) == 2
    assert needle in one_line(capsys)


def test_a_local_verify_report_may_not_overwrite_the_shield(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "rule.json"
    path.write_text(RULE_FILE.read_text())
    assert main(["verify", str(path), "--layout", "isr", "--json", str(path)]) == 2
    one_line(capsys)
    assert path.read_text() == RULE_FILE.read_text()


@pytest.mark.parametrize(
    "extra",
    [
        ["--episodes", "5"],
        ["--policy", "run"],
        ["--work-dir", "w"],
        ["--all-violations", "every.jsonl"],
    ],
)
def test_a_flag_of_the_exhaustive_check_is_refused_by_the_compositional_one(
    extra: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [a if a.startswith("--") or a.isdigit() else str(tmp_path / a) for a in extra]
    assert main(["verify", str(RULE_FILE), "--layout", "isr", *args]) == 2
    assert f"{extra[0]} is not an option of the compositional check" in one_line(capsys)
    assert list(tmp_path.iterdir()) == []


def test_a_certificate_whose_goal_rule_is_not_a_boolean_is_exit_two(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "rule.json"
    target.write_text(RULE_FILE.read_text())
    assert main(["verify", str(target), "--layout", "isr"]) == 0
    cert_path = tmp_path / "rule.certificate.json"
    cert = json.loads(cert_path.read_text())
    cert["env_config"]["freeze_on_goal"] = "yes"
    cert_path.write_text(json.dumps(cert))
    capsys.readouterr()
    assert main(["verify", str(target), "--certificate", str(cert_path)]) == 2
    assert "env_config.freeze_on_goal must be true or false" in one_line(capsys)


def test_the_summary_json_and_certificate_agree_on_a_passing_rule(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "rule.json"
    target.write_text(RULE_FILE.read_text())
    cert_out = tmp_path / "c.json"
    args = ["verify", str(target), "--layout", "isr", "--json", str(tmp_path / "v.json")]
    assert main([*args, "--certificate-out", str(cert_out)]) == 0
    out = capsys.readouterr().out
    assert f"certificate {cert_out}" in out
    assert not (tmp_path / "rule.certificate.json").exists()
    result = json.loads((tmp_path / "v.json").read_text())
    cert = json.loads(cert_out.read_text())
    assert result["method"] == "compositional" and result["agents"] == "any"
    assert result["constraint1"]["holds"] and cert["scope"] == "any K on this map"


def test_a_certificate_out_in_a_missing_directory_gets_that_directory_as_json_does(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "rule.json"
    target.write_text(RULE_FILE.read_text())
    cert_out = tmp_path / "missing" / "deeper" / "c.json"
    assert main(["verify", str(target), "--layout", "isr", "--certificate-out", str(cert_out)]) == 0
    assert json.loads(cert_out.read_text())["scope"] == "any K on this map"
    assert not list(cert_out.parent.glob("*.tmp"))


# -- the liveness audit (run_fleet_audit) ---------------------------------------------------
def test_verify_runs_the_audit_and_labels_it_a_statistical_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "audit.json"
    args = ["verify", str(RULE_FILE), "--layout", "isr", "--audit-agents", "2"]
    args += ["--audit-episodes", "40", "--audit-steps", "80", "--json", str(out)]
    assert main(args) == 1  # the dead-end deadlock
    text = capsys.readouterr().out
    assert KIND in text and "95% Wilson interval" in text and "deadlocks" in text
    result = json.loads(out.read_text())
    assert result["kind"] == KIND and result["method"] == "fleet-audit"
    assert result["episodes"] == 40 and result["steps"] == 80
    assert result["success"]["interval_method"] == "wilson"
    assert result["deadlocks"]["episodes"] == len(result["deadlocks"]["listed"]) > 0
    assert not list(tmp_path.glob("*.certificate.json"))


def test_an_audit_without_a_counterexample_exits_zero(tmp_path: Path) -> None:
    args = ["verify", str(RULE_FILE), "--layout", "isr", "--audit-agents", "1"]
    assert main([*args, "--audit-episodes", "5", "--audit-steps", "3000"]) == 0


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--audit-agents", "0"], "audit agents must be at least 1"),
        (["--audit-agents", "2", "--audit-episodes", "0"], "audit episodes must be at least 1"),
        (["--audit-agents", "2", "--audit-steps", "-1"], "audit steps must be at least 1"),
        (["--audit-steps", "5"], "need --audit-agents K"),
        (["--audit-agents", "30"], "43 free cells"),
        (["--audit-agents", "2", "--agents", "2"], "--agents is not an option of the liveness"),
        (["--audit-agents", "2", "--certificate-out", "c.json"], "writes no certificate"),
        (["--audit-agents", "2", "--work-dir", "w"], "--work-dir is not an option"),
    ],
)
def test_bad_audit_input_is_exit_two_with_one_line(
    extra: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(RULE_FILE), "--layout", "isr", *extra]) == 2
    assert needle in one_line(capsys)
