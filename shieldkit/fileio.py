"""Atomic file writes, the run-directory lock, and cleanup of a dead writer's temp files.

``atomic_write_bytes``: a reader sees the old file or the new one, never half of one, and the new
file survives a power loss. Every writer of shieldkit goes through it (``atomic_write_chunks``
for output streamed in parts). Its temporary files are named ``.<name>.<pid>.<random>.tmp``, so
that ``remove_stale_temps`` can tell the temp files of a writer that died (its PID is gone)
from those of one still writing.

A writer writes *into* the path it is given and never replaces what that path is:

- a regular file, or nothing: the atomic temp-file-and-rename write above;
- a symlink (to a file, or dangling): the link is followed and the file it points to is written
  atomically (created when missing); the link stays a link. A symlink loop is refused
  (``OSError`` ELOOP naming the path);
- a character or block device (``/dev/null``, a terminal) or a FIFO: written through, opened
  for writing without creating, truncating or renaming anything (no atomicity: it is a stream).
  A FIFO is opened non-blocking first, so a FIFO nobody reads is refused at once (``OSError``
  ENXIO naming it) instead of hanging; once open, the writes block until the reader takes them;
- a directory, a socket or anything else: refused (``OSError`` naming the path).

The CLI turns each of those ``OSError`` into one line on stderr and exit 2. The kind is checked
just before writing; a path swapped for another kind in between is not guarded against.

``check_outputs``: no output path of a command may be one of its inputs or a file of an input
run directory (resolved paths and inodes compared), nor may two outputs be one file.

``exclusive_lock``: one writer per run directory (``train``, ``repair`` output, ``experiment``
trials). A second writer gets a ``ShieldkitError`` naming the PID that holds the lock; readers
(``verify``, ``report``) never take it, so they never block.
"""

from __future__ import annotations

import contextlib
import errno
import fnmatch
import os
import re
import stat
import tempfile
from collections.abc import Iterable, Iterator, Sequence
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


def _write_through(path: Path, chunks: Iterable[bytes], fifo: bool) -> None:
    """Write ``chunks`` into the device or FIFO at ``path`` (opened, never created or renamed)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        if fifo and exc.errno == errno.ENXIO:
            raise OSError(
                errno.ENXIO, "a FIFO with no reader (start its reader first)", str(path)
            ) from None
        raise _with_path(exc, path) from None
    try:
        # Non-blocking only to open a FIFO without a reader; the writes wait for the reader.
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        with os.fdopen(fd, "wb", closefd=True) as fh:
            fd = -1
            for chunk in chunks:
                fh.write(chunk)
    except OSError as exc:
        raise _with_path(exc, path) from None
    finally:
        if fd >= 0:
            os.close(fd)


def _atomic_replace(target: Path, chunks: Iterable[bytes]) -> None:
    """Write ``chunks`` to a temp file beside ``target``, fsync it and rename it over ``target``."""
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
            for chunk in chunks:
                fh.write(chunk)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
        fsync_dir(target.parent)
    except OSError as exc:
        raise _with_path(exc, target) from None
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_chunks(path: str | os.PathLike[str], chunks: Iterable[bytes]) -> Path:
    """Write the concatenation of ``chunks`` to ``path``; returns the path as given.

    What happens depends on what ``path`` is (see the module docstring): a regular file, a
    missing path or a symlink to either gets a temporary file in the same directory as the
    file, fsynced and moved into place with ``os.replace``, then the directory is fsynced, so
    the rename survives a power loss; the file gets the permissions of an ordinary new file
    (the umask), not mkstemp's 0600. A device or FIFO is written through; a directory, a
    socket or a symlink loop is refused. Raises OSError naming the path (a full disk included)
    when it cannot be written; the temporary file is then removed.
    """
    given = Path(path)
    try:
        info: os.stat_result | None = os.stat(given)  # follows symlinks
    except FileNotFoundError:
        info = None
    except OSError as exc:  # a symlink loop (ELOOP), a path through a file (ENOTDIR), ...
        raise _with_path(exc, given) from None
    if info is None or stat.S_ISREG(info.st_mode):
        # Through a symlink, the file it points to is replaced and the link is kept.
        target = Path(os.path.realpath(given)) if given.is_symlink() else given
        _atomic_replace(target, chunks)
    elif stat.S_ISDIR(info.st_mode):
        raise IsADirectoryError(
            errno.EISDIR, "a directory, not a file: give a file name", str(given)
        )
    elif stat.S_ISFIFO(info.st_mode) or stat.S_ISCHR(info.st_mode) or stat.S_ISBLK(info.st_mode):
        _write_through(given, chunks, fifo=stat.S_ISFIFO(info.st_mode))
    else:
        raise OSError(errno.EINVAL, "not a file, device or FIFO that can be written", str(given))
    return given


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably; returns the path.

    ``atomic_write_chunks`` of one chunk: a regular file is replaced by a temporary file
    moved into place, a device or FIFO is written through, a directory is refused.
    """
    return atomic_write_chunks(path, (data,))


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


RUN_FILES = (
    "shield.safetensors",
    "policy.safetensors",
    "checkpoint*",
    "config.json",
    "metrics.csv",
    "manifest.json",
    "counterexamples.csv",
    "shield_diagnostics.csv",
    "trial.json",
    "certificate.json",
    LOCK_FILE,
    "chunk-*.npz",
)
"""Name patterns of the files of a run directory (and of a verify work directory) that no
command may write an output over: what ``train`` resumes from, what ``verify`` reads, and a
streaming check's finished chunks."""

Labelled = Sequence[tuple[str, "str | os.PathLike[str] | None"]]
"""(label, path) pairs; a None path is skipped."""


def _real(path: str | os.PathLike[str]) -> str:
    return os.path.realpath(os.fspath(path))


def _same(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """The same resolved path, or the same file through another name (a hard link)."""
    if _real(a) == _real(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _protected(directory: Path, name: str, may_replace: Sequence[str]) -> bool:
    return any(fnmatch.fnmatchcase(name, p) for p in RUN_FILES) and not any(
        _same(directory / name, m) for m in may_replace
    )


def check_outputs(
    outputs: Labelled,
    inputs: Labelled = (),
    input_dirs: Labelled = (),
    may_replace: Sequence[str | os.PathLike[str]] = (),
) -> None:
    """ShieldkitError (one line naming both) when an output would overwrite an input.

    ``outputs``: (flag, path) of every file or directory the command writes. ``inputs``:
    (description, path) of the files it reads. ``input_dirs``: (description, path) of the run
    (or work) directories it reads: no output may be one, nor one of their ``RUN_FILES`` (by
    name, whether it exists yet or not, and by inode), except the files in ``may_replace``,
    which the command rewrites by design (``verify``'s ``certificate.json`` beside the
    shield). Two outputs may not be one file either. Paths are compared resolved, so a
    symlink or a hard link to an input is caught too.
    """
    outs = [(flag, Path(p)) for flag, p in outputs if p is not None and os.fspath(p) != ""]
    ins = [(what, Path(p)) for what, p in inputs if p is not None]
    dirs = [(what, Path(p)) for what, p in input_dirs if p is not None]
    replace = [os.fspath(m) for m in may_replace]
    for i, (flag, out) in enumerate(outs):
        for other, path in outs[:i]:
            if _same(out, path):
                raise ShieldkitError(
                    f"{other} and {flag} are the same file {out}: give each its own path"
                )
        for what, path in ins:
            if _same(out, path):
                raise ShieldkitError(f"{flag} {out} is {what} {path}: write it elsewhere")
        real = Path(_real(out))
        for what, directory in dirs:
            if _same(out, directory):
                raise ShieldkitError(f"{flag} {out} is {what} {directory}: write it elsewhere")
            if real.parent == Path(_real(directory)) and _protected(directory, real.name, replace):
                raise ShieldkitError(
                    f"{flag} {out} is {real.name} of {what} {directory}: write it elsewhere"
                )
            if not out.exists():
                continue
            with contextlib.suppress(OSError):
                for entry in os.scandir(directory):
                    if _protected(directory, entry.name, replace) and _same(out, entry.path):
                        raise ShieldkitError(
                            f"{flag} {out} is {entry.name} of {what} {directory} (the same "
                            "file under another name): write it elsewhere"
                        )
