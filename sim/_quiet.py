"""Silence what a C library prints (pybullet's banners: its build time on import, "argv[0]=" on connect)."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

_LIBC = ctypes.CDLL(None)


@contextlib.contextmanager
def quiet_c_output() -> Iterator[None]:
    """Point file descriptors 1 and 2 at /dev/null for the duration.

    Python's own streams are flushed first and exceptions still propagate (they are printed after, if at all).
    """
    streams = []
    for stream in (sys.stdout, sys.stderr):
        try:
            streams.append(stream.fileno())
            stream.flush()
        except (AttributeError, OSError, ValueError):  # no real descriptor (e.g. captured by pytest)
            continue
    saved = [os.dup(fd) for fd in streams]
    try:
        with open(os.devnull, "wb") as devnull:
            for fd in streams:
                os.dup2(devnull.fileno(), fd)
        yield
    finally:
        _LIBC.fflush(None)  # C stdio may still hold what was printed: let it go to /dev/null
        for fd, copy in zip(streams, saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)
