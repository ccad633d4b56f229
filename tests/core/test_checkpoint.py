"""``shieldkit.checkpoint``: the trainer's payload, its logs, and the resume of old checkpoints."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.checkpoint import (
    MANIFEST_FILE,
    TrainerCheckpoint,
    check_resumable,
    checkpoint_bytes,
    cut_log,
    load_checkpoint,
    save_checkpoint,
    write_log,
)
from shieldkit.config import CI
from shieldkit.errors import ShieldkitError
from shieldkit.train_command import make_trainer, train

SMALL = dataclasses.replace(CI, total_steps=1_200, checkpoint_every=400, progress=False)

TRAINER_KEYS = [
    "integrity",
    "env_steps",
    "episodes",
    "next_shield_at",
    "next_checkpoint_at",
    "episodes_since_update",
    "metrics_bytes",
    "finished",
    "policy",
    "policy_opt",
    "episode",
    "last_losses",
    "recent",
    "segment",
    "segment_steps",
    "obs",
    "state",
    "env",
    "rng",
    "config",
]
"""The keys of ``checkpoint.pt`` in the order shieldkit has always written them."""


def _checkpoint(steps: int = 3, shielded: bool = True) -> TrainerCheckpoint:
    rng = np.random.default_rng(0)
    b, k = 2, 2
    extra: dict[str, Any] = {
        "shield": {"w": torch.ones(2)},
        "shield_opt": {},
        "buffer": {"n": np.arange(3)},
    }
    return TrainerCheckpoint(
        env_steps=8,
        episodes=1,
        next_shield_at=10,
        next_checkpoint_at=12,
        episodes_since_update=1,
        metrics_bytes=40,
        finished=False,
        policy={"w": torch.zeros(2, 3)},
        policy_opt={"state": {}, "param_groups": []},
        episode={
            "return": np.zeros(b),
            "length": np.arange(b),
            "unsafe": np.zeros(b, np.int64),
            "allowed": np.ones((b, k)),
        },
        last_losses={"shield_loss": 0.5},
        recent=[(1.5, 0), (2.0, 1)],
        segment={"obs": rng.random((steps, b, k, 3)), "reward": np.zeros((steps, b))},
        segment_steps=steps,
        obs=rng.random((b, k, 3)),
        state=rng.random((b, 3)),
        env={"pos": np.arange(4)},
        rng={"torch": torch.get_rng_state(), "numpy": rng},
        config='{"seed": 0}',
        **(extra if shielded else {}),
        diagnostics_bytes=7 if shielded else None,
        extra={"counterexamples": {"rows": np.arange(2)}, "search_log_bytes": 12},
    )


def _read(checkpoint: TrainerCheckpoint, tmp_path: Path) -> TrainerCheckpoint:
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, checkpoint.payload())
    return TrainerCheckpoint.from_payload(load_checkpoint(path), path)


@pytest.mark.parametrize("shielded", [True, False])
def test_the_payload_keeps_the_written_order_and_comes_back_field_for_field(
    tmp_path: Path, shielded: bool
) -> None:
    ckpt = _checkpoint(shielded=shielded)
    shield_keys = ["shield", "shield_opt", "buffer", "diagnostics_bytes"] if shielded else []
    assert list(ckpt.payload()) == [
        *TRAINER_KEYS,
        *shield_keys,
        "counterexamples",
        "search_log_bytes",
    ]
    back = _read(ckpt, tmp_path)
    scalars = ("env_steps", "episodes", "next_shield_at", "next_checkpoint_at")
    scalars += ("episodes_since_update", "metrics_bytes", "finished", "segment_steps")
    scalars += ("last_losses", "config", "diagnostics_bytes")
    assert all(getattr(back, name) == getattr(ckpt, name) for name in scalars)
    assert torch.equal(back.policy["w"], ckpt.policy["w"])
    assert (back.shield is None) == (not shielded)
    assert all(np.array_equal(back.segment[n], ckpt.segment[n]) for n in ckpt.segment)
    assert np.array_equal(back.obs, ckpt.obs) and np.array_equal(back.state, ckpt.state)
    assert back.extra["search_log_bytes"] == 12
    assert np.array_equal(back.extra["counterexamples"]["rows"], np.arange(2))
    assert back.recent == [(1.5, 0), (2.0, 1)] and back.integrity


@given(steps=st.integers(0, 4), bad=st.integers(0, 4))
def test_a_segment_whose_quantities_disagree_in_length_is_refused(steps: int, bad: int) -> None:
    ckpt = _checkpoint(steps)
    payload = ckpt.payload()
    payload["segment"] = dict(payload["segment"], reward=np.zeros((bad, 2)))
    if bad == steps:
        assert TrainerCheckpoint.from_payload(payload, Path("c.pt")).segment_steps == steps
    else:
        with pytest.raises(ShieldkitError, match="inconsistent rollout segment"):
            TrainerCheckpoint.from_payload(payload, Path("c.pt"))


def test_a_payload_without_a_field_of_the_format_is_refused_naming_it() -> None:
    payload = _checkpoint().payload()
    del payload["episodes"]
    with pytest.raises(ShieldkitError, match=r"not a training checkpoint \(episodes is missing\)"):
        TrainerCheckpoint.from_payload(payload, Path("c.pt"))


def test_the_log_lengths_name_metrics_the_schedules_logs_and_the_diagnostics() -> None:
    ckpt = _checkpoint()
    logs = {"counterexamples.csv": "search_log_bytes", "other.csv": "other_bytes"}
    assert ckpt.log_lengths(logs) == {
        "metrics.csv": 40,
        "counterexamples.csv": 12,
        "shield_diagnostics.csv": 7,
    }
    assert _checkpoint(shielded=False).log_lengths({}) == {"metrics.csv": 40}


def test_a_log_is_cut_back_to_its_checkpoint_and_never_padded(tmp_path: Path) -> None:
    log = tmp_path / "metrics.csv"
    log.write_text("a,b\n1,2\n3,4\n")
    cut_log(log, 8)
    assert log.read_text() == "a,b\n1,2\n"
    with pytest.raises(ShieldkitError, match="shorter than its checkpoint records"):
        cut_log(log, 9)
    assert log.read_text() == "a,b\n1,2\n"


def test_a_failed_log_write_names_the_file(tmp_path: Path) -> None:
    class Full(io.StringIO):
        name = str(tmp_path / "metrics.csv")

        def write(self, text: str) -> int:
            raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match=r"No space left on device: '.*metrics\.csv'"):
        write_log(Full(), "1,2\n")


def test_a_resumed_config_may_gain_fields_but_not_change_one() -> None:
    saved = {"seed": 1, "shield": {"lr": 0.1}}
    resolved = {"seed": 1, "shield": {"lr": 0.1, "eps": 0.0}, "new": True}
    assert sorted(check_resumable(saved, resolved, "run")) == ["new=true", "shield.eps=0.0"]
    with pytest.raises(ShieldkitError, match=r"run was trained with another config \(seed"):
        check_resumable(saved, dict(resolved, seed=2), "run")


def test_a_checkpoint_of_an_older_shieldkit_without_a_manifest_resumes_with_a_note(
    tmp_path: Path,
) -> None:
    """A checkpoint written before the manifest existed (no ``integrity`` key, no
    ``manifest.json``) resumes after its logs' lengths are checked, and the run then writes
    the same metrics as an uninterrupted one."""
    train(SMALL, tmp_path / "full")
    cut = tmp_path / "cut"
    train(dataclasses.replace(SMALL, stop_at_steps=800), cut)
    payload = load_checkpoint(cut / "checkpoint.pt")
    del payload["integrity"], payload["format"]
    (cut / "checkpoint.pt").write_bytes(checkpoint_bytes(payload))
    (cut / MANIFEST_FILE).unlink()
    trainer = make_trainer(SMALL, cut)
    assert any("older shieldkit without a manifest" in note for note in trainer.notes)
    assert trainer.run().resumed_from == 800
    assert (cut / "metrics.csv").read_bytes() == (tmp_path / "full" / "metrics.csv").read_bytes()
    assert (cut / MANIFEST_FILE).exists()  # the next checkpoint wrote one


def test_a_checkpoint_that_claims_a_manifest_it_lacks_is_refused(tmp_path: Path) -> None:
    train(dataclasses.replace(SMALL, stop_at_steps=400), tmp_path)
    (tmp_path / MANIFEST_FILE).unlink()
    with pytest.raises(ShieldkitError, match=r"manifest\.json is missing"):
        make_trainer(SMALL, tmp_path)
