"""Atomic file writes, the run-directory lock, and cleanup of a dead writer's temp files.

``atomic_write_bytes``: a reader sees the old file or the new one, never half of one, and the new
file survives a power loss. Every writer of shieldkit goes through it. Its temporary files are
named ``.<name>.<pid>.<random>.tmp``, so that ``remove_stale_temps`` can tell the temp files of
a writer that died (its PID is gone) from those of one still writing.

``exclusive_lock``: one writer per run directory (``train``, ``repair`` output, ``experiment``
trials). A second writer gets a ``ShieldkitError`` naming the PID that holds the lock; readers
(``verify``, ``report``) never take it, so they never block.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

from shieldkit.errors import ShieldkitError

LOCK_FILE = ".shieldkit.lock"
"""The lock file inside a run directory (it holds the PID of the writer)."""

_TEMP = re.compile(r"^\.(?P<name>.+?)\.(?:(?P<pid>\d+)\.)?[A-Za-z0-9_]{8}\.tmp$")


def _with_path(exc: OSError, path: Path) -> OSError:
    """``exc`` itself when it names a file, else the same error naming ``path``."""
    if exc.filename:
        return exc
    return OSError(exc.errno, exc.strerror or str(exc), str(path))


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """fsync a directory, so that renames and new files in it survive a power loss."""
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably; returns the path.

    The bytes go to a temporary file in the same directory, which is fsynced and moved into
    place with ``os.replace``; then the directory is fsynced, so the rename survives a power
    loss. The file gets the permissions of an ordinary new file (the umask), not mkstemp's
    0600. Raises OSError naming the path (a full disk included) when it cannot be written; the
    temporary file is then removed.
    """
    target = Path(path)
    try:
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp", dir=target.parent
        )
    except OSError as exc:
        raise _with_path(exc, target) from None
    tmp = Path(tmp_name)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
        fsync_dir(target.parent)
    except OSError as exc:
        raise _with_path(exc, target) from None
    finally:
        tmp.unlink(missing_ok=True)
    return target


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """``atomic_write_bytes`` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_temps(directory: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files of ``atomic_write_bytes`` in ``directory`` whose writer is
    dead (its PID is gone; temps of older shieldkit versions carry no PID and count as dead).
    Call it while holding the directory's ``exclusive_lock``. Returns the removed paths."""
    removed: list[Path] = []
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        for entry in os.scandir(directory):
            match = _TEMP.match(entry.name)
            if match is None or not entry.is_file(follow_symlinks=False):
                continue
            pid = match.group("pid")
            if pid is not None and _alive(int(pid)):
                continue
            Path(entry.path).unlink(missing_ok=True)
            removed.append(Path(entry.path))
    return removed


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike[str], wait: bool = False) -> Iterator[None]:
    """Hold an exclusive ``flock`` on the file ``path`` (created if needed) for the block, with
    this process's PID written in it. ``wait=False``: when another process holds it, raise a
    ``ShieldkitError`` naming that PID; ``wait=True``: wait for it. The kernel drops the lock
    when its holder dies, so a killed writer never leaves a stale lock. A no-op where fcntl
    does not exist."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    lock = Path(path)
    try:
        fh = open(lock, "a+")
    except OSError as exc:
        raise _with_path(exc, lock) from None
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            raise ShieldkitError(
                f"{lock.parent} is being written by another shieldkit process (PID {holder}); "
                "wait for it to finish or stop it, or choose another --out"
            ) from None
        try:
            fh.seek(0)
            fh.truncate()
            fh.write(f"{os.getpid()}\n")
            fh.flush()
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@contextlib.contextmanager
def run_dir_lock(run_dir: str | os.PathLike[str]) -> Iterator[Path]:
    """The writer's lock of a run directory (created if needed): ``exclusive_lock`` on its
    ``LOCK_FILE`` without waiting, then ``remove_stale_temps``. Yields the directory."""
    directory = Path(run_dir)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _with_path(exc, directory) from None
    with exclusive_lock(directory / LOCK_FILE):
        remove_stale_temps(directory)
        yield directory
