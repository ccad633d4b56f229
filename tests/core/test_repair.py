"""``shieldkit repair``: failing gridworld shields come out certified, inputs are never touched."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from shieldkit.cli import main
from shieldkit.envs.gridworld import Layout, load_layout, obs_dim
from shieldkit.exception_table import ExceptionShield
from shieldkit.repair import RepairConfig, certified_targets, repair
from shieldkit.shield import LearnedShield, ShieldConfig, ShieldNetConfig, shield_architecture
from shieldkit.shield_io import load_shield, save_shield
from shieldkit.shield_meta import ShieldMeta
from shieldkit.table import TableShield, stay_only
from shieldkit.verify.evaluation import evaluate_shield
from shieldkit.verify.exhaustive import verify_exhaustive

ISR = load_layout("isr")
SMALL = Layout.parse("0.1.\n.#..\n..2.\n", "small")  # 110 states for K = 2


def allow_everything(layout: Layout = ISR) -> TableShield:
    return TableShield(layout, 2, np.zeros((0, 2, 2)), np.zeros((0, 2, 5)), np.ones((2, 5), bool))


def learned(layout: Layout, seed: int = 0) -> LearnedShield:
    """A small random LearnedShield (hidden 32-32): it permits many collisions."""
    config = ShieldConfig(network=ShieldNetConfig(hidden=(32, 32)))
    d = obs_dim(layout, 2)
    meta = ShieldMeta(
        env_id="gridworld", layout=layout.name, layout_text=layout.text, agents=2,
        num_actions=5, obs_dim=d, state_dim=d, env_config={"freeze_on_goal": True},
        architecture=shield_architecture(config),
    )  # fmt: skip
    torch.manual_seed(seed)
    return LearnedShield(meta, config)


def test_the_targets_of_an_allow_everything_table_are_the_most_permissive_certified_sets() -> None:
    ev = evaluate_shield(allow_everything())
    targets = certified_targets(ISR, ev.states, ev.allowed)
    result = verify_exhaustive(TableShield(ISR, 2, ev.states, targets, np.zeros((2, 5), bool)))
    assert result.certified and result.conservativeness_count == 807


def test_repairing_a_table_keeps_it_a_table_and_certifies_it() -> None:
    for shield in (allow_everything(), stay_only(ISR, 2)):
        outcome = repair(shield)
        assert isinstance(outcome.shield, TableShield)
        assert not outcome.before.certified and outcome.certified
        assert outcome.after.agreement is not None and outcome.after.agreement.agree


def test_a_repaired_learned_shield_is_certified_and_round_trips_through_its_file(
    tmp_path: Path,
) -> None:
    shield = learned(SMALL)
    assert not verify_exhaustive(shield).certified
    outcome = repair(shield, RepairConfig(rounds=1, steps_per_round=20))
    assert outcome.certified
    assert outcome.weight_change is None or outcome.weight_change >= 0
    path = save_shield(outcome.shield, tmp_path / "repaired.safetensors")
    loaded = load_shield(path)
    if outcome.exception_states:
        assert isinstance(loaded, ExceptionShield)
        assert len(loaded.states) == outcome.exception_states
    result = verify_exhaustive(loaded)
    assert result.certified
    ev = evaluate_shield(outcome.shield)
    assert np.array_equal(evaluate_shield(loaded).allowed, ev.allowed)


@pytest.mark.parametrize("permissive", [True, False])
def test_only_the_exception_table_changes_the_sets_of_the_states_it_lists(
    permissive: bool,
) -> None:
    shield = learned(SMALL, seed=1)
    outcome = repair(shield, RepairConfig(rounds=0, permissive=permissive))
    assert isinstance(outcome.shield, ExceptionShield) and outcome.weight_change is None
    before, after = evaluate_shield(shield), evaluate_shield(outcome.shield)
    changed = (before.allowed != after.allowed).any(axis=(1, 2))
    listed = {tuple(map(tuple, s)) for s in outcome.shield.states}
    assert {tuple(map(tuple, s)) for s in before.states[changed]} <= listed
    if permissive:
        return
    # Without the permissive step, in violating states actions are only removed.
    violating = {v.positions for v in outcome.before.violations}
    for n, s in enumerate(before.states):
        if tuple(map(tuple, s)) in violating:
            assert not (after.allowed[n] & ~before.allowed[n]).any()


def test_a_file_with_exception_tensors_but_no_announcement_is_refused(tmp_path: Path) -> None:
    from safetensors.torch import load, save

    outcome = repair(learned(SMALL, seed=2), RepairConfig(rounds=0))
    path = save_shield(outcome.shield, tmp_path / "r.safetensors")
    data = path.read_bytes()
    tensors = load(data)
    meta = json.loads(data[8 : 8 + int.from_bytes(data[:8], "little")])["__metadata__"]
    meta.pop("shieldkit.exceptions")
    (tmp_path / "bad.safetensors").write_bytes(save(tensors, metadata=meta))
    assert main(["verify", str(tmp_path / "bad.safetensors")]) == 2


def test_the_repair_command_writes_a_certified_shield_and_its_certificate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    threads: list[int] = []
    monkeypatch.setattr(torch, "set_num_threads", threads.append)
    source = save_shield(learned(SMALL, seed=3), tmp_path / "in.safetensors")
    original = source.read_bytes()
    out = tmp_path / "fixed.safetensors"
    report = tmp_path / "repair.json"
    code = main(["repair", str(source), "--out", str(out), "--rounds", "0", "--json", str(report)])
    assert code == 0
    assert threads == [1]  # one torch thread unless --threads says otherwise
    assert source.read_bytes() == original
    text = capsys.readouterr().out
    assert "CERTIFIED" in text and "exception table" in text
    data = json.loads(report.read_text())
    assert data["certified"] and data["after"]["violations"] == 0
    assert data["before"]["violations"] > 0 and data["exception_states"] > 0
    cert = tmp_path / "fixed.certificate.json"
    assert main(["verify", str(out), "--certificate", str(cert)]) == 0
    capsys.readouterr()


def test_a_repair_that_does_not_certify_exits_one_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import dataclasses

    import shieldkit.repair as repair_mod

    real = repair_mod.repair

    def failing(shield, config=None, method="auto"):  # type: ignore[no-untyped-def]
        outcome = real(shield, config, method)
        return dataclasses.replace(outcome, after=outcome.before)

    monkeypatch.setattr(repair_mod, "repair", failing)
    source = stay_only(ISR, 2).save(tmp_path / "stay.json")
    original = source.read_bytes()
    out = tmp_path / "out.json"
    assert main(["repair", str(source), "--out", str(out)]) == 1
    assert not out.exists() and source.read_bytes() == original
    assert "NOT CERTIFIED" in capsys.readouterr().out


@pytest.mark.parametrize(
    "make_args, message",
    [
        (lambda p: ["repair", str(p / "missing.safetensors"), "--out", str(p / "o")], "no such"),
        (lambda p: ["repair", str(p / "stay.json"), "--out", str(p / "stay.json")], "input"),
        (lambda p: ["repair", str(p / "stay.json"), "--out", str(p)], "directory"),
        (lambda p: ["repair", str(p / "garbage.safetensors"), "--out", str(p / "o")], ""),
        (
            lambda p: ["repair", str(p / "stay.json"), "--out", str(p / "o"), "--threads", "-1"],
            "--threads",
        ),
    ],
)
def test_bad_repair_input_is_exit_two_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make_args, message: str
) -> None:
    stay_only(ISR, 2).save(tmp_path / "stay.json")
    (tmp_path / "garbage.safetensors").write_bytes(b"\x00" * 40)
    assert main(make_args(tmp_path)) == 2
    err = capsys.readouterr().err
    assert err.startswith("shieldkit: error: ") and err.count("\n") == 1 and message in err


def test_an_overcooked_shield_cannot_be_repaired_and_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.envs import make

    env = make("overcooked", layout="cramped_room", num_envs=1, seed=0)
    config = ShieldConfig(network=ShieldNetConfig(hidden=(16,)))
    dim = int(env.obs_dim)
    meta = ShieldMeta(
        env_id="overcooked", layout="cramped_room", layout_text=None, agents=2,
        num_actions=6, obs_dim=dim, state_dim=dim, architecture=shield_architecture(config),
    )  # fmt: skip
    path = save_shield(LearnedShield(meta, config), tmp_path / "oc.safetensors")
    assert main(["repair", str(path), "--out", str(tmp_path / "o.safetensors")]) == 2
    err = capsys.readouterr().err
    assert "cannot be enumerated" in err and err.count("\n") == 1


def test_a_shield_with_more_states_than_repair_holds_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = stay_only(ISR, 4).save(tmp_path / "k4.json")
    assert main(["repair", str(path), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert "2,961,840" in err and err.count("\n") == 1


ISR_BOUND = 807
"""The fewest safe joint actions a certified decentralized shield blocks on ISR with K = 2."""


@pytest.mark.parametrize("seed", [0, 1])
def test_a_repaired_isr_shield_is_certified_by_both_methods_within_a_tenth_of_the_bound(
    seed: int,
) -> None:
    outcome = repair(learned(ISR, seed), RepairConfig(rounds=0), method="both")
    after = outcome.after
    assert after.certified and after.agreement is not None and after.agreement.agree
    assert after.liveness is not None and after.liveness.holds
    assert after.numerics is not None and after.numerics.within_error == 0
    assert after.most_permissive_count == ISR_BOUND
    assert after.conservativeness_count <= 1.1 * ISR_BOUND


def test_a_certified_table_that_blocks_more_than_it_must_gets_its_safe_actions_back() -> None:
    ev = evaluate_shield(stay_only(ISR, 2))
    strict = TableShield(
        ISR, 2, ev.states, certified_targets(ISR, ev.states, ev.allowed), np.zeros((2, 5), bool)
    )
    assert verify_exhaustive(strict).certified
    assert verify_exhaustive(strict).conservativeness_count > 1.1 * ISR_BOUND
    kept = repair(strict, RepairConfig(permissive=False), method="exhaustive")
    assert kept.after.conservativeness_count == verify_exhaustive(strict).conservativeness_count
    wider = repair(strict, method="exhaustive")
    assert wider.certified and wider.after.conservativeness_count == ISR_BOUND
    # Where the shield already allows a largest box it keeps it: the result is a fixed point.
    again = repair(wider.shield, method="exhaustive")
    assert np.array_equal(
        evaluate_shield(again.shield).allowed, evaluate_shield(wider.shield).allowed
    )


def test_fine_tuned_networks_are_kept_only_once_their_sets_are_the_permissive_targets() -> None:
    from shieldkit.verify.permissive import most_permissive_blocked

    shield = learned(SMALL, seed=4)
    outcome = repair(shield, RepairConfig(rounds=2, steps_per_round=30))
    assert outcome.certified
    ev = evaluate_shield(shield)
    bound, _ = most_permissive_blocked(SMALL, ev.states)
    assert outcome.after.conservativeness_count == bound
    if outcome.finetune_certified:
        assert outcome.exception_states == 0


@pytest.mark.parametrize("flag, blocked", [([], "bound"), (["--no-permissive"], "more")])
def test_the_repair_command_is_permissive_unless_told_no_permissive(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: list[str], blocked: str
) -> None:
    source = stay_only(ISR, 2).save(tmp_path / "stay.json")
    report = tmp_path / "repair.json"
    out = tmp_path / "out.json"
    args = ["repair", str(source), "--out", str(out), "--json", str(report), *flag]
    assert main(args) == 0
    after = json.loads(report.read_text())["after"]
    assert after["certified"] and after["most_permissive_blocked"] == ISR_BOUND
    if blocked == "bound":
        assert after["safe_joint_actions_blocked"] == ISR_BOUND
    else:
        assert after["safe_joint_actions_blocked"] > 1.1 * ISR_BOUND
    capsys.readouterr()


def test_where_a_largest_box_would_deadlock_a_state_the_permissive_targets_stay_live() -> None:
    from shieldkit.repair import permissive_targets
    from shieldkit.verify.permissive import most_permissive_table

    square = Layout.parse("0.\n.1\n", "square")  # 12 states
    largest = verify_exhaustive(most_permissive_table(square, 2))
    assert largest.liveness is not None and not largest.liveness.holds
    ev = evaluate_shield(allow_everything(square))
    certified = certified_targets(square, ev.states, ev.allowed)
    targets = permissive_targets(square, ev.states, ev.allowed, certified)
    assert targets is not certified  # live by the boxes with a way to the goal, no fallback
    result = verify_exhaustive(TableShield(square, 2, ev.states, targets, np.zeros((2, 5), bool)))
    assert result.certified and result.liveness is not None and result.liveness.holds
    assert result.conservativeness_count >= largest.conservativeness_count
