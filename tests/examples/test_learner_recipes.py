"""The learner recipes (``examples/sb3_maskable_ppo.py``, ``examples/tianshou_dqn.py``) train
inside the certified shield without a collision; skipped where their extra is not installed."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]


def load_recipe(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_maskable_ppo_inside_the_certified_shield_never_collides() -> None:
    pytest.importorskip("sb3_contrib", reason="needs the sb3 extra: pip install -e '.[sb3]'")
    shielded, unshielded = load_recipe("sb3_maskable_ppo").run(
        steps=1_024, eval_steps=512, num_envs=8
    )
    assert shielded.train.steps >= 1_024 and shielded.evaluation.steps >= 512
    assert shielded.train.collisions == shielded.evaluation.collisions == 0
    assert unshielded.train.steps == shielded.train.steps


@pytest.mark.slow
def test_tianshou_dqn_inside_the_certified_shield_never_collides() -> None:
    pytest.importorskip("tianshou", reason="needs the tianshou extra: pip install -e '.[tianshou]'")
    shielded, unshielded = load_recipe("tianshou_dqn").run(steps=1_024, eval_steps=512, num_envs=8)
    assert shielded.train.steps >= 1_024 and shielded.evaluation.steps >= 512
    assert shielded.train.collisions == shielded.evaluation.collisions == 0
    assert unshielded.train.steps == shielded.train.steps
