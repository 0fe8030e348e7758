"""Reading the files a user names, and writing the ones a run leaves, safely.

Every file the command line reads (a scenario, a gains file, a signing key, a Zenoh auth
or configuration file, a matrix) goes through `read_file`: it is opened without blocking
(O_NONBLOCK, so a FIFO cannot hang the open), then read only if `fstat` says it is a
regular file (a FIFO, a device such as /dev/zero, a socket or a folder is refused before
a byte is read) and only up to its kind's size limit (a file larger, or one that grows
past the limit while read, is refused). A refusal is a `FileReadError` (a `CommsError`:
one line naming the file and why, exit status 2).

The limits (bytes), far above any real file of each kind and far below what would hurt:

- `TEXT_LIMIT`, 1 MiB: TOML scenarios, JSON gains and matrices, Zenoh JSON5
  configurations and user:password dictionaries (the built-in scenarios are ~2 KB);
- `KEY_LIMIT`, 64 KiB: a signing passphrase file (a passphrase is a line);
- `ARRAY_LIMIT`, 16 MiB: a .npy matrix;
- `SOURCE_LIMIT`, 16 MiB: a controller's .py file (checked, Python imports it);
- `SUMMARY_LIMIT`, 16 MiB: a run's summary.json, read back by `tandem run`.

Parsed data is bounded in depth too (`MAX_DEPTH` levels of tables, arrays or objects,
`nesting_depth`; `json5_depth` for a Zenoh configuration before Zenoh parses it, since its
parser overflows its stack, a crash, on some 100,000 levels): a real file nests a few
levels, and past a thousand Python's parsers raise RecursionError.

`write_atomic` writes a file whole or not at all: a temporary file in the same folder,
flushed to the disk (fsync), then renamed over the target (os.replace), so a reader never
sees a half-written file and a full disk leaves the previous file (or none), never an
empty or truncated one. Its OSError names the target.
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
import tempfile
from pathlib import Path

from tandem.comms.errors import CommsError

__all__ = [
    "ARRAY_LIMIT",
    "KEY_LIMIT",
    "MAX_DEPTH",
    "SOURCE_LIMIT",
    "SUMMARY_LIMIT",
    "TEXT_LIMIT",
    "FileReadError",
    "check_regular_file",
    "json5_depth",
    "nesting_depth",
    "read_file",
    "read_text",
    "write_atomic",
]

KiB, MiB = 1024, 1024 * 1024
TEXT_LIMIT = 1 * MiB
KEY_LIMIT = 64 * KiB
ARRAY_LIMIT = 16 * MiB
SUMMARY_LIMIT = 16 * MiB
SOURCE_LIMIT = 16 * MiB
# the most levels of nested tables/arrays/objects a file's data may have (the root counts
# one: a scenario's [radio] outages = [[0, 1]] is 4 deep; a Zenoh access-control rule ~5)
MAX_DEPTH = 32


class FileReadError(CommsError):
    """A file that cannot or must not be read: one line naming it and why."""


def _kind(mode: int) -> str:
    """What a file that is not a regular file is, as a user would say it."""
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):  # fmt: skip
        if test(mode):
            return name
    return "of an unknown kind"


def _size(n: int) -> str:
    if n >= MiB and n % MiB == 0:
        return f"{n // MiB} MiB"
    if n >= KiB and n % KiB == 0:
        return f"{n // KiB} KiB"
    return f"{n} bytes"


def _refuse(what: str, path, reason: str) -> FileReadError:
    prefix = f"{what} " if what else ""
    return FileReadError(f"{prefix}{path}: {reason}")


def _not_regular(mode: int) -> str:
    kind = _kind(mode)
    return "is a folder, not a file" if kind == "a folder" else f"not a regular file ({kind})"


def check_regular_file(path: str | Path, what: str = "", limit: int = TEXT_LIMIT) -> None:
    """FileReadError (one line) unless path is a regular file (links followed) of at most
    limit bytes: for a file another program reads (a certificate Zenoh opens, a module
    Python imports), checked without reading it."""
    try:
        st = os.stat(path)
    except ValueError:  # a path holding a NUL
        raise _refuse(what, repr(str(path)), "cannot read it: a NUL in its path") from None
    except OSError as exc:
        raise _refuse(what, path, f"cannot read it: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise _refuse(what, path, _not_regular(st.st_mode))
    if st.st_size > limit:
        raise _refuse(what, path, f"too large: {st.st_size} bytes, at most {_size(limit)}")


def read_file(path: str | Path, what: str = "", limit: int = TEXT_LIMIT) -> bytes:
    """The bytes of a regular file of at most limit bytes.

    what: how the message names the file ("signing key file", "--gains"): the message is
    "WHAT PATH: REASON". FileReadError if it cannot be opened, is not a regular file, or
    holds more than limit bytes (checked before reading, and while reading: a file that
    grows is read no further than limit + 1 bytes).
    """
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except ValueError:  # a path holding a NUL (from a file's value: never a command line)
        raise _refuse(what, repr(str(path)), "cannot read it: a NUL in its path") from None
    except OSError as exc:
        mode = stat.S_IFREG
        with contextlib.suppress(OSError):  # a socket cannot be opened: say what it is
            mode = os.stat(path).st_mode
        if not stat.S_ISREG(mode):
            raise _refuse(what, path, _not_regular(mode)) from None
        raise _refuse(what, path, f"cannot read it: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise _refuse(what, path, _not_regular(st.st_mode))
        if st.st_size > limit:
            raise _refuse(what, path, f"too large: {st.st_size} bytes, at most {_size(limit)}")
        chunks, got = [], 0
        while got <= limit:
            chunk = os.read(fd, min(limit + 1 - got, MiB))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
        if got > limit:
            raise _refuse(what, path, f"too large: it grew past {_size(limit)} while read")
        return b"".join(chunks)
    except OSError as exc:
        if isinstance(exc, FileReadError):
            raise
        raise _refuse(what, path, f"cannot read it: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def read_text(path: str | Path, what: str = "", limit: int = TEXT_LIMIT) -> str:
    """`read_file` decoded as UTF-8 (FileReadError, naming the byte, if it is not)."""
    data = read_file(path, what, limit)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _refuse(what, path, f"cannot read it: not UTF-8 text ({exc.reason} at byte "
                                  f"{exc.start})") from None  # fmt: skip


def nesting_depth(value) -> int:
    """Levels of nested dicts/lists/tuples in value (0 for a scalar), without recursion."""
    deepest = 0
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, dict):
            v = v.values()
        elif not isinstance(v, list | tuple):
            continue
        deepest = max(deepest, depth)
        if depth > MAX_DEPTH:  # deep enough to refuse: stop looking
            break
        stack.extend((child, depth + 1) for child in v)
    return deepest


_JSON5_TOKENS = re.compile(
    r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'|//[^\n]*|/\*.*?\*/|[\[\]{}]', re.DOTALL
)


def json5_depth(text: str) -> int:
    """The deepest nesting of [ ] and { } in JSON5 text (strings and comments skipped)."""
    depth = deepest = 0
    for m in _JSON5_TOKENS.finditer(text):
        c = m[0]
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
    return deepest


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write data (text as UTF-8) to path whole or not at all (see the module doc).

    OSError, its filename the target path, if it cannot be (the temporary file removed):
    a full disk (ENOSPC) leaves the previous file as it was, or none.
    """
    path = Path(path)
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    try:
        try:
            view = memoryview(raw)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())  # as open() would have made it, not mkstemp's 0600
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    with contextlib.suppress(OSError):  # the rename itself on the disk (best effort)
        dir_fd = os.open(path.parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path


def _umask() -> int:
    """The process's umask, read without changing it (Linux: /proc), else set and reset."""
    with contextlib.suppress(OSError, ValueError), open("/proc/self/status") as f:
        for line in f:
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
