"""``reports/training/late_collisions.py`` classes a run's late unsafe transitions correctly."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np

from shieldkit.checkpoint import load_checkpoint
from shieldkit.config import CI
from shieldkit.shield_io import load_shield
from shieldkit.train import train

SCRIPT = Path(__file__).resolve().parents[2] / "reports" / "training" / "late_collisions.py"


def load_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("late_collisions", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_counts_match_a_plain_recount_from_the_buffer_and_the_final_shield(tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(dataclasses.replace(CI, total_steps=2_000, progress=False), run)
    counts = load_script().classify(run)
    buffer = load_checkpoint(run / "checkpoint.pt")["buffer"]
    unsafe, obs, joint = buffer["unsafe"], buffer["obs"], buffer["joint_actions"]
    steps = unsafe.shape[1]
    shield = load_shield(run)
    late = first = permitted = 0
    seen: list[tuple[bytes, bytes]] = []
    for t in range(steps):  # time order, then environment order
        for e in np.nonzero(unsafe[:, t])[0]:
            key = (obs[e, t, 0].tobytes(), joint[e, t].tobytes())
            if t >= int(0.9 * steps):
                late += 1
                first += key not in seen
                allowed = shield.allowed(obs[e, t][None])[0]
                permitted += bool(allowed[np.arange(2), joint[e, t].astype(int)].all())
            seen.append(key)
    assert unsafe.sum() > 0
    assert counts == {
        "late": late, "first": first, "repeat": late - first, "permitted": permitted,
        "all": int(unsafe.sum()), "distinct": len(set(seen)),
    }  # fmt: skip


def test_the_script_writes_a_table_with_one_row_per_run(tmp_path: Path) -> None:
    run = tmp_path / "isr" / "shielded-seed0"
    train(dataclasses.replace(CI, total_steps=1_000, progress=False), run)
    out = tmp_path / "late.md"
    assert load_script().main([str(out), str(run)]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and lines[2].startswith("| isr/shielded-seed0 | ")
