"""``shieldkit.fileio``: every writer writes *into* the path it is given and never replaces what
the path is (a regular file is replaced atomically, a symlink keeps pointing where it did, a
device or FIFO is written through, a directory or a symlink loop is refused: exit 2, one line,
from the CLI); a failed write leaves the old file and no temp file; one writer per run
directory; a dead writer's temp files are removed; no output may overwrite an input."""

from __future__ import annotations

import errno
import os
import stat
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.cli import main
from shieldkit.envs.gridworld import load_layout
from shieldkit.errors import ShieldkitError
from shieldkit.fileio import (
    LOCK_FILE,
    atomic_write_bytes,
    atomic_write_chunks,
    atomic_write_text,
    check_outputs,
    exclusive_lock,
    remove_stale_temps,
    run_dir_lock,
)

DEV_NULL = Path("/dev/null")


@pytest.fixture(autouse=True)
def replace_only_regular_files(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Fail a test, before any harm, if a write renames over anything but a regular file or
    nothing (these tests may run as root, where a wrong rename would replace /dev/null)."""
    real = os.replace

    def guarded(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        try:
            mode = os.lstat(dst).st_mode
        except FileNotFoundError:
            mode = stat.S_IFREG
        assert stat.S_ISREG(mode), f"os.replace over {dst}, which is not a regular file"
        real(src, dst)

    monkeypatch.setattr(os, "replace", guarded)
    yield


def _no_temps(folder: Path) -> bool:
    return not list(folder.glob(".*.tmp"))


def test_a_regular_file_is_replaced_by_a_new_one_and_a_missing_one_is_created(
    tmp_path: Path,
) -> None:
    old = tmp_path / "old.json"
    old.write_bytes(b"old")
    inode = old.stat().st_ino
    atomic_write_bytes(old, b"new")
    atomic_write_bytes(tmp_path / "missing.json", b"fresh")
    assert old.read_bytes() == b"new" and old.stat().st_ino != inode  # renamed into place
    assert (tmp_path / "missing.json").read_bytes() == b"fresh" and _no_temps(tmp_path)


@given(data=st.binary(max_size=4096), dangling=st.booleans())
def test_a_symlink_stays_a_link_and_the_file_it_points_to_gets_the_bytes(
    tmp_path_factory: pytest.TempPathFactory, data: bytes, dangling: bool
) -> None:
    folder = tmp_path_factory.mktemp("link")
    (folder / "real").mkdir()
    target = folder / "real" / "target.json"
    if not dangling:
        target.write_bytes(b"previous")
    link = folder / "link.json"
    link.symlink_to(Path("real") / "target.json")
    assert atomic_write_chunks(link, [data[:7], data[7:]]) == link
    assert link.is_symlink() and os.readlink(link) == str(Path("real") / "target.json")
    assert target.read_bytes() == data and stat.S_ISREG(target.lstat().st_mode)
    assert _no_temps(folder) and _no_temps(folder / "real")


def test_a_symlink_loop_is_refused_naming_it(tmp_path: Path) -> None:
    (tmp_path / "a").symlink_to("b")
    (tmp_path / "b").symlink_to("a")
    with pytest.raises(OSError) as info:
        atomic_write_bytes(tmp_path / "a", b"x")
    assert info.value.errno == errno.ELOOP and info.value.filename == str(tmp_path / "a")
    assert (tmp_path / "a").is_symlink() and os.readlink(tmp_path / "a") == "b"


def test_a_directory_is_refused_and_left_as_it_was(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "kept").write_text("kept")
    with pytest.raises(IsADirectoryError, match="a directory"):
        atomic_write_bytes(folder, b"x")
    assert folder.is_dir() and (folder / "kept").read_text() == "kept" and _no_temps(tmp_path)


def test_a_fifo_is_written_through_to_its_reader_and_stays_a_fifo(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []

    def read() -> None:
        with open(fifo, "rb") as fh:
            got.append(fh.read())

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    data = os.urandom(200_000)  # more than a pipe buffer: the writes wait for the reader
    for _ in range(200):  # the reader must have opened its end, else the write is refused
        try:
            atomic_write_chunks(fifo, [data[:1000], data[1000:]])
            break
        except OSError as exc:
            assert exc.errno == errno.ENXIO
            threading.Event().wait(0.01)
    reader.join(5)
    assert got == [data] and stat.S_ISFIFO(fifo.lstat().st_mode) and _no_temps(tmp_path)


def test_a_fifo_with_no_reader_is_refused_at_once_instead_of_hanging(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    outcome: list[BaseException | None] = []

    def write() -> None:
        try:
            atomic_write_bytes(fifo, b"x")
            outcome.append(None)
        except OSError as exc:
            outcome.append(exc)

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    writer.join(5)
    assert outcome, "writing to a FIFO nobody reads hangs"
    exc = outcome[0]
    assert isinstance(exc, OSError) and exc.errno == errno.ENXIO and "no reader" in str(exc)
    assert stat.S_ISFIFO(fifo.lstat().st_mode)


@pytest.mark.skipif(not DEV_NULL.exists(), reason="no /dev/null")
def test_dev_null_is_written_through_and_stays_a_character_device(tmp_path: Path) -> None:
    # The same non-regular path first on a FIFO, which is harmless to get wrong.
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(OSError, match="no reader"):
        atomic_write_bytes(fifo, b"x")
    assert stat.S_ISFIFO(fifo.lstat().st_mode)
    atomic_write_bytes(DEV_NULL, b"discarded")
    link = tmp_path / "null"
    link.symlink_to(DEV_NULL)
    atomic_write_bytes(link, b"discarded")
    assert stat.S_ISCHR(DEV_NULL.lstat().st_mode) and link.is_symlink()


def test_the_cli_writes_its_json_through_dev_null_and_refuses_a_loop_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from shieldkit.table import stay_only

    path = stay_only(load_layout("isr"), 2).save(tmp_path / "stay.json")
    assert main(["verify", str(path), "--json", str(DEV_NULL)]) == 1
    assert stat.S_ISCHR(DEV_NULL.lstat().st_mode)
    capsys.readouterr()
    (tmp_path / "a").symlink_to("b")
    (tmp_path / "b").symlink_to("a")
    folder = tmp_path / "folder"
    folder.mkdir()
    for target in (tmp_path / "a", folder):
        assert main(["verify", str(path), "--json", str(target)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("shieldkit: error: ") and err.count("\n") == 1
        assert str(target) in err
    assert (tmp_path / "a").is_symlink() and folder.is_dir()


# -- atomic writes ------------------------------------------------------------------------------


@given(chunks=st.lists(st.binary(max_size=512), max_size=8))
def test_a_chunked_write_holds_the_concatenation_of_its_chunks(chunks: list[bytes]) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "out.bin"
        assert atomic_write_chunks(target, iter(chunks)) == target
        assert target.read_bytes() == b"".join(chunks) and _no_temps(Path(tmp))


def test_a_write_that_fails_midway_leaves_the_old_file_and_no_temp_file(tmp_path: Path) -> None:
    target = tmp_path / "metrics.csv"
    target.write_bytes(b"old rows")

    def chunks() -> Iterator[bytes]:
        yield b"half of the new rows"
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left") as info:
        atomic_write_chunks(target, chunks())
    assert info.value.filename == str(target)
    assert target.read_bytes() == b"old rows" and _no_temps(tmp_path)


def test_text_is_written_as_utf8(tmp_path: Path) -> None:
    path = atomic_write_text(tmp_path / "t.txt", "F_i ≤ 1 — ünïcode")
    assert path.read_bytes() == "F_i ≤ 1 — ünïcode".encode()


def test_a_path_through_a_file_is_refused_naming_it(tmp_path: Path) -> None:
    (tmp_path / "file").write_bytes(b"x")
    target = tmp_path / "file" / "out.json"
    with pytest.raises(OSError) as info:
        atomic_write_bytes(target, b"y")
    assert info.value.errno == errno.ENOTDIR and str(target) in str(info.value)


# -- the writer's lock and stale temp files -----------------------------------------------------


def test_a_second_holder_of_the_lock_is_refused_naming_the_first_ones_pid(tmp_path: Path) -> None:
    lock = tmp_path / LOCK_FILE
    with exclusive_lock(lock):
        assert lock.read_text() == f"{os.getpid()}\n"
        with pytest.raises(ShieldkitError, match=f"PID {os.getpid()}") as info:
            with exclusive_lock(lock):
                raise AssertionError("a second holder got the lock")
        assert "\n" not in str(info.value) and str(tmp_path) in str(info.value)
    with exclusive_lock(lock):  # released at the end of the block
        pass


def test_a_writer_waiting_for_the_lock_gets_it_when_the_holder_lets_go(tmp_path: Path) -> None:
    lock = tmp_path / LOCK_FILE
    got = threading.Event()

    def second() -> None:
        with exclusive_lock(lock, wait=True):
            got.set()

    with exclusive_lock(lock):
        waiter = threading.Thread(target=second)
        waiter.start()
        assert not got.wait(0.3)
    waiter.join(10)
    assert got.is_set()


def test_stale_temps_of_dead_writers_go_and_everything_else_stays(tmp_path: Path) -> None:
    import subprocess
    import sys

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    gone = [
        tmp_path / f".metrics.csv.{dead.pid}.abcd_123.tmp",
        tmp_path / ".config.json.k3j4h5g6.tmp",
    ]
    kept = [
        tmp_path / f".metrics.csv.{os.getpid()}.zzzz9999.tmp",  # a live writer's
        tmp_path / "metrics.csv",
        tmp_path / ".hidden.tmp",  # not a temp name of atomic_write_bytes
    ]
    for path in (*gone, *kept):
        path.write_bytes(b"x")
    (tmp_path / f".folder.{dead.pid}.abcd_123.tmp").mkdir()  # a directory is never removed
    assert sorted(remove_stale_temps(tmp_path)) == sorted(gone)
    assert all(p.exists() for p in kept) and not any(p.exists() for p in gone)
    assert (tmp_path / f".folder.{dead.pid}.abcd_123.tmp").is_dir()
    assert remove_stale_temps(tmp_path / "missing") == []


def test_the_run_directory_lock_creates_the_directory_and_clears_dead_temps(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "a"
    with run_dir_lock(run) as directory:
        assert directory == run and (run / LOCK_FILE).exists()
        stale = run / ".checkpoint.pt.k3j4h5g6.tmp"
        stale.write_bytes(b"x")
    with run_dir_lock(run):
        assert not stale.exists()
    (tmp_path / "file").write_bytes(b"x")
    with pytest.raises(OSError) as info, run_dir_lock(tmp_path / "file"):
        pass
    assert str(tmp_path / "file") in str(info.value)


# -- outputs never inputs -----------------------------------------------------------------------


def test_an_output_may_not_be_an_input_through_any_name(tmp_path: Path) -> None:
    shield = tmp_path / "shield.json"
    shield.write_bytes(b"{}")
    (tmp_path / "link.json").symlink_to(shield)
    os.link(shield, tmp_path / "hard.json")
    for out in (shield, tmp_path / "link.json", tmp_path / "hard.json"):
        with pytest.raises(ShieldkitError, match=r"--json .* is the shield .*: write it elsewhere"):
            check_outputs([("--json", out)], inputs=[("the shield", shield)])
    check_outputs([("--json", tmp_path / "other.json")], inputs=[("the shield", shield)])


def test_two_outputs_may_not_be_one_file(tmp_path: Path) -> None:
    (tmp_path / "b.json").symlink_to(tmp_path / "a.json")
    with pytest.raises(ShieldkitError, match="--json and --report are the same file"):
        check_outputs([("--json", tmp_path / "a.json"), ("--report", tmp_path / "b.json")])


def test_an_output_may_not_be_a_run_file_of_an_input_directory_even_before_it_exists(
    tmp_path: Path,
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(ShieldkitError, match=r"is config\.json of the run"):
        check_outputs([("--json", run / "config.json")], input_dirs=[("the run", run)])
    with pytest.raises(ShieldkitError, match="is the run"):
        check_outputs([("--out", run)], input_dirs=[("the run", run)])
    (run / "chunk-0003.npz").write_bytes(b"x")
    os.link(run / "chunk-0003.npz", tmp_path / "elsewhere.npz")
    with pytest.raises(ShieldkitError, match="under another name"):
        check_outputs([("--json", tmp_path / "elsewhere.npz")], input_dirs=[("the run", run)])
    # A file the command rewrites by design, a file of no run-file name, and no path at all.
    certificate = run / "certificate.json"
    check_outputs(
        [("--certificate-out", certificate), ("--json", run / "verification.json"), ("--x", None), ("--y", "")],
        input_dirs=[("the run", run)],
        may_replace=[certificate],
    )  # fmt: skip
