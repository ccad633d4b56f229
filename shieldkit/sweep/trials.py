"""Running trials: one trial (train, then verify a gridworld shield) under its directory's
lock, and the grid on a local process pool or as Ray tasks."""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shieldkit.contract import DEFAULT_MAX_VIOLATIONS
from shieldkit.errors import ShieldFileError, ShieldkitError, guarded
from shieldkit.fileio import atomic_write_text, exclusive_lock
from shieldkit.pool import ORPHANED_EXIT, WorkerPool, parent_gone
from shieldkit.run_dir import METRICS_FILE, SHIELD_FILENAME, TRIAL_FILE, VERIFICATION_FILE
from shieldkit.sweep.grid import TrialResult, TrialSpec
from shieldkit.untrusted import read_json

if TYPE_CHECKING:
    from shieldkit.verify.results import VerificationResult


def read_trial(path: Path) -> TrialResult:
    """The ``TrialResult`` recorded in a trial's ``trial.json``; ShieldFileError naming the
    file when it is not one."""
    data = read_json(path, "trial record")
    try:
        return TrialResult(**data)
    except TypeError:  # not an object, or its fields are not TrialResult's
        raise ShieldFileError(
            f"{path}: not a trial record (its fields are not a trial's)"
        ) from None


def run_trial(spec: TrialSpec) -> TrialResult:
    """Train (resuming if a checkpoint exists), then verify a gridworld shield.

    One torch thread per trial, whatever the backend, so that the same seed gives the same
    numbers on the local pool and on Ray. A local pool worker whose experiment process is
    gone starts nothing: the pool had already handed it the next queued trials, and the
    parent-death SIGTERM, which stops the trial running then, is delivered only once.
    """
    if parent_gone():
        return TrialResult(
            spec.name, ORPHANED_EXIT, 0.0, None, None, {"skipped": "experiment process gone"}
        )
    import torch

    torch.set_num_threads(1)
    run_dir = Path(spec.run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    # One writer per run directory: a worker orphaned by a killed experiment may still be
    # training this trial; the resumed experiment waits for it instead of writing alongside.
    # (The trainer then takes the run directory's own lock, which never waits.)
    with exclusive_lock(run_dir.parent / f".{run_dir.name}.lock", wait=True):
        return _run_trial_locked(spec)


def _run_trial_locked(spec: TrialSpec) -> TrialResult:
    from shieldkit.train_command import run_training
    from shieldkit.verify.results import positions_key

    run_dir = Path(spec.run_dir)
    marker = run_dir / TRIAL_FILE
    if marker.exists():
        return read_trial(marker)
    resumed = (run_dir / METRICS_FILE).exists()
    t0 = time.perf_counter()
    # What ``shieldkit train`` prints and exits with, errors included.
    code = guarded(lambda: run_training(spec.train_config(), run_dir))
    train_seconds = time.perf_counter() - t0
    verified: bool | None = None
    violating: int | None = None
    extra: dict[str, Any] = {"resumed": resumed, "train_seconds": train_seconds}
    if code == 0 and spec.domain.env == "gridworld" and (run_dir / SHIELD_FILENAME).exists():
        checked: list[VerificationResult] = []
        guarded(lambda: _verify_trial(run_dir, checked))
        if checked:
            ver = checked[0]
            verified = ver.holds
            # Over the listed violations, as verification.json lists them.
            violating = len({positions_key(v.positions) for v in ver.violations})
            extra["empty_sets"] = len(ver.empty)
            extra["conservativeness"] = ver.to_json()["conservativeness"]
    result = TrialResult(spec.name, code, time.perf_counter() - t0, verified, violating, extra)
    if code == 0:
        atomic_write_text(marker, json.dumps(asdict(result), indent=2))
    return result


def _verify_trial(run_dir: Path, checked: list[VerificationResult]) -> int:
    """``shieldkit verify RUN_DIR --method exhaustive --json RUN_DIR/verification.json``:
    prints its summary, writes the JSON and, when certified, the certificate beside the
    shield; appends the result to ``checked``."""
    from shieldkit.verify import certificate as cert_mod
    from shieldkit.verify.command import (
        exit_code,
        load_for_verify,
        verification_lines,
        verify_shield,
    )
    from shieldkit.verify.streaming import StreamOptions

    shield = load_for_verify(run_dir)
    stream = StreamOptions(max_listed=DEFAULT_MAX_VIOLATIONS, progress=sys.stderr.isatty())
    result = verify_shield(shield, "exhaustive", stream=stream)
    print("\n".join(verification_lines(result)))
    result.write_json(run_dir / VERIFICATION_FILE)
    checked.append(result)
    if result.certified:
        cert = cert_mod.build_certificate(result, shield, run_dir)
        written = cert_mod.write_certificate(cert, cert_mod.default_certificate_path(run_dir))
        print(f"certificate {written}")
    return exit_code(result)


def run_local(
    specs: Sequence[TrialSpec], workers: int, on_done: Callable[[TrialResult], None] | None = None
) -> list[TrialResult]:
    """Run trials on a ``WorkerPool`` of ``workers`` processes."""
    from concurrent.futures import as_completed

    results: dict[str, TrialResult] = {}
    with WorkerPool(workers) as pool:
        futures = {pool.submit(run_trial, s): s for s in specs}
        for fut in as_completed(futures):
            res = fut.result()
            results[res.name] = res
            if on_done is not None:
                on_done(res)
    return [results[s.name] for s in specs]


def run_ray(
    specs: Sequence[TrialSpec],
    address: str | None,
    on_done: Callable[[TrialResult], None] | None = None,
) -> list[TrialResult]:
    """Run each trial as a Ray task, on the cluster at ``address`` or on a local Ray."""
    try:
        import ray
    except ImportError as exc:
        raise ShieldkitError("the ray backend needs Ray: pip install 'shieldkit[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(
            address=address,
            include_dashboard=False,
            logging_level=logging.ERROR,
            log_to_driver=False,
        )
    try:
        task = ray.remote(num_cpus=1)(run_trial)
        pending = {task.remote(s): s for s in specs}
        results: dict[str, TrialResult] = {}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                res = ray.get(ref)
                results[res.name] = res
                pending.pop(ref)
                if on_done is not None:
                    on_done(res)
        return [results[s.name] for s in specs]
    finally:
        if started:
            ray.shutdown()
