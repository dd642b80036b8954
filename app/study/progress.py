"""A study's progress on stderr, in the form that suits where stderr goes.

A terminal gets a tqdm bar (redrawn in place with ``\\r``); a log file or a pipe gets one line per tenth of the
runs (``runs: 30% (300/1000), 2 failed, 41 s``), never ``\\r`` updates; ``--quiet`` gets nothing. tqdm writes
the bar; the lines are written here because tqdm has no mode of whole lines at fixed steps.
"""

from __future__ import annotations

import sys
import time
from typing import IO

from tqdm import tqdm

STEPS = 10
"""Lines written over a study when stderr is not a terminal (one per 10%)."""


class Progress:
    """``update(n, failed=...)`` as runs finish; ``write(line)`` for a message; ``close()`` at the end."""

    def __init__(self, total: int, *, enabled: bool = True, stream: IO[str] | None = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.total, self.done, self.failed = total, 0, 0
        self.enabled = enabled
        self._start = time.perf_counter()
        self._next_step = 1
        self._bar = None
        if enabled and _is_terminal(self.stream):
            self._bar = tqdm(total=total, unit="run", file=self.stream, dynamic_ncols=True)

    def update(self, n: int, *, failed: int = 0) -> None:
        self.done += n
        self.failed = failed
        if self._bar is not None:
            self._bar.update(n)
            self._bar.set_postfix_str(f"failed {failed}" if failed else "", refresh=False)
            return
        if not self.enabled or not self.total:
            return
        step = self.done * STEPS // self.total
        if step >= self._next_step:
            self._next_step = step + 1
            failures = f", {self.failed} failed" if self.failed else ""
            elapsed = time.perf_counter() - self._start
            print(
                f"runs: {self.done / self.total:.0%} ({self.done}/{self.total}){failures}, {elapsed:.0f} s",
                file=self.stream,
                flush=True,
            )

    def write(self, line: str) -> None:
        """A message on its own line (above the bar on a terminal); shown even with ``--quiet``."""
        if self._bar is not None:
            self._bar.write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
