"""``shieldkit.cegis.schedule``: the searches, certify rounds, final rounds and repair of a run."""

from __future__ import annotations

import dataclasses
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from shieldkit.config import apply_overrides
from shieldkit.errors import ShieldkitError
from shieldkit.shield_io import load_shield
from shieldkit.train import Trainer
from shieldkit.train_command import make_trainer, train
from tests.core.cegis_fixtures import CEGIS, cegis_schedule, search_rows


@pytest.mark.parametrize(
    "field",
    [
        "every",
        "permissive",
        "final_rounds",
        "certify_rounds",
        "deadlocks",
        "final_repair",
        "pose_configurations",
    ],
)
def test_a_negative_counterexample_count_is_refused_naming_its_field(field: str) -> None:
    from shieldkit.config import CounterexampleConfig

    with pytest.raises(ShieldkitError, match=f"counterexamples.{field} must be >= 0"):
        CounterexampleConfig(**{field: -1})  # type: ignore[arg-type]


def _fake_search(trainer: Trainer, results: list[int]) -> list[dict[str, torch.Tensor]]:
    """Replace the schedule's search by one that reports ``results`` violations in turn and
    records the shield's weights at each search."""
    seen: list[dict[str, torch.Tensor]] = []

    def search(trainer: Trainer, shield_round: int, phase: str = "train") -> Any:
        seen.append({k: v.clone() for k, v in trainer.shield.state_dict().items()})
        return types.SimpleNamespace(unsafe_rows=results[len(seen) - 1], progress_rows=0)

    cegis_schedule(trainer).search = search  # type: ignore[method-assign]
    return seen


def test_certify_rounds_update_and_search_again_until_a_search_finds_nothing(
    tmp_path: Path,
) -> None:
    cfg = apply_overrides(CEGIS, ["counterexamples.certify_rounds=5"])
    trainer = make_trainer(cfg, tmp_path)
    for _ in range(20):
        trainer._step()
    seen = _fake_search(trainer, [4, 2, 0, 7])
    trainer._shield_round()
    assert len(seen) == 3  # two correction rounds, then the clean search ends it
    # act_with_clean is off: the trained shield masks.
    assert cegis_schedule(trainer).clean_shield is None
    trainer.close()


@pytest.mark.parametrize("certify_deadlocks", [False, True])
def test_certify_rounds_after_a_deadlock_draw_the_safe_rows_only_when_asked(
    tmp_path: Path, certify_deadlocks: bool
) -> None:
    items = [
        "counterexamples.certify_rounds=3",
        f"counterexamples.certify_deadlocks={certify_deadlocks}",
    ]
    trainer = make_trainer(apply_overrides(CEGIS, items), tmp_path)
    found = iter([(0, 4), (2, 0), (0, 0)])  # (unsafe rows, progress rows) per search
    schedule = cegis_schedule(trainer)
    schedule.search = lambda *a, **k: types.SimpleNamespace(  # type: ignore[method-assign,assignment]
        **dict(zip(("unsafe_rows", "progress_rows"), next(found)))
    )
    draws: list[bool] = []
    trainer.update_shield = lambda sampler=None: draws.append(sampler.unsafe_only)  # type: ignore[method-assign,union-attr]
    schedule.certify(trainer, schedule.search(trainer, 0), 3, 0, "certify")
    assert draws == [not certify_deadlocks, True]
    trainer.close()


def test_a_clean_search_puts_that_shield_in_service_and_the_trained_one_moves_on(
    tmp_path: Path,
) -> None:
    items = ["counterexamples.certify_rounds=5", "counterexamples.act_with_clean=true"]
    trainer = make_trainer(apply_overrides(CEGIS, items), tmp_path)
    for _ in range(20):
        trainer._step()
    seen = _fake_search(trainer, [3, 0])
    trainer._shield_round()
    clean = cegis_schedule(trainer).clean_shield
    assert clean is not None and trainer.masking_shield is clean
    assert all(torch.equal(clean.state_dict()[k], v) for k, v in seen[-1].items())
    # The regular round after the clean search changed the trained shield, not the clean one.
    assert any(
        not torch.equal(clean.state_dict()[k], v) for k, v in trainer.shield.state_dict().items()
    )
    before = clean.allowed(trainer.obs)
    trainer._step()
    assert np.array_equal(trainer.segment["mask"][-1], before)
    trainer.close()


@pytest.mark.parametrize(("rounds", "certifies"), [(2, False), (30, True)])
def test_final_repair_keeps_the_fine_tuned_networks_only_when_they_certify(
    tmp_path: Path, rounds: int, certifies: bool
) -> None:
    """A 600-step run ends with a shield that permits a collision in all 217 ISR states where
    one is possible; 2 repair rounds do not certify it (the run's shield is the trained one,
    byte for byte), 30 do. The search logged after them agrees with the verifier."""
    from shieldkit.verify.command import verify_shield

    base = apply_overrides(
        dataclasses.replace(CEGIS, total_steps=600), ["counterexamples.final_rounds=1"]
    )
    cfg = apply_overrides(base, [f"counterexamples.final_repair={rounds}"])
    train(cfg, tmp_path / "run")
    rows = search_rows(tmp_path / "run")
    final, repair = rows[-2], rows[-1]
    assert final["phase"] == "final" and repair["phase"] == "repair"
    assert final["violating_states"] == "217"
    clean = repair["unsafe_rows"] == "0" and repair["progress_rows"] == "0"
    assert clean == certifies
    assert verify_shield(load_shield(tmp_path / "run"), "exhaustive").certified == certifies
    if not certifies:
        train(base, tmp_path / "without")
        a = load_file(str(tmp_path / "run" / "shield.safetensors"))
        b = load_file(str(tmp_path / "without" / "shield.safetensors"))
        assert all(torch.equal(a[key], b[key]) for key in a)


def test_the_final_rounds_stop_at_the_first_search_that_finds_nothing(tmp_path: Path) -> None:
    cfg = apply_overrides(CEGIS, ["counterexamples.final_rounds=30"])
    result = train(cfg, tmp_path)
    final = [r for r in search_rows(tmp_path) if r["phase"] == "final"]
    assert result.finished and final and all(int(r["env_steps"]) == 1_200 for r in final)
    clean = [int(r["unsafe_rows"]) + int(r["progress_rows"]) == 0 for r in final]
    # Every search but a last clean one found something; 30 rounds or the clean one ends it.
    assert not any(clean[:-1]) and (clean[-1] or len(final) == 30)
    # Resuming the finished run adds no searches.
    before = (tmp_path / "counterexamples.csv").read_bytes()
    train(cfg, tmp_path)
    assert (tmp_path / "counterexamples.csv").read_bytes() == before


def test_the_final_repair_aims_for_the_permissive_targets_of_shieldkit_repair(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The final repair fine-tunes towards ``repair_targets`` with ``permissive``, as
    ``shieldkit repair`` does by default, not towards the nearest certified sets (which, for
    this barely trained shield, block more)."""
    import shieldkit.repair as repair
    from shieldkit.verify.evaluation import evaluate_shield

    trainer = make_trainer(apply_overrides(CEGIS, ["counterexamples.final_repair=1"]), tmp_path)
    for _ in range(20):
        trainer._step()
    seen: list[np.ndarray] = []

    def finetune(shield: Any, layout: Any, states: Any, targets: np.ndarray, config: Any) -> Any:
        seen.append(targets)
        return shield, 1, False, 0.0

    monkeypatch.setattr(repair, "finetune_until_certified", finetune)
    cegis_schedule(trainer).final_repair(trainer, 0)
    trainer.close()
    ev = evaluate_shield(trainer.shield)
    permissive = repair.repair_targets(ev.layout, ev.states, ev.allowed, ev.freeze_on_goal)
    nearest = repair.certified_targets(ev.layout, ev.states, ev.allowed, ev.freeze_on_goal)
    assert len(seen) == 1 and np.array_equal(seen[0], permissive)
    assert permissive.sum() > nearest.sum()  # the permissive sets allow more
