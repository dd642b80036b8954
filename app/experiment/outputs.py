"""Output files written whole or not at all, and the checks that keep a run from overwriting what it reads.

Every output file (a run's metrics table and recording, a study's tables, figures and recording, the report's
and the comparison's figures) is written to a temporary file with a unique name in its destination's folder
(``atomic_text``, ``atomic_file``, or ``atomic_path`` for a library that writes to a path) and renamed over the
destination only once it is complete (``os.replace``, atomic on one file system). Until then the old file, if
any, is untouched: a crash, a kill, a full disk or a ``rename`` that never happens leaves it as it was. Two
runs writing the same path each write their own temporary file, so each result is whole and the last to finish
is the one that stays.

``check_outputs`` refuses, before any work, an output that resolves (links followed) to an input or to another
output, that exists but is not a regular file (a folder, a device, a FIFO), that has more than one hard link (the
rename would split it from its other names), whose name is too long for its file system, or whose folder is
missing or takes no new file; a folder output (``--out``) must be a folder, or be makeable in one that exists.
``viewer_url`` checks the address ``--connect`` streams to.
"""

from __future__ import annotations

import contextlib
import os
import signal
import stat
import tempfile
import urllib.parse
from collections.abc import Collection, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

TEMP_SUFFIX = ".partial"
"""Temporary files are named ``.<name>.<random>.partial`` (the name cut to keep within the file system's limit)."""

_TEMP_NAME_BYTES = 100
"""At most this many bytes of the destination's name go into its temporary file's name."""


class OutputError(Exception):
    """An output could not be written (a full disk, an I/O error): one line naming the file; the old file stays."""


class PlanError(ValueError):
    """What a run was asked to write cannot be done (e.g. a Q image grid too large for memory): exit 2."""


def temp_prefix(path: Path) -> str:
    """The prefix of ``path``'s temporary files: hidden, short enough for any name the file system takes."""
    name = os.fsencode(path.name)[:_TEMP_NAME_BYTES].decode("utf-8", errors="ignore")
    return f".{name}."


def resolved(path: Path) -> Path:
    """``path`` with every link followed (the file that would really be written)."""
    return Path(os.path.realpath(path))


def make_temp(path: Path, *, extension: str = "") -> Path:
    """A new, empty, uniquely named temporary file beside ``resolved(path)`` (mode 0644 less the umask).

    ``extension`` goes after ``TEMP_SUFFIX``, for a writer that wants its format's (pynwb warns without ``.nwb``).
    """
    target = resolved(path)
    fd, name = tempfile.mkstemp(prefix=temp_prefix(target), suffix=TEMP_SUFFIX + extension, dir=target.parent)
    try:  # a signal here must not leave the file behind
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(name, 0o666 & ~umask)
    except BaseException:
        discard(Path(name))
        raise
    return Path(name)


def commit(temp: Path, path: Path) -> None:
    """Move the complete ``temp`` over ``resolved(path)`` (its data synced first, then the folder)."""
    target = resolved(path)
    with open(temp, "rb+") as handle:
        os.fsync(handle.fileno())
    os.replace(temp, target)
    with contextlib.suppress(OSError):  # some file systems cannot sync a folder; the rename has happened
        folder = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)


def discard(temp: Path | None) -> None:
    """Remove a temporary file that will not be committed (nothing if it is already gone)."""
    if temp is not None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temp)


class LeftoverGuard:
    """Temporary files that a small helper process removes if this process dies before it keeps or drops them.

    For outputs written in this process as it goes (a multi-epoch replay's recording): a SIGKILL or the OOM killer
    ends the process with no chance to clean up, so the helper does it. It is forked once and waits on a pipe; the
    pipe's end (this process gone) is its signal to remove what is still listed. ``add`` lists a file, ``drop``
    strikes it (it was committed or discarded), ``close`` ends the helper, which then removes nothing.
    """

    def __init__(self) -> None:
        read, self._write = os.pipe()
        self._pid = os.fork()
        if self._pid == 0:  # the helper: nothing but reading the list and, at the pipe's end, removing it
            try:
                os.close(self._write)
                for signum in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C reaches the group: the parent decides
                    signal.signal(signum, signal.SIG_IGN)
                _guard(read)
            finally:
                os._exit(0)
        os.close(read)

    def add(self, path: Path) -> None:
        os.write(self._write, b"+" + os.fsencode(path) + b"\n")

    def drop(self, path: Path) -> None:
        os.write(self._write, b"-" + os.fsencode(path) + b"\n")

    def close(self) -> None:
        os.write(self._write, b"=\n")  # a clean end: remove nothing
        os.close(self._write)
        os.waitpid(self._pid, 0)


def _guard(read: int) -> None:
    listed: set[bytes] = set()
    pending = b""
    while chunk := os.read(read, 65536):
        *lines, pending = (pending + chunk).split(b"\n")
        for line in lines:
            if line == b"=":
                return
            (listed.add if line[:1] == b"+" else listed.discard)(line[1:])
    for path in listed:  # the parent died with these still temporary
        with contextlib.suppress(OSError):
            os.unlink(path)


@contextlib.contextmanager
def atomic_path(path: Path, *, what: str) -> Iterator[Path]:
    """A temporary file's path beside ``path``, for a library that writes to a path (matplotlib's ``savefig``,
    ``pyarrow.parquet.write_table``, pynwb's ``NWBHDF5IO``, Rerun's ``save``); the file replaces ``path`` only if
    the ``with`` block completes, else the old file is kept.

    An ``OSError`` while writing becomes ``OutputError`` naming ``what`` and ``path`` (the temporary file is
    removed); any other exception is re-raised after removing it.
    """
    temp: Path | None = None
    try:
        temp = make_temp(path)
        yield temp
        commit(temp, path)
        temp = None
    except OSError as error:
        raise OutputError(f"could not write {what} {path}: {error.strerror or error}") from None
    finally:
        discard(temp)


@contextlib.contextmanager
def atomic_file(path: Path, *, what: str, mode: str = "wb") -> Iterator[IO[Any]]:
    """A file opened in ``mode`` (binary unless told) that replaces ``path`` only if the ``with`` block completes
    (``atomic_path``); text modes write UTF-8 with the lines' ends as given."""
    text = "b" not in mode
    with (
        atomic_path(path, what=what) as temp,
        open(temp, mode, newline="" if text else None, encoding="utf-8" if text else None) as handle,
    ):
        yield handle


@contextlib.contextmanager
def atomic_text(path: Path, *, what: str) -> Iterator[IO[str]]:
    """A text file (UTF-8, lines' ends as written) that replaces ``path`` only if the ``with`` block completes
    (``atomic_path``); else the old file is kept."""
    with atomic_file(path, what=what, mode="w") as handle:
        yield handle


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        info = os.stat(path)
    except OSError:
        return None
    return info.st_dev, info.st_ino


def check_outputs(outputs: Mapping[str, Path], *, inputs: Sequence[Path] = (), folders: Collection[str] = ()) -> None:
    """Raise ``ValueError`` (one line) when an output would overwrite an input or another output, is not of its
    kind (a file: no folder, device, FIFO or socket, one hard link; a ``folders`` flag: a folder), has a name too
    long for its file system, or lies in a folder that is missing or refuses new files. ``outputs`` maps a flag
    (``--metrics``) to a path; ``folders`` names the flags whose outputs are folders (``--out``)."""
    seen: dict[Path, str] = {}
    input_ids = {i for i in (_identity(p) for p in inputs) if i is not None}
    input_paths = {resolved(p) for p in inputs}
    for flag, path in outputs.items():
        target = resolved(path)
        if target in input_paths or (_identity(target) is not None and _identity(target) in input_ids):
            raise ValueError(f"{flag} {path} is the input file: choose another output path")
        if target in seen:
            raise ValueError(f"{flag} {path} is also the {seen[target]} output: give each output its own path")
        seen[target] = flag
        if len(os.fsencode(target.name)) > _name_max(target.parent):
            raise ValueError(f"{flag} {path}: the file name is longer than its file system allows")
        if flag in folders:
            _check_folder(flag, path, target)
        else:
            _check_file(flag, path, target)


def _check_file(flag: str, path: Path, target: Path) -> None:
    try:
        info = os.stat(target)
    except FileNotFoundError:
        _check_writable(flag, target.parent)
        return
    except OSError as error:
        raise ValueError(f"{flag} {path} cannot be read ({error.strerror})") from None
    if stat.S_ISDIR(info.st_mode):
        raise ValueError(f"{flag} {path} is a folder, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"{flag} {path} is not a regular file (a device, FIFO or socket): it is not replaced")
    if info.st_nlink > 1:
        raise ValueError(f"{flag} {path} has {info.st_nlink} hard links: writing it would split them; remove it first")
    _check_writable(flag, target.parent)


def _check_folder(flag: str, path: Path, target: Path) -> None:
    try:
        info = os.stat(target)
    except FileNotFoundError:
        _check_writable(flag, target.parent)  # the folder itself is made; its parent must exist
        return
    except OSError as error:
        raise ValueError(f"{flag} {path} cannot be read ({error.strerror})") from None
    if not stat.S_ISDIR(info.st_mode):
        kind = "a file" if stat.S_ISREG(info.st_mode) else "a device, FIFO or socket"
        raise ValueError(f"{flag} {path} is {kind}, not a folder")
    _check_writable(flag, target, own=True)


def _check_writable(flag: str, folder: Path, *, own: bool = False) -> None:
    """``folder`` exists and takes a new file (tried: root passes ``os.access`` everywhere, and a read-only
    file system refuses new files whatever the modes say)."""
    where = f"{flag} {folder}" if own else f"{flag} folder {folder}"
    if not folder.is_dir():
        raise ValueError(f"{where} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{where} is not writable")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        raise ValueError(f"{where} is not writable ({error.strerror})") from None


def _name_max(folder: Path) -> int:
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"
"""Where ``--connect`` without a URL streams: the address a ``rerun`` viewer listens on by default."""


def viewer_url(url: str) -> str:
    """The URL of ``--connect`` checked: ``rerun+http(s)://HOST:PORT/proxy``; "" is the default viewer's.

    Raises ``ValueError`` (one line) for anything else.
    """
    if url == "":
        return DEFAULT_VIEWER_URL
    try:
        parts = urllib.parse.urlsplit(url)
        port = parts.port
    except ValueError as error:
        raise ValueError(f"--connect {url!r} is not a viewer URL ({error})") from None
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise ValueError(f"--connect {url!r} is not a viewer URL: expected rerun+http://HOST:PORT/proxy")
    if port is None:
        raise ValueError(f"--connect {url!r} has no port: expected rerun+http://HOST:PORT/proxy")
    return url
