"""Supervised check: a shield trained on a random policy's transitions permits no unsafe action.

Uses examples/shield_supervised.py (collection, training, exhaustive audit) at small sizes; the
full-size numbers are in reports/shield_supervised/README.md.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch

from shieldkit.shield import ShieldConfig, ShieldNetConfig

ROOT = Path(__file__).resolve().parents[2]

# A 2 x 3 room: 30 states of two agents, most of them with unsafe joint actions.
SMALL_ROOM = """\
.0.
..1
"""


def load_example() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "shield_supervised", ROOT / "examples" / "shield_supervised.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Small networks run faster on one thread (and do not fight other processes for cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def train_and_audit(
    layout: str,
    steps: int,
    rounds: int,
    hidden: tuple[int, ...],
    seed: int,
    stopgrad_denominator: bool,
) -> Any:
    example = load_example()
    buffer, meta, unsafe_fraction = example.collect_random_transitions(layout, 2, steps, 32, seed)
    assert 0.0 < unsafe_fraction < 0.2  # a random policy rarely collides
    config = ShieldConfig(
        network=ShieldNetConfig(hidden=hidden, stopgrad_denominator=stopgrad_denominator),
        lr=1e-3,
        batch_sequences=160,
        sequence_length=1,
        unsafe_fraction=0.5,
    )
    shield = example.train_shield(buffer, meta, config, rounds, seed)
    return example.audit_shield(shield, layout, 2)


# Seed 1 repeats seed 0's 150 training rounds for the same contract; it runs with -m slow.
@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_shield_trained_on_random_play_in_a_small_room_permits_no_unsafe_joint_action(
    tmp_path: Path, one_thread: None, seed: int
) -> None:
    """Trained with the true gradient of the normalisation: with the paper's stop-gradient
    the same budget leaves 2 to 25 of the 30 states with a permitted unsafe joint action
    (reports/shield_supervised/README.md)."""
    layout = tmp_path / "small_room.txt"
    layout.write_text(SMALL_ROOM)
    audit = train_and_audit(str(layout), 50_000, 150, (64, 64), seed, stopgrad_denominator=False)
    assert audit.states == 6 * 5
    assert audit.unsafe_joint_permitted == 0
    assert audit.empty_sets == 0
    assert audit.safe_individual_allowed > 0.8


@pytest.mark.slow
def test_paper_size_shield_trained_on_random_play_in_isr_permits_almost_no_unsafe_action(
    one_thread: None,
) -> None:
    """ISR, all 1,806 states, paper-size networks (about 10 minutes on one core).

    Of the 662 unsafe joint actions, 4 never occur in these 2e6 random transitions; the full
    run (reports/shield_supervised/README.md) ends with 2 permitted, both among those 4.
    """
    example = load_example()
    buffer, meta, _ = example.collect_random_transitions("isr", 2, 2_000_000, 64, 0)
    config = ShieldConfig(
        network=ShieldNetConfig(stopgrad_denominator=False),
        lr=1e-4,
        batch_sequences=160,
        sequence_length=1,
        unsafe_fraction=0.5,
    )
    shield = example.train_shield(buffer, meta, config, 300, 0)
    audit = example.audit_shield(shield, "isr", 2)
    unseen = example.unseen_unsafe_cases(buffer, "isr", 2)
    assert audit.states == 1806
    assert len(unseen) == 4
    assert audit.unsafe_joint_permitted <= len(unseen)
    assert audit.empty_sets == 0
    assert audit.safe_individual_allowed > 0.95
