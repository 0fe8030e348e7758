"""`tandem.comms.files`: bounded reads of regular files only, atomic writes, nesting depth.

Real files, FIFOs, devices, sockets and (as root) a small full tmpfs; no mocks.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket

import pytest

from tandem.comms.errors import CommsError
from tandem.comms.files import (
    MAX_DEPTH,
    FileReadError,
    json5_depth,
    nesting_depth,
    read_file,
    read_text,
    write_atomic,
)
from tests.test_run_environment import small_tmpfs


@pytest.mark.timeout(20)
def test_only_regular_files_are_read_and_nothing_blocks(tmp_path):
    """A FIFO with no writer (a plain open would block for ever), a device that never ends,
    a folder, a socket: refused from fstat, before a byte is read."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    sock_path = tmp_path / "sock"
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(sock_path))
        for path, why in ((fifo, "not a regular file (a FIFO)"),
                          ("/dev/zero", "not a regular file (a character device)"),
                          (tmp_path, "is a folder, not a file"),
                          (sock_path, "not a regular file (a socket)")):  # fmt: skip
            with pytest.raises(FileReadError) as info:
                read_file(path, "the thing")
            assert str(info.value) == f"the thing {path}: {why}"
            assert isinstance(info.value, CommsError)  # one line, exit status 2
    with pytest.raises(FileReadError, match="cannot read it: No such file or directory"):
        read_file(tmp_path / "missing")
    with pytest.raises(FileReadError, match="cannot read it: a NUL in its path"):
        read_file("a\0b")  # (a path from a file's value; ValueError from os.open)


def test_a_file_is_read_up_to_its_limit(tmp_path):
    path = tmp_path / "f"
    path.write_bytes(b"x" * 1024)
    assert read_file(path, limit=1024) == b"x" * 1024
    with pytest.raises(FileReadError) as info:
        read_file(path, "key", limit=1023)
    assert str(info.value) == f"key {path}: too large: 1024 bytes, at most 1023 bytes"
    path.write_bytes(b"x" * (2 * 1024 * 1024 + 1))
    with pytest.raises(FileReadError, match=r"too large: 2097153 bytes, at most 1 MiB$"):
        read_file(path)


def test_text_that_is_not_utf8_names_the_byte(tmp_path):
    path = tmp_path / "latin.toml"
    path.write_bytes(b'name = "\xe9"\n')
    with pytest.raises(FileReadError) as info:
        read_text(path)
    assert str(info.value) == (f"{path}: cannot read it: not UTF-8 text (invalid "
                               "continuation byte at byte 8)")  # fmt: skip
    path.write_text("name = 'é'\n", encoding="utf-8")
    assert read_text(path) == "name = 'é'\n"


def test_nesting_depth_counts_levels_without_recursion():
    assert nesting_depth(1) == 0
    assert nesting_depth({"radio": {"outages": [[0.0, 1.0]]}}) == 4
    deep: list = []
    for _ in range(100_000):  # far past the recursion limit
        deep = [deep]
    assert nesting_depth(deep) > MAX_DEPTH
    text = "{ a: \"[[{\", b: [1, { c: 2 }], // [[[\n /* {{{ */ d: 'x]\\'[' }"
    assert json5_depth(text) == 3
    assert json5_depth("[" * 100_000 + "]" * 100_000) == 100_000


def test_write_atomic_writes_whole_files_as_open_would(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text("old\n")
    old_umask = os.umask(0o022)
    try:
        write_atomic(path, '{"new": true}\n')
    finally:
        os.umask(old_umask)
    assert path.read_text() == '{"new": true}\n'
    assert oct(path.stat().st_mode & 0o777) == oct(0o644)  # not mkstemp's 0600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # no temp file
    with pytest.raises(OSError) as info:
        write_atomic(tmp_path / "no" / "summary.json", "x")
    assert info.value.errno == errno.ENOENT
    assert info.value.filename == str(tmp_path / "no" / "summary.json")


def _fill(folder) -> None:
    """Write into folder/filler until the file system is full."""
    with open(folder / "filler", "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            f.write(b"\0" * 4096)


def test_write_atomic_on_a_full_disk_keeps_the_previous_file(tmp_path):
    with small_tmpfs(tmp_path / "disk") as disk:
        path = disk / "summary.json"
        path.write_text('{"old": true}\n')
        _fill(disk)
        with pytest.raises(OSError) as info:
            write_atomic(path, "x" * 200_000)
        assert info.value.errno == errno.ENOSPC
        assert info.value.filename == str(path)  # the target, not the temporary file
        assert path.read_text() == '{"old": true}\n'  # nothing half written
        assert sorted(p.name for p in disk.iterdir()) == ["filler", "summary.json"]
