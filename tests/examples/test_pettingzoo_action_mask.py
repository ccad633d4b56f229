"""``examples/pettingzoo_action_mask.py`` shows the value: fewer collisions, none when certified."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]


def load_example() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "pettingzoo_action_mask", ROOT / "examples" / "pettingzoo_action_mask.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_a_rate_with_no_collision_reports_the_rule_of_three_bound() -> None:
    example = load_example()
    none = example.Rate(0, 30_000, 1.0)
    assert none.describe() == "0 in 30,000 steps (below 0.010% at 95% confidence)"
    some = example.Rate(27, 10_000, 1.0)
    assert some.describe() == "27 in 10,000 steps (0.270%)"
    assert example.ratio(some, example.Rate(9, 10_000, 1.0)) == "3.0x fewer"
    assert example.ratio(some, none) == "at least 27x fewer (95% bound)"


@pytest.mark.slow
def test_the_example_cuts_the_collision_rate_and_the_repaired_shield_has_none(
    tmp_path: Path,
) -> None:
    """About a minute: 150,000 random steps, 3,000 shield updates, 20,000 measured steps."""
    result = load_example().run(tmp_path, steps=150_000, updates=3_000, eval_steps=20_000)
    assert result.unshielded.unsafe > 200  # random agents collide about once in 370 steps
    assert result.learned.rate < result.unshielded.rate / 2
    assert result.learned_verify_code == 1  # the verifier finds what the learned one misses
    assert result.repair_code == 0 and result.repaired_path.is_file()
    assert result.repaired.unsafe == 0 and result.repaired.steps == 20_000
    assert (tmp_path / "repaired.certificate.json").is_file()
