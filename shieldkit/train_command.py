"""``shieldkit train``: the command layer over the trainer.

``make_trainer`` builds a ``train.Trainer`` with the schedule its method needs (``cegis``:
``shieldkit.cegis.schedule.CegisSchedule``), so that the core trainer imports nothing of the
layers above it; ``train`` runs one; ``config_from_args``, ``default_run_dir``,
``run_train_command`` and ``run_training`` are the command line's glue (``experiment`` and the
demo train through ``run_training`` and ``train``, never through ``cli.main``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
from pathlib import Path
from typing import Any

from shieldkit.cegis.schedule import CegisSchedule
from shieldkit.config import TrainConfig, apply_overrides, preset_config
from shieldkit.contract import EXIT_SIGNAL_BASE
from shieldkit.run_dir import CONFIG_FILE
from shieldkit.train import RunResult, Trainer


def schedule_for(config: TrainConfig) -> Any:
    """The ``ShieldSchedule`` factory of ``config.method`` (None: the paper's methods)."""
    if config.method == "cegis":
        return CegisSchedule
    return None


def make_trainer(
    config: TrainConfig, out_dir: str | os.PathLike[str], resume: bool = True
) -> Trainer:
    """A ``Trainer`` of ``config`` into ``out_dir`` with its method's schedule."""
    return Trainer(config, out_dir, resume=resume, schedule=schedule_for(config))


def train(config: TrainConfig, out_dir: str | os.PathLike[str], resume: bool = True) -> RunResult:
    """Train with ``config`` into ``out_dir`` (resuming from its checkpoint if it has one)."""
    return make_trainer(config, out_dir, resume=resume).run()


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The resolved ``TrainConfig`` of ``shieldkit train`` flags: the preset for the domain
    (``preset_config``), then the explicit flags, then every ``--set KEY=VALUE`` in order."""
    config = preset_config(args.preset, args.env, args.method)
    changes: dict[str, Any] = {"seed": args.seed}
    if args.layout is not None:
        changes["layout"] = args.layout
    if args.agents is not None:
        changes["agents"] = args.agents
    if args.steps is not None:
        changes["total_steps"] = args.steps
    if args.num_envs is not None:
        changes["num_envs"] = args.num_envs
    if args.tensorboard:
        changes["tensorboard"] = True
    if args.no_progress:
        changes["progress"] = False
    config = dataclasses.replace(config, **changes)
    return apply_overrides(config, list(args.set))


def default_run_dir(config: TrainConfig) -> Path:
    """``runs/<env>-<layout>-k<K>-<method>-seed<S>`` (layout files by their stem)."""
    layout = Path(config.resolved_layout).stem
    return (
        Path("runs") / f"{config.env}-{layout}-k{config.agents}-{config.method}-seed{config.seed}"
    )


def run_train_command(args: argparse.Namespace) -> int:
    """``shieldkit train``: returns the exit code. A NonFiniteError propagates to
    ``shieldkit.cli.main``, which prints it as one line and exits 2, as for every command."""
    config = config_from_args(args)
    return run_training(config, Path(args.out) if args.out is not None else None)


def run_training(config: TrainConfig, out: Path | None = None) -> int:
    """Train (or resume) into ``out`` (None: ``default_run_dir``) as ``shieldkit train`` does:
    its notes on stderr, its last line on stdout; returns its exit code (0, or
    ``EXIT_SIGNAL_BASE`` + the signal that stopped it after a checkpoint)."""
    out = default_run_dir(config) if out is None else out
    trainer = make_trainer(config, out)
    if trainer.added_fields:
        print(
            f"note: {out / CONFIG_FILE} predates the fields {', '.join(trainer.added_fields)}; "
            "the run continues with these values (--set chooses others)",
            file=sys.stderr,
        )
    for note in trainer.notes:
        print(f"note: {note}", file=sys.stderr)
    result = trainer.run()
    if result.signal is not None:
        name = signal.Signals(result.signal).name
        print(
            f"shieldkit: {name} received: checkpoint written at step {result.env_steps} in "
            f"{out}; run the same command to resume",
            file=sys.stderr,
        )
        return EXIT_SIGNAL_BASE + result.signal
    state = "finished" if result.finished else "stopped"
    resumed = f", resumed from {result.resumed_from}" if result.resumed_from is not None else ""
    print(
        f"{state}: {result.env_steps} steps, {result.episodes} episodes in "
        f"{result.seconds:.1f} s{resumed} -> {out}"
    )
    return 0
