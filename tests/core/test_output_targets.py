"""Every writer writes *into* the path it is given and never replaces what the path is: a
regular file is replaced atomically, a symlink keeps pointing where it did, a device or FIFO is
written through, a directory or a symlink loop is refused (exit 2, one line, from the CLI)."""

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
from shieldkit.fileio import atomic_write_bytes, atomic_write_chunks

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
