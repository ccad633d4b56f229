"""The ``shieldkit`` command line (contract in docs/design.md).

Exit codes: 0 success / property holds, 1 verification found a violation, 2 bad input or
usage, 70 an internal error (a bug). Errors are one line on stderr, never a traceback. Each subcommand's work lives in its
own module, imported lazily so that ``shieldkit envs`` does not pay for torch or z3.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Collection, Iterator, Sequence

from shieldkit.contract import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_CONFIGURATIONS,
    DEFAULT_EPISODES,
    DEFAULT_MAX_STATES,
    DEFAULT_MAX_VIOLATIONS,
    DEFAULT_PRESET,
    DEFAULT_REPAIR_ROUNDS,
    DEFAULT_REPAIR_STEPS,
    EXIT_BAD_INPUT,
    EXIT_OK,
    MIN_MARGIN,
)
from shieldkit.errors import ShieldkitError, guarded

DESCRIPTION = (
    "Learn decentralized safety shields for multi-agent RL, train MAPPO under them, and "
    "verify them."
)
"""The top-level ``--help`` text (plain text: argparse prints it as is)."""

EPILOG = (
    "Exit codes: 0 success (every checked property holds), 1 a verification found a violation, "
    "2 bad input or usage, 70 an internal error (a bug). Run 'shieldkit COMMAND --help' for a "
    "command's flags and defaults; "
    "README.md lists every command, docs/design.md the file formats."
)
"""Printed after the top-level command list."""


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` to an option's help, unless the default is None, False or []."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        default = action.default
        if default is None or default is False or default == [] or default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


class _Choices(Collection[str]):
    """The values of a flag, read on first use from the module that owns them
    (``shieldkit.config.METHODS``, ...): those modules load torch, which ``shieldkit envs``
    and ``shieldkit --help`` never need."""

    def __init__(self, module: str, name: str) -> None:
        self._where = (module, name)

    def _values(self) -> tuple[str, ...]:
        module, name = self._where
        return tuple(getattr(importlib.import_module(module), name))

    def __contains__(self, value: object) -> bool:
        return value in self._values()

    def __iter__(self) -> Iterator[str]:
        return iter(self._values())

    def __len__(self) -> int:
        return len(self._values())


TRAIN_METHODS = _Choices("shieldkit.config", "METHODS")
"""``--method`` of ``shieldkit train``."""
PRESET_NAMES = _Choices("shieldkit.config", "PRESETS")
"""``--preset`` of ``shieldkit train`` and ``shieldkit experiment``."""
VERIFY_METHODS = _Choices("shieldkit.verify.command", "ALL_METHODS")
"""``--method`` of ``shieldkit verify``."""
REPAIR_METHODS = _Choices("shieldkit.repair", "REPAIR_METHODS")
"""``--method`` of ``shieldkit repair``."""


def _choices(action: argparse.Action, choices: _Choices) -> None:
    """Give ``action`` its choices after ``add_argument``, whose metavar check would read them
    at once (and load their module)."""
    action.choices = choices


def _max_violations_flag(parser: argparse.ArgumentParser, where: str) -> None:
    """``--max-violations N`` of ``verify`` and ``report``."""
    parser.add_argument(
        "--max-violations",
        type=int,
        default=DEFAULT_MAX_VIOLATIONS,
        metavar="N",
        help=f"list the first N entries of each list {where} (-1: all); the counts stay exact",
    )


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors exit 2 with one line (argparse prints the usage too)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"shieldkit: error: {message}\n")
        raise SystemExit(EXIT_BAD_INPUT)


def _cmd_envs(args: argparse.Namespace) -> int:
    from shieldkit.envs import describe_envs

    print(describe_envs())
    return EXIT_OK


def _cmd_train(args: argparse.Namespace) -> int:
    from shieldkit.train_command import run_train_command

    return run_train_command(args)


def _cmd_verify(args: argparse.Namespace) -> int:
    from shieldkit.verify.command import run_verify_command

    return run_verify_command(args)


def _cmd_repair(args: argparse.Namespace) -> int:
    from shieldkit.repair import run_repair_command

    return run_repair_command(args)


def _cmd_export(args: argparse.Namespace) -> int:
    from shieldkit.export import run_export_command

    return run_export_command(args)


def _cmd_prove(args: argparse.Namespace) -> int:
    from shieldkit.verify.prove import run_prove_command

    return run_prove_command(args)


def _cmd_report(args: argparse.Namespace) -> int:
    from shieldkit.verify.command import run_report_command

    return run_report_command(args)


def _cmd_experiment(args: argparse.Namespace) -> int:
    from shieldkit.sweep import run_experiment_command

    return run_experiment_command(args)


def _cmd_demo(args: argparse.Namespace) -> int:
    fleet_only = [
        flag
        for flag, value in (
            ("--floor", args.floor),
            ("--robots", args.robots),
            ("--floor-steps", args.floor_steps),
            ("--seed", args.seed),
        )
        if value is not None
    ]
    if not args.fleet:
        if fleet_only:
            raise ShieldkitError(f"{fleet_only[0]} is an option of shieldkit demo --fleet")
        if args.out is None:
            args.out = "runs/demo"
        from shieldkit.demo import run_demo_command

        return run_demo_command(args)
    if args.steps is not None:
        raise ShieldkitError(
            "--steps is the training length of the ISR demo; with --fleet give --floor-steps"
        )
    if args.out is None:
        args.out = "runs/demo-fleet"
    from shieldkit.fleet_demo import run_fleet_demo_command

    return run_fleet_demo_command(args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand; each sets ``func`` to its handler."""
    from shieldkit import __version__

    parser = _Parser(prog="shieldkit", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"shieldkit {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def add(
        name: str, func: Callable[[argparse.Namespace], int], help: str
    ) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help, formatter_class=_HelpFormatter)
        p.set_defaults(func=func)
        return p

    add("envs", _cmd_envs, "list environments, layouts and agent counts")

    p = add("train", _cmd_train, "train MAPPO with a learned shield (or a baseline)")
    p.add_argument("env", help="environment id: gridworld or overcooked")
    p.add_argument(
        "--layout",
        default=None,
        help="layout name or layout file (default: isr for gridworld, cramped_room for overcooked)",
    )
    p.add_argument("--agents", type=int, default=None, help="number of agents K (default: 2)")
    _choices(
        p.add_argument(
            "--method",
            default="shielded",
            help="shielded: the paper's learned shield; cegis: plus the verifier's counterexamples "
            "as training data; unshielded / reward-aug: the paper's baselines",
        ),
        TRAIN_METHODS,
    )
    _choices(
        p.add_argument(
            "--preset",
            default=DEFAULT_PRESET,
            help="hyperparameters: paper (the paper's sizes, 2e6 steps, hours per run), quick "
            "(smaller networks, 3e5 steps, minutes per run), ci (3,000 steps, for tests)",
        ),
        PRESET_NAMES,
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="total environment steps (default: the preset's), rounded up to whole batches of "
        "B parallel environments (B = 16: 3000 trains 3,008)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument(
        "--num-envs", type=int, default=None, help="parallel environments B (default: 16)"
    )
    p.add_argument("--out", default=None, help="run directory (resumes if it holds a checkpoint)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any config field (repeatable)",
    )
    p.add_argument("--tensorboard", action="store_true", help="also write TensorBoard logs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = add("verify", _cmd_verify, "check a shield exhaustively and/or with z3")
    p.add_argument("path", help="run directory, learned shield file, or table shield file")
    _choices(
        p.add_argument(
            "--method",
            default=None,
            help="gridworld: enumerate every state (exhaustive, the default), ask z3, both and "
            "compare, or storm (the Storm model checker beside the exhaustive check, compared; "
            "extra storm); Overcooked: sampled (rollout states, the default), position (every "
            "reachable chef placement, with bound propagation) or ibp (bound propagation only)",
        ),
        VERIFY_METHODS,
    )
    p.add_argument("--json", default=None, metavar="FILE", help="write the verification JSON")
    p.add_argument("--report", default=None, metavar="DIR", help="write a report directory")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        metavar="N",
        help=f"states per chunk of the streaming exhaustive check (default {DEFAULT_CHUNK_SIZE}); "
        "a local-view shield's compositional check: (class, offset, class) triples per chunk "
        "(default 256)",
    )
    _max_violations_flag(p, "in the JSON and report")
    p.add_argument(
        "--all-violations",
        default=None,
        metavar="FILE",
        help="stream every violation to FILE as JSON lines",
    )
    p.add_argument(
        "--work-dir",
        default=None,
        metavar="DIR",
        help="keep each finished chunk in DIR; a killed check rerun with it resumes there (a "
        "chunk that is not this check's, or is damaged, is recomputed)",
    )
    p.add_argument(
        "--max-states",
        type=int,
        default=DEFAULT_MAX_STATES,
        metavar="N",
        help="refuse (exit 2) a check of more than N states, counted before enumerating; one "
        "that needs more memory than is available is refused too",
    )
    p.add_argument(
        "--backend",
        choices=["local", "ray"],
        default="local",
        help="run the exhaustive (or a local-view shield's compositional) check's chunks here "
        "or as Ray tasks",
    )
    p.add_argument("--address", default=None, help="Ray cluster address (with --backend ray)")
    p.add_argument(
        "--configurations",
        type=int,
        default=DEFAULT_CONFIGURATIONS,
        metavar="M",
        help="--method position: object configurations per chef placement",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=f"rollout episodes of the Overcooked audits (default: {DEFAULT_EPISODES}; refused on a "
        "gridworld shield, which is checked on every state)",
    )
    p.add_argument(
        "--policy",
        default=None,
        metavar="PATH",
        help="sampled audits: roll out this trained policy (policy.safetensors or its run "
        "directory) under the shield instead of random actions",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the sampled audit")
    p.add_argument(
        "--z3-query",
        choices=["auto", "whole", "per_state"],
        default="auto",
        help="z3 encoding: one query over the whole state space, or one query per state",
    )
    p.add_argument(
        "--certificate",
        default=None,
        metavar="CERT",
        help="re-derive this certificate.json: the shield's SHA-256, then every stated field "
        "from a fresh verification under the certificate's conditions",
    )
    p.add_argument(
        "--certificate-out",
        default=None,
        metavar="FILE",
        help="where a certified shield's certificate goes (default: beside the shield)",
    )
    p.add_argument(
        "--layout",
        default=None,
        metavar="L",
        help="local-view shields: the map to check on (a gridworld layout or a fleet map, by "
        "name or file; default: the one the shield records)",
    )
    p.add_argument(
        "--agents",
        type=int,
        default=None,
        metavar="K",
        help="local-view shields: check K agents on every state (exhaustive, liveness "
        "included) instead of the compositional check for every K",
    )
    p.add_argument(
        "--audit-agents",
        type=int,
        default=None,
        metavar="K",
        help="local-view shields: instead, the statistical liveness audit of K agents on the "
        "fleet env of map L (shielded random episodes; a sample, not a proof)",
    )
    p.add_argument(
        "--audit-episodes",
        type=int,
        default=None,
        metavar="N",
        help="episodes of the liveness audit (default 100)",
    )
    p.add_argument(
        "--audit-steps",
        type=int,
        default=None,
        metavar="T",
        help="step limit of each audit episode (default 500)",
    )
    p.add_argument(
        "--runtime",
        choices=["numpy", "onnx"],
        default=None,
        help="an exported artifact directory: evaluate it with this runtime (default: the one "
        "it was exported for)",
    )

    p = add("export", _cmd_export, "write per-agent deployment artifacts that run without torch")
    p.add_argument("shield", help="run directory, learned shield file, or repaired shield file")
    p.add_argument(
        "--format",
        choices=["numpy", "onnx"],
        default="numpy",
        help="numpy: .npz weights for shieldkit.runtime; onnx: one ONNX graph per agent that "
        "computes F_i (needs the export extra)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="the artifact directory")

    p = add(
        "repair",
        _cmd_repair,
        "turn a gridworld shield that fails verification into a certified one",
    )
    p.add_argument(
        "path", help="run directory, learned shield file, table shield file, or local-view shield"
    )
    p.add_argument("--out", required=True, metavar="FILE", help="where the repaired shield goes")
    p.add_argument("--json", default=None, metavar="FILE", help="write the before/after JSON")
    p.add_argument(
        "--layout",
        default=None,
        metavar="L",
        help="local-view shields: the map to certify on for every K (a gridworld layout or a "
        "fleet map; default: the one the file records)",
    )
    p.add_argument(
        "--rounds",
        type=int,
        default=None,
        help=f"fine-tuning rounds before the exception table (default {DEFAULT_REPAIR_ROUNDS}; 0: only the table)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"Adam steps per fine-tuning round (default {DEFAULT_REPAIR_STEPS})",
    )
    p.add_argument(
        "--min-margin",
        type=float,
        default=None,
        metavar="M",
        help="smallest |F_i - t| the repaired networks may decide with, and beyond each "
        f"entry's float error bound (default {MIN_MARGIN:g}); closer states get exact exception "
        "entries",
    )
    _choices(
        p.add_argument(
            "--method",
            default="auto",
            help="how the repaired file is verified: auto is both (exhaustive and z3) where z3's "
            "whole-space query applies (ISR K=2), else exhaustive",
        ),
        REPAIR_METHODS,
    )
    p.add_argument(
        "--permissive",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="give back the blocked safe actions: every state gets a largest safe box where "
        "liveness allows it (default; --no-permissive: only remove actions)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the fine-tuning")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads of the fine-tuning and verification (0: torch's default); one, as "
        "in training, is the fastest on a busy machine and reproducible",
    )

    p = add("prove", _cmd_prove, "z3 proofs of the architecture's guarantees")
    p.add_argument("--json", default=None, metavar="FILE", help="write the results as JSON")

    p = add("report", _cmd_report, "learning curves, shield statistics and verification")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", required=True, help="report directory")
    _max_violations_flag(p, "of each run's verification")

    p = add("experiment", _cmd_experiment, "reproduce the paper's experiments")
    p.add_argument("name", choices=["paper"], help="the experiment: the paper's grid")
    p.add_argument("--trials", type=int, default=10, help="trials per method and domain")
    _choices(
        p.add_argument(
            "--preset",
            default=DEFAULT_PRESET,
            help="hyperparameters of every trial; the paper's grid at the paper preset takes "
            "hours per trial, quick minutes (--preset paper for the paper's sizes)",
        ),
        PRESET_NAMES,
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="environment steps per trial (default: the preset's)",
    )
    p.add_argument(
        "--backend", choices=["local", "ray"], default="local", help="process pool or Ray"
    )
    p.add_argument("--address", default=None, help="Ray cluster address")
    p.add_argument(
        "--workers", type=int, default=None, help="local processes (default: one per core)"
    )
    p.add_argument(
        "--domains",
        default=None,
        help="comma-separated subset of isr,cramped_room,coordination_ring",
    )
    p.add_argument(
        "--methods",
        default=None,
        help="comma-separated subset of shielded,unshielded,reward-aug,cegis",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override passed to every trial (repeatable)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: write the report from the trials that have finished",
    )
    p.add_argument("--out", required=True, help="experiment directory (resumes its trials)")

    p = add(
        "demo",
        _cmd_demo,
        "the main job on ISR: train a shielded run, then verify, repair, prove and report",
    )
    p.add_argument(
        "--out",
        default=None,
        help="where the run, shields and report go (default: runs/demo; with --fleet "
        "runs/demo-fleet)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="training steps (default: the quick preset's 300,000; fewer for a faster look), "
        "rounded up to whole batches of B = 16 parallel environments (3000 trains 3,008)",
    )
    p.add_argument(
        "--fleet",
        action="store_true",
        help="the fleet demo instead: learn a local-view shield, certify it for every number "
        "of robots, run a warehouse floor of robots under it, animate it",
    )
    p.add_argument(
        "--floor",
        default=None,
        help="with --fleet: the floor map (default: warehouse-10-20-10-2-1)",
    )
    p.add_argument(
        "--robots", type=int, default=None, help="with --fleet: robots on the floor (default: 100)"
    )
    p.add_argument(
        "--floor-steps",
        type=int,
        default=None,
        help="with --fleet: steps the floor runs (default: 3000)",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="with --fleet: the seed of everything (default: 0)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``shieldkit`` script; returns the exit code."""
    args = build_parser().parse_args(argv)
    return guarded(lambda: int(args.func(args)))


if __name__ == "__main__":
    raise SystemExit(main())
