"""``experiments.overcooked_blocking``: the counts add up (the largest safe box is tested in
``tests/verify/test_permissive.py``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from experiments.overcooked_blocking import main, run_counts
from shieldkit.config import CI
from shieldkit.train_command import train


def test_the_script_writes_one_row_per_overcooked_run(tmp_path: Path) -> None:
    run = tmp_path / "cramped_room-cegis-s0"
    config = dataclasses.replace(CI, env="overcooked", method="cegis", total_steps=1_000)
    train(config, run)
    out = tmp_path / "blocking.md"
    assert main([str(out), str(run)]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and lines[2].startswith("| cramped_room-cegis-s0 | ")
    counts = run_counts(run, steps_per_env=10)
    assert counts["states"] == CI.num_envs * 10
    assert 0.0 <= counts["overblocked"] <= counts["blocked"] <= 12.0
