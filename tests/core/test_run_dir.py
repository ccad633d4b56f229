"""Run directories you can trust (issue 18): one writer, checked checkpoints, no silent repair,
OS errors as exit 2, the checkpoint's own config, the non-finite guard, stale temp files,
permissions, and SIGTERM/SIGINT. One test (at least) per numbered item of the issue. Then
``shieldkit.run_dir`` itself: the metrics header and reader, ``read_config``, and the resume
comparison (``config_changes``, ``config_additions``)."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from shieldkit import fileio, run_dir
from shieldkit.cli import main
from shieldkit.config import CI
from shieldkit.errors import NonFiniteError, ShieldFileError, ShieldkitError
from shieldkit.run_dir import upgrade_config
from shieldkit.train import Trainer
from shieldkit.train_command import make_trainer, train
from tests.helpers import flat_config

SMALL = dataclasses.replace(CI, total_steps=1_200, checkpoint_every=400, progress=False)
CLI = [sys.executable, "-m", "shieldkit.cli", "train", "gridworld", "--preset", "ci",
       "--no-progress"]  # fmt: skip


def _one_line(err: str) -> str:
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def _start(out: Path, steps: int, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*CLI, "--steps", str(steps), "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for(predicate: object, proc: subprocess.Popen[str], seconds: float = 120.0) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if callable(predicate) and predicate():
            return
        if proc.poll() is not None:
            raise AssertionError(f"the process ended early: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError("timed out")


def _has_rows(out: Path) -> bool:
    metrics = out / "metrics.csv"
    return metrics.exists() and metrics.read_bytes().count(b"\n") > 1


# 1. -------------------------------------------------------------------------------------------


def test_a_second_writer_exits_2_naming_the_pid_that_holds_the_run_directory(
    tmp_path: Path,
) -> None:
    out = tmp_path / "run"
    # The first writer is a trainer of this process that holds the lock from its construction:
    # a training subprocess beside the second would only compete with it for the cores.
    first = make_trainer(SMALL, out)
    second = subprocess.run(
        [*CLI, "--steps", "1200", "--out", str(out)], capture_output=True, text=True
    )
    assert second.returncode == 2
    assert f"PID {os.getpid()}" in _one_line(second.stderr)
    # A reader does not take the lock and is not blocked by it.
    assert (out / "metrics.csv").read_bytes().startswith(b"env_steps")
    assert first.run().finished  # the first writer goes on


def test_the_lock_is_released_when_the_writer_ends_and_refuses_a_second_trainer_in_process(
    tmp_path: Path,
) -> None:
    trainer = make_trainer(SMALL, tmp_path)
    with pytest.raises(ShieldkitError, match=rf"PID {os.getpid()}"):
        make_trainer(SMALL, tmp_path)
    trainer.run()
    assert train(dataclasses.replace(SMALL, total_steps=1_600), tmp_path).finished


# 2. -------------------------------------------------------------------------------------------


def test_a_checkpoint_with_flipped_bytes_is_refused_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    train(dataclasses.replace(SMALL, stop_at_steps=1_000), tmp_path)
    ckpt = tmp_path / "checkpoint.pt"
    data = bytearray(ckpt.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 16] = bytes(255 - b for b in data[mid : mid + 16])
    ckpt.write_bytes(bytes(data))
    with pytest.raises(ShieldkitError, match=r"checkpoint\.pt does not match the SHA-256"):
        train(SMALL, tmp_path)
    code = main(["train", "gridworld", "--preset", "ci", "--steps", "1200", "--no-progress",
                 "--out", str(tmp_path), "--set", "checkpoint_every=400"])  # fmt: skip
    err = _one_line(capsys.readouterr().err)
    assert code == 2 and "checkpoint.pt" in err and "restore it" in err


def test_a_kill_between_the_checkpoint_and_its_manifest_still_resumes_exactly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shieldkit.checkpoint as checkpoint_module

    train(SMALL, tmp_path / "full")
    real = checkpoint_module.write_manifest
    calls: list[int] = []

    def die_before_the_final_manifest(run_dir: Path, current: object, **kw: object) -> None:
        calls.append(1)
        if len(calls) == 4:  # the second checkpoint, after its rename, before its manifest
            raise SystemExit("killed")
        real(run_dir, current, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(checkpoint_module, "write_manifest", die_before_the_final_manifest)
    with pytest.raises(SystemExit):
        train(SMALL, tmp_path / "cut")
    monkeypatch.setattr(checkpoint_module, "write_manifest", real)
    assert train(SMALL, tmp_path / "cut").resumed_from == 800
    full = (tmp_path / "full" / "metrics.csv").read_bytes()
    assert full == (tmp_path / "cut" / "metrics.csv").read_bytes()


# 3. -------------------------------------------------------------------------------------------


def test_a_short_metrics_file_is_refused_and_never_padded_with_nul_bytes(tmp_path: Path) -> None:
    train(dataclasses.replace(SMALL, stop_at_steps=1_000), tmp_path)
    metrics = tmp_path / "metrics.csv"
    short = metrics.read_bytes()[:200]
    metrics.write_bytes(short)
    with pytest.raises(ShieldkitError, match=r"metrics\.csv is shorter than the checkpoint"):
        train(SMALL, tmp_path)
    assert metrics.read_bytes() == short and b"\0" not in metrics.read_bytes()


def test_a_changed_row_before_the_checkpoint_is_refused(tmp_path: Path) -> None:
    train(dataclasses.replace(SMALL, stop_at_steps=1_000), tmp_path)
    metrics = tmp_path / "metrics.csv"
    data = bytearray(metrics.read_bytes())
    data[100] = ord("9") if data[100] != ord("9") else ord("8")
    metrics.write_bytes(bytes(data))
    with pytest.raises(ShieldkitError, match=r"metrics\.csv differs from the checkpoint's record"):
        train(SMALL, tmp_path)


# 4. -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("where", ["file", "under_file"])
def test_an_out_that_is_a_file_or_under_one_exits_2_naming_the_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    out = blocker if where == "file" else blocker / "run"
    code = main([*CLI[3:], "--steps", "400", "--out", str(out)])
    err = _one_line(capsys.readouterr().err)
    assert code == 2 and str(blocker) in err


def test_a_full_disk_during_a_checkpoint_exits_2_naming_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    real = os.fsync

    def full(fd: int) -> None:
        if os.path.basename(os.readlink(f"/proc/self/fd/{fd}")).startswith(".checkpoint.pt"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(fileio.os, "fsync", full)
    code = main([*CLI[3:], "--steps", "1200", "--out", str(tmp_path)])
    err = _one_line(capsys.readouterr().err)
    assert code == 2 and "No space left on device" in err and "checkpoint.pt" in err
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_a_full_tmpfs_during_training_exits_2_with_one_line(tmp_path: Path) -> None:
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1200k", "tmpfs", str(mnt)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        done = subprocess.run(
            [*CLI, "--steps", "6000", "--out", str(mnt / "run"), "--set", "checkpoint_every=400"],
            capture_output=True,
            text=True,
        )
        assert done.returncode == 2
        assert "No space left on device" in _one_line(done.stderr)
        assert str(mnt / "run") in done.stderr
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


# 5. -------------------------------------------------------------------------------------------


def test_a_resume_is_checked_against_the_config_in_the_checkpoint_not_only_config_json(
    tmp_path: Path,
) -> None:
    train(dataclasses.replace(SMALL, stop_at_steps=1_000), tmp_path)
    (tmp_path / "config.json").unlink()
    other = dataclasses.replace(SMALL, seed=8)
    with pytest.raises(ShieldkitError, match=r"checkpoint\.pt was trained with another config"):
        train(other, tmp_path)
    assert not (tmp_path / "config.json").exists()
    assert train(SMALL, tmp_path).finished
    assert json.loads((tmp_path / "config.json").read_text())["seed"] == SMALL.seed


# 6. -------------------------------------------------------------------------------------------


def test_inf_in_the_optimizer_state_is_named_with_its_value() -> None:
    from shieldkit.train import check_training_state

    net = torch.nn.Linear(2, 1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.ones(1, 2)).sum().backward()
    opt.step()
    check_training_state("shield", net, opt)
    opt.state[net.weight]["exp_avg_sq"][0, 0] = float("inf")
    with pytest.raises(
        NonFiniteError, match="shield optimizer state exp_avg_sq of weight became inf"
    ):
        check_training_state("shield", net, opt)
    net.weight.grad = torch.tensor([[float("nan"), 0.0]])
    with pytest.raises(NonFiniteError, match="shield gradient of weight became nan"):
        check_training_state("shield", net, opt)


def test_a_huge_shield_learning_rate_stops_the_run_naming_the_quantity_and_step(
    tmp_path: Path,
) -> None:
    from shieldkit.config import apply_overrides

    cfg = apply_overrides(dataclasses.replace(SMALL, total_steps=4_000), ["shield.lr=1e30"])
    with pytest.raises(NonFiniteError) as info:
        train(cfg, tmp_path)
    msg = str(info.value)
    assert "shield" in msg and "became" in msg and "at step" in msg and len(msg) < 300


def test_the_guard_says_a_checkpoint_is_kept_only_when_there_is_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shieldkit.train as train_module

    def fail_after(steps: int) -> object:
        def check(what: str, module: object, opt: object) -> None:
            if trainer_steps() >= steps:
                raise NonFiniteError("policy parameter actors.0.weight became inf")

        return check

    holder: list[Trainer] = []

    def trainer_steps() -> int:
        return holder[0].env_steps

    for steps, expected in ((0, "no checkpoint was written yet"), (900, "at step 800, is kept")):
        monkeypatch.setattr(train_module, "check_training_state", fail_after(steps))
        run = tmp_path / str(steps)
        holder[:] = [make_trainer(SMALL, run)]
        with pytest.raises(NonFiniteError, match=expected) as info:
            holder[0].run()
        assert "actors.0.weight became inf at step" in str(info.value)
        if steps == 0:
            assert "is kept" not in str(info.value)


def test_the_readme_states_the_exit_code_of_a_stopped_run() -> None:
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert "non-finite" in readme and "143" in readme and "130" in readme


# 7. -------------------------------------------------------------------------------------------


def test_temp_files_of_a_dead_writer_are_removed_on_the_next_start(tmp_path: Path) -> None:
    train(dataclasses.replace(SMALL, stop_at_steps=1_000), tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = [
        tmp_path / f".checkpoint.pt.{dead.pid}.abcd_123.tmp",
        tmp_path / ".checkpoint.pt.k3j4h5g6.tmp",  # an older shieldkit's, without a PID
    ]
    live = tmp_path / f".verification.json.{os.getpid()}.zzzz9999.tmp"
    for path in (*stale, live):
        path.write_bytes(b"x" * 1000)
    train(SMALL, tmp_path)
    assert not any(p.exists() for p in stale) and live.exists()


# 8. -------------------------------------------------------------------------------------------


def test_run_files_follow_the_umask_like_ordinary_files(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        train(SMALL, tmp_path)
    finally:
        os.umask(old)
    for name in ("checkpoint.pt", "policy.safetensors", "shield.safetensors", "config.json",
                 "manifest.json", "metrics.csv"):  # fmt: skip
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name


# 9. -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_write_a_checkpoint_say_so_and_exit_128_plus_the_signal(
    tmp_path: Path, sig: signal.Signals
) -> None:
    out = tmp_path / "cut"
    extra = ("--set", "checkpoint_every=1000000")
    proc = _start(out, 400_000, *extra)
    try:
        _wait_for(lambda: _has_rows(out), proc)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 128 + sig
    assert f"{sig.name} received: checkpoint written at step" in _one_line(err)
    stopped_at = int(torch.load(out / "checkpoint.pt", weights_only=True)["env_steps"])
    assert 0 < stopped_at < 400_000
    if sig == signal.SIGTERM:
        # The work up to the signal is kept, and resuming gives the uninterrupted run's file.
        # A few batches past the signal: every step trained here is trained twice.
        args = ["--steps", str(stopped_at + 1_000), *extra]
        assert main([*CLI[3:], *args, "--out", str(out)]) == 0
        assert main([*CLI[3:], *args, "--out", str(tmp_path / "full")]) == 0
        full = (tmp_path / "full" / "metrics.csv").read_bytes()
        assert full == (out / "metrics.csv").read_bytes()


def test_a_config_json_written_before_shield_config_had_a_network_field_still_resumes(
    tmp_path: Path,
) -> None:
    # config.json of a ci ISR run written by shieldkit before ShieldConfig.network existed:
    # its network keys (shield.hidden, shield.threshold, ...) are flat in shield.
    old = Path(__file__).resolve().parents[1] / "fixtures" / "runs" / "ci-isr-shielded-config.json"
    config = dataclasses.replace(CI, layout="isr", total_steps=600, progress=False)
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(old, out / "config.json")
    (out / "metrics.csv").write_text("")  # killed before its first checkpoint: a restart
    trainer = make_trainer(config, out)
    trainer.close()
    saved, written = json.loads(old.read_text()), json.loads((out / "config.json").read_text())

    # Every saved key path keeps its value at its place today (the network fields moved to
    # shield.network); fields added to the code since may join them.
    assert flat_config(upgrade_config(saved)).items() <= flat_config(written).items()
    assert {"shield.hidden", "shield.threshold", "shield.lr"} <= set(flat_config(saved))
    assert {"shield.network.hidden", "shield.network.threshold"} <= set(flat_config(written))


# -- shieldkit.run_dir: the header, the readers and the resume comparison ------------------------

JSON_LEAF = st.one_of(st.integers(-5, 5), st.booleans(), st.text(max_size=3), st.none())
CONFIG = st.dictionaries(
    st.sampled_from(["seed", "lr", "shield", "hidden", "env_config", "total_steps", "x"]),
    st.one_of(JSON_LEAF, st.dictionaries(st.sampled_from(["a", "b", "lr"]), JSON_LEAF, max_size=3)),
    max_size=5,
)


def test_the_metrics_header_has_one_allowed_column_per_agent_and_every_logged_term() -> None:
    for agents in (1, 2, 4):
        header = run_dir.metric_columns(agents)
        assert header[:5] == ["env_steps", "episode", "return", "length", "unsafe_actions"]
        assert [c for c in header if c.startswith("allowed_agent")] == [
            f"allowed_agent{k}" for k in range(agents)
        ]
        assert set(run_dir.POLICY_COLUMNS) | set(run_dir.SHIELD_COLUMNS) <= set(header)
        assert len(set(header)) == len(header)


def test_metrics_are_read_as_numeric_columns_with_empty_cells_as_nan(tmp_path: Path) -> None:
    path = tmp_path / "metrics.csv"
    path.write_text("env_steps,return,note,loss_us\n100,-3.5,warm,\n200,7,cold,0.25\n")
    columns = run_dir.read_metrics(path)
    assert set(columns) == {"env_steps", "return", "loss_us"}  # a text column is left out
    assert columns["env_steps"].tolist() == [100.0, 200.0]
    assert np.isnan(columns["loss_us"][0]) and columns["loss_us"][1] == 0.25
    path.write_text("env_steps,return\n")
    assert run_dir.read_metrics(path) == {}


def test_a_run_config_is_read_or_refused_in_one_line_naming_the_file(tmp_path: Path) -> None:
    assert run_dir.read_config(tmp_path) is None
    (tmp_path / "config.json").write_text('{"seed": 1, "bonus": Infinity}')
    assert run_dir.read_config(tmp_path) == {"seed": 1, "bonus": float("inf")}
    for text in ("[1, 2]", "{not json"):
        (tmp_path / "config.json").write_text(text)
        with pytest.raises(ShieldFileError) as info:
            run_dir.read_config(tmp_path)
        assert str(tmp_path / "config.json") in str(info.value) and "\n" not in str(info.value)


def test_a_resume_compares_nested_values_and_ignores_what_may_change() -> None:
    saved = {"seed": 0, "total_steps": 100, "shield": {"lr": 0.001, "hidden": [8]}, "gone": 1}
    resolved = {"seed": 0, "total_steps": 900, "shield": {"lr": 0.002, "hidden": [8], "new": 3}}
    # total_steps may change; a field the code no longer has is a change; one it added is not.
    assert run_dir.config_changes(saved, resolved) == ["gone", "shield.lr"]
    assert run_dir.config_additions(saved, resolved) == ["shield.new=3"]
    # env_config is one value: a key added or dropped there is a change, not an addition.
    with_env = {"seed": 0, "env_config": {"horizon": 50}}
    assert run_dir.config_changes(with_env, {"seed": 0, "env_config": {}}) == ["env_config"]
    assert run_dir.config_additions({"env_config": {}}, {"env_config": {"horizon": 5}}) == []


@given(saved=CONFIG, added=CONFIG)
def test_a_config_against_itself_plus_new_fields_has_no_changes_and_lists_just_those_fields(
    saved: dict[str, object], added: dict[str, object]
) -> None:
    fresh = {k: v for k, v in added.items() if k not in saved}
    resolved = {**saved, **fresh}
    changes = run_dir.config_changes(saved, resolved)
    # Only an env_config the saved run lacks while today's holds overrides can differ.
    assert changes == (["env_config"] if fresh.get("env_config") else [])
    listed = {entry.split("=", 1)[0] for entry in run_dir.config_additions(saved, resolved)}
    assert listed == set(fresh)
