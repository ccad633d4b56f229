"""The local process pool of ``shieldkit experiment``, whose workers never outlive it.

``WorkerPool`` is a ``ProcessPoolExecutor`` with spawned workers (no forked torch state) that
exit when the process that made the pool dies, even by SIGKILL, and take the multiprocessing
resource tracker with them. Only the standard library and ``shieldkit.contract``'s constants
are imported here, so a worker starts without importing torch before its first call needs it.
"""

from __future__ import annotations

import functools
import os
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from typing import ParamSpec, TypeVar

from shieldkit.contract import EXIT_SIGNAL_BASE

ORPHANED_EXIT = EXIT_SIGNAL_BASE + signal.SIGTERM
"""A pool worker's result for a trial it did not start because the experiment process that
queued it is gone (what the trial would exit with had SIGTERM stopped it: 128 + 15)."""

ORPHAN_GRACE_S = 600.0
"""How long a pool worker whose experiment process died lets its running trial stop (the
parent-death SIGTERM makes training stop after a checkpoint) before it exits anyway."""

WATCH_INTERVAL_S = 0.25
"""How often a pool worker's watchdog thread checks that its experiment process is alive."""

_parent_pid: int | None = None
"""In a pool worker: the pid of the process that made the pool (``_die_with_parent``)."""

_in_call = threading.Lock()
"""Held by a pool worker while it runs a call, so that its watchdog lets that call finish."""

_P = ParamSpec("_P")
_T = TypeVar("_T")


def parent_gone() -> bool:
    """In a pool worker: whether the process that made the pool is gone (elsewhere False)."""
    return _parent_pid is not None and os.getppid() != _parent_pid


def _die_with_parent(parent: int) -> None:
    """Pool initializer: a worker never outlives the experiment process ``parent``.

    On Linux the kernel sends SIGTERM when the parent dies (``PR_SET_PDEATHSIG``; it fires
    when the thread that started the worker exits, and the pool starts its workers from the
    thread that submits, which outlives the pool). Everywhere, a daemon thread
    (``_watch_parent``) polls ``os.getppid()``: once the parent is gone it lets the running
    trial stop and exits the worker, which would otherwise wait forever for the next call on
    a queue whose write end it holds itself. The multiprocessing resource tracker exits when
    the last holder of its pipe is gone, and the workers hold it (spawn passes its fd on), so
    it goes with them."""
    global _parent_pid
    _parent_pid = parent
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    threading.Thread(
        target=_watch_parent, args=(parent,), name="shieldkit-parent-watch", daemon=True
    ).start()


def _watch_parent(parent: int) -> None:
    """Exit this pool worker once ``parent`` is gone: at once when it is idle, else after
    SIGTERM has stopped its trial (a trainer stops after a checkpoint), ``ORPHAN_GRACE_S`` at
    most. On Linux the parent-death signal has already sent that SIGTERM; a second is
    ignored by the trainer."""
    while os.getppid() == parent:
        time.sleep(WATCH_INTERVAL_S)
    if not _in_call.acquire(blocking=False):
        os.kill(os.getpid(), signal.SIGTERM)
        _in_call.acquire(timeout=ORPHAN_GRACE_S)
    os._exit(ORPHANED_EXIT)


def _call_in_worker(fn: Callable[_P, _T], *args: _P.args, **kwargs: _P.kwargs) -> _T:
    """Run one call of the pool while holding ``_in_call``; none starts once the experiment
    process is gone (the worker exits instead)."""
    with _in_call:
        if parent_gone():
            os._exit(ORPHANED_EXIT)
        return fn(*args, **kwargs)


class WorkerPool(ProcessPoolExecutor):
    """The local pool of ``shieldkit experiment``: spawned workers (no forked torch state)
    that die with the process that made the pool, even when it is killed with SIGKILL
    (``_die_with_parent``), and take the resource tracker with them."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp

        super().__init__(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_die_with_parent,
            initargs=(os.getpid(),),
        )

    def submit(self, fn: Callable[_P, _T], /, *args: _P.args, **kwargs: _P.kwargs) -> Future[_T]:
        """``ProcessPoolExecutor.submit`` of ``fn`` run by ``_call_in_worker``."""
        return super().submit(functools.partial(_call_in_worker, fn, *args, **kwargs))
