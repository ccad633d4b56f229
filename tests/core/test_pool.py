"""The local experiment pool: its workers and the multiprocessing resource tracker never
outlive the experiment process, even when it is killed with SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

# A stand-in for an experiment: a WorkerPool whose calls behave like training (SIGTERM asks
# them to stop, and they take a moment to write a checkpoint), more calls queued than workers.
EXPERIMENT = textwrap.dedent(
    """
    import os, signal, sys, time
    from multiprocessing import resource_tracker
    from pathlib import Path

    from shieldkit.pool import WorkerPool

    def train_like(out: str, seconds: float) -> int:
        stop = []
        signal.signal(signal.SIGTERM, lambda signum, frame: stop.append(signum))
        Path(out, f"worker-{os.getpid()}").touch()
        end = time.time() + seconds
        while time.time() < end and not stop:
            time.sleep(0.02)
        time.sleep(0.3)  # the checkpoint
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        return os.getpid()

    if __name__ == "__main__":
        out = sys.argv[1]
        with WorkerPool(2) as pool:
            futures = [pool.submit(train_like, out, 60.0) for _ in range(6)]
            Path(out, f"tracker-{resource_tracker._resource_tracker._pid}").touch()
            for f in futures:
                f.result()
    """
)


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for PID 1 to reap it counts as gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return fields[0] != "Z"


def _pids(folder: Path, prefix: str) -> list[int]:
    return [int(p.name.split("-")[1]) for p in folder.glob(f"{prefix}-*")]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_pool_workers_and_the_resource_tracker_exit_when_the_experiment_is_killed(
    tmp_path: Path,
) -> None:
    script = tmp_path / "experiment.py"
    script.write_text(EXPERIMENT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], cwd=tmp_path)
    deadline = time.time() + 60
    while time.time() < deadline and (
        len(_pids(tmp_path, "worker")) < 2 or not _pids(tmp_path, "tracker")
    ):
        assert proc.poll() is None, "the experiment stand-in exited early"
        time.sleep(0.05)
    children = _pids(tmp_path, "worker") + _pids(tmp_path, "tracker")
    assert len(children) == 3 and all(_alive(pid) for pid in children)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(pid) for pid in children):
        time.sleep(0.05)
    survivors = [pid for pid in children if _alive(pid)]
    for pid in survivors:  # do not leave them behind when the test fails
        os.kill(pid, signal.SIGKILL)
    assert survivors == [], f"{survivors} outlived the experiment process"
    # No queued call started after the kill: only the two first calls ran.
    assert len(_pids(tmp_path, "worker")) == 2
