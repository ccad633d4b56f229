"""``shieldkit experiment paper``: run (or resume) the grid, then write the report; the CLI
handler and its exit code."""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence
from pathlib import Path

from shieldkit.config import METHODS
from shieldkit.errors import ShieldkitError
from shieldkit.run_dir import TRIAL_FILE
from shieldkit.sweep.grid import DOMAINS, Domain, TrialResult, check_trial_matches, make_specs
from shieldkit.sweep.report import write_report
from shieldkit.sweep.trials import read_trial, run_local, run_ray


def run_experiment(
    out: Path,
    trials: int,
    preset: str,
    steps: int | None,
    backend: str,
    address: str | None = None,
    workers: int | None = None,
    methods: Sequence[str] = METHODS,
    domains: Sequence[Domain] = DOMAINS,
    extra: Sequence[str] = (),
    argv: Sequence[str] = (),
    progress: bool = True,
    report_only: bool = False,
) -> tuple[Path, list[TrialResult]]:
    """Run (or resume) the grid, then write the report; returns its path and the results.

    ``report_only``: run nothing; write the report from the trials that have finished (the
    unfinished ones are listed in it).
    """
    if trials < 1:
        raise ShieldkitError(f"--trials must be at least 1, got {trials}")
    out.mkdir(parents=True, exist_ok=True)
    specs = make_specs(out, trials, preset, steps, methods, domains, extra)
    for spec in specs:
        check_trial_matches(spec)
    done_already = {s.name for s in specs if (Path(s.run_dir) / TRIAL_FILE).exists()}
    if report_only:
        finished = [s for s in specs if s.name in done_already]
        if not finished:
            raise ShieldkitError(f"no finished trial under {out / 'runs'} to report on")
        results = [read_trial(Path(s.run_dir) / TRIAL_FILE) for s in finished]
        unfinished = [s.name for s in specs if s.name not in done_already]
        return write_report(out, finished, results, argv, 0.0, unfinished), results
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), initial=len(done_already), desc="trials", unit="trial")

    def on_done(res: TrialResult) -> None:
        if bar is not None and res.name not in done_already:
            bar.update(1)

    if backend == "local":
        n = workers or max(1, os.cpu_count() or 1)
        results = run_local(specs, min(n, len(specs)), on_done)
    elif backend == "ray":
        results = run_ray(specs, address, on_done)
    else:
        raise ShieldkitError(f"unknown backend {backend!r}: use local or ray")
    if bar is not None:
        bar.close()
    failed = [r for r in results if r.exit_code != 0]
    if failed:
        raise ShieldkitError(
            f"{len(failed)} trial(s) failed, e.g. {failed[0].name} (exit {failed[0].exit_code}); "
            "run the experiment again to resume"
        )
    report = write_report(out, specs, results, argv, time.perf_counter() - t0)
    return report, results


def _subset(text: str | None, known: Sequence[str], what: str) -> list[str]:
    if text is None:
        return list(known)
    items = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in items if x not in known]
    if bad or not items:
        raise ShieldkitError(
            f"unknown {what} {bad[0] if bad else text!r}: known are {', '.join(known)}"
        )
    return items


def run_experiment_command(args: argparse.Namespace) -> int:
    """CLI handler of ``shieldkit experiment``."""
    methods = _subset(args.methods, METHODS, "method")
    names = _subset(args.domains, [d.name for d in DOMAINS], "domain")
    domains = [d for d in DOMAINS if d.name in names]
    argv = [
        "experiment",
        args.name,
        "--trials",
        str(args.trials),
        "--preset",
        args.preset,
        "--backend",
        args.backend,
        "--out",
        args.out,
    ]
    if args.steps is not None:
        argv += ["--steps", str(args.steps)]
    if args.domains:
        argv += ["--domains", args.domains]
    if args.methods:
        argv += ["--methods", args.methods]
    for item in args.set:
        argv += ["--set", item]
    report, results = run_experiment(
        Path(args.out),
        args.trials,
        args.preset,
        args.steps,
        args.backend,
        args.address,
        args.workers,
        methods=methods,
        domains=domains,
        extra=args.set,
        argv=argv,
        progress=not args.no_progress,
        report_only=args.report_only,
    )
    print(f"report: {report}")
    return experiment_exit_code(results)


def experiment_exit_code(results: Sequence[TrialResult]) -> int:
    """1 (printing the verdict line) when a verified trial's shield fails (1), (2) or (3), else
    0; trials that were not verified (not gridworld, not shielded) do not count."""
    checked = [r for r in results if r.verified is not None]
    failed = [r for r in checked if r.verified is False]
    if not failed:
        return 0
    print(
        f"verdict: {len(failed)} of {len(checked)} verified shields fail (1), (2) or (3), e.g. "
        f"{failed[0].name}; the report is written"
    )
    return 1
