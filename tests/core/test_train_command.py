"""``shieldkit.train_command``: the trainer built with its method's schedule, the run directory."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from shieldkit.cegis.schedule import CegisSchedule
from shieldkit.config import CI, METHODS
from shieldkit.errors import ShieldkitError
from shieldkit.train import Trainer
from shieldkit.train_command import default_run_dir, make_trainer, schedule_for

SMALL = dataclasses.replace(CI, total_steps=400, checkpoint_every=400, progress=False)


@pytest.mark.parametrize("method", METHODS)
def test_only_the_cegis_method_gets_a_schedule(method: str) -> None:
    config = dataclasses.replace(SMALL, method=method)
    assert (schedule_for(config) is CegisSchedule) == (method == "cegis")


def test_the_trainer_of_a_cegis_run_holds_its_schedule_and_a_shielded_one_none(
    tmp_path: Path,
) -> None:
    cegis = make_trainer(dataclasses.replace(SMALL, method="cegis"), tmp_path / "cegis")
    shielded = make_trainer(SMALL, tmp_path / "shielded")
    try:
        assert isinstance(cegis.schedule, CegisSchedule) and shielded.schedule is None
        assert cegis.masking_shield is cegis.shield  # until a clean search, the trained one
    finally:
        cegis.close()
        shielded.close()
    assert (tmp_path / "cegis" / "counterexamples.csv").exists()
    assert not (tmp_path / "shielded" / "counterexamples.csv").exists()


def test_a_cegis_trainer_without_its_schedule_is_refused_before_it_touches_the_run_dir(
    tmp_path: Path,
) -> None:
    with pytest.raises(ShieldkitError, match="cegis method needs its schedule"):
        Trainer(dataclasses.replace(SMALL, method="cegis"), tmp_path / "run")
    with pytest.raises(ShieldkitError, match="unshielded method trains no shield"):
        Trainer(
            dataclasses.replace(SMALL, method="unshielded"),
            tmp_path / "run",
            schedule=CegisSchedule,
        )
    assert not (tmp_path / "run").exists()


def test_the_default_run_dir_names_env_layout_agents_method_and_seed() -> None:
    config = dataclasses.replace(SMALL, method="cegis", layout="isr", seed=3)
    assert default_run_dir(config) == Path("runs/gridworld-isr-k2-cegis-seed3")
