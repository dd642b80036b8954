"""Ray's processes of a local study end with its driver, even when the driver is killed (SIGKILL, the OOM killer).

Ray ties its GCS and raylet to the driver (they die with it), and its workers to the raylet; but its two agents
(``ray::DashboardAgent``, ``ray::RuntimeEnvAgent``), seeing the raylet die without a SIGTERM, report it to the
driver through the GCS with a fixed 60 s timeout (``ray._private.utils.publish_error_to_driver``) and linger that
long, about 80 MB each. ``RayWatchdog`` is a small process in a session of its own (a terminal's Ctrl-C and a kill
of the driver's process group miss it) that the driver tells, through a pipe, which processes Ray started for it;
when the pipe closes (the driver ended, however) it kills those still alive (each checked by its start time, so a
reused pid is never hit) and exits. A driver that leaves Ray cleanly has already stopped them all.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys

import psutil

_WATCH = r"""
import signal, sys
import psutil
signal.signal(signal.SIGINT, signal.SIG_IGN)
watched = []
for line in sys.stdin:
    pid, started = line.split()
    watched.append((int(pid), float(started)))
for pid, started in watched:
    try:
        process = psutil.Process(pid)
        if abs(process.create_time() - started) < 1e-3:
            process.kill()
    except (psutil.Error, OSError):
        pass
"""


class RayWatchdog:
    """Made just before Ray starts; ``watch()`` after it has started (and now and then after: its workers come
    later) sends the processes that appeared since; ``close()`` at the end."""

    def __init__(self) -> None:
        # Made just before Ray starts: the processes this one has now are not Ray's, and are never sent.
        self._sent: set[tuple[int, float]] = set(_descendants())
        self._process: subprocess.Popen[str] | None = None
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-c", _WATCH],
                stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                text=True,
                start_new_session=True,
                close_fds=True,
            )
        except OSError:  # no watchdog: the agents linger their 60 s after a SIGKILL, as without one
            self._process = None

    def watch(self) -> None:
        """Send the processes of this one's tree that appeared since the watchdog was made (Ray's) and are not
        sent yet."""
        if self._process is None or self._process.stdin is None:
            return
        lines = []
        try:
            for key in _descendants():
                if key not in self._sent and key[0] != self._process.pid:
                    self._sent.add(key)
                    lines.append(f"{key[0]} {key[1]!r}\n")
            if lines:
                self._process.stdin.write("".join(lines))
                self._process.stdin.flush()
        except (psutil.Error, OSError, ValueError):
            pass

    def close(self) -> None:
        """Close the pipe (the watchdog kills what is left of Ray's processes and exits) and reap it."""
        if self._process is None:
            return
        with contextlib.suppress(OSError):
            if self._process.stdin is not None:
                self._process.stdin.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._process.wait(timeout=5)
        self._process = None


def _descendants() -> list[tuple[int, float]]:
    """(pid, start time) of this process's descendants."""
    found = []
    try:
        children = psutil.Process(os.getpid()).children(recursive=True)
    except psutil.Error:
        return []
    for child in children:
        with contextlib.suppress(psutil.Error):
            found.append((child.pid, child.create_time()))
    return found
