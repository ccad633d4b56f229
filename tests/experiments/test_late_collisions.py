"""``experiments.late_collisions`` classes a run's late unsafe transitions correctly."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from experiments.late_collisions import count_late, main
from shieldkit.config import CI
from shieldkit.train_command import train


def test_late_unsafe_transitions_are_classed_as_first_or_repeated_and_by_the_shield() -> None:
    """Two envs, 10 steps: step 9 is the last 10%. Env 0 repeats at step 9 the collision of
    step 2; env 1 collides at step 9 for the first time (same state as env 0, other action).
    The 'shield' allows only action 0 of agent 1, so only env 0's late collision is allowed."""
    unsafe = np.zeros((2, 10), bool)
    obs = np.zeros((2, 10, 2, 3), np.uint8)
    joint = np.zeros((2, 10, 2), np.uint8)
    obs[:, :, :, 0] = np.arange(10)[None, :, None]
    obs[0, 9], obs[1, 9] = obs[0, 2], obs[0, 2]
    unsafe[0, 2] = unsafe[0, 9] = unsafe[1, 9] = True
    joint[1, 9] = [0, 1]

    def allowed(o: np.ndarray) -> np.ndarray:
        mask = np.ones((o.shape[0], 2, 2), bool)
        mask[:, 1, 1] = False
        return mask

    counts = count_late(unsafe, obs, joint, allowed)
    assert counts == {
        "late": 2, "first": 1, "repeat": 1, "permitted": 1, "all": 3, "distinct": 2
    }  # fmt: skip


def test_the_script_writes_a_table_with_one_row_per_run(tmp_path: Path) -> None:
    run = tmp_path / "isr" / "shielded-seed0"
    train(dataclasses.replace(CI, total_steps=2_000, progress=False), run)
    out = tmp_path / "late.md"
    assert main([str(out), str(run)]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and lines[2].startswith("| isr/shielded-seed0 | ")
