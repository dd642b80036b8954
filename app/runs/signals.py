"""Signals in every phase of a run: start-up, the trials, the hindsight attribution, writing, serving.

- Start-up (``install_startup_handlers``, first thing in ``main``): SIGINT raises ``KeyboardInterrupt`` and
  SIGTERM ``StopNow``; either unwinds cleanly (children stopped, temporary files removed) and the command exits
  128 + the signal's number (130, 143) with one line and no traceback. A signal that lands while a module is
  being imported is held until the import is done: an exception raised inside an extension's initialisation
  (torch's C++ calls back into Python) aborts the interpreter (``terminate called after throwing an instance of
  'pybind11::error_already_set'``) or leaves it to die of the signal instead of exiting 130.
- The trials (``StopOnSignal``): the first SIGINT / SIGTERM asks the run to stop at the end of the current trial,
  which is then recorded and written whole.
- The hindsight attribution (``StopOnSignal.skippable``): a signal during it (even a second one) skips it; the
  table is written whole with its hindsight column empty and the run says so.
- Closing and writing the outputs: a signal is noted and the outputs are completed first.
- Any phase: the same signal a second time raises ``StopNow`` at once (nothing new is written; old files stay).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from types import FrameType


class StopNow(KeyboardInterrupt):
    """Stop at once (a second signal, or SIGTERM outside the trials): unwinds, writes nothing new."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Skipped(Exception):
    """A signal arrived during a phase that may be skipped (``StopOnSignal.skippable``)."""


_LEFT_RUNNING: list[threading.Thread] = []


def leave_running(thread: threading.Thread) -> None:
    """``thread`` is still inside native code (a DuckDB query or load) that a signal could not stop in time: the
    command then exits without finalizing the interpreter under it (``exit_now_if_left_running``), whose C++
    destructors would abort the process (exit -6 instead of 128 + the signal's number)."""
    _LEFT_RUNNING.append(thread)


def exit_now_if_left_running(code: int) -> None:
    """End the process with ``code`` at once (streams flushed, no interpreter finalization) when a thread left
    running (``leave_running``) still runs; otherwise return."""
    if any(thread.is_alive() for thread in _LEFT_RUNNING):
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)


_IMPORT_MACHINERY = frozenset({"<frozen importlib._bootstrap>", "<frozen importlib._bootstrap_external>"})

REDELIVER_POLL_SECS = 0.01
"""How often a held start-up signal checks whether the main thread has left its imports."""


def _importing(frame: FrameType | None) -> bool:
    """Whether ``frame`` runs inside an import (some frame below it is Python's import machinery)."""
    while frame is not None:
        if frame.f_code.co_filename in _IMPORT_MACHINERY:
            return True
        frame = frame.f_back
    return False


_held: set[int] = set()
_held_lock = threading.Lock()
_holding = 0  # depth of ``hold_signals`` blocks


def _must_hold(frame: FrameType | None) -> bool:
    return _holding > 0 or _importing(frame)


@contextlib.contextmanager
def hold_signals() -> Iterator[None]:
    """Inside, a start-up signal is held (raised once the block is left): for steps that must not be cut between
    making something and naming it, such as creating a temporary file (main thread)."""
    global _holding
    _holding += 1
    try:
        yield
    finally:
        _holding -= 1


def _redeliver(signum: int) -> None:
    """Send ``signum`` again once the main thread may raise (out of its imports and ``hold_signals`` blocks)."""
    main = threading.main_thread().ident
    while _must_hold(sys._current_frames().get(main)):
        time.sleep(REDELIVER_POLL_SECS)
    with _held_lock:
        _held.discard(signum)
    os.kill(os.getpid(), signum)


def _startup_handler(signum: int, frame: FrameType | None) -> None:
    if _must_hold(frame):  # never raise inside an import: hold the signal until it is done
        with _held_lock:
            if signum in _held:
                return
            _held.add(signum)
        threading.Thread(target=_redeliver, args=(signum,), name="rlbmi-held-signal", daemon=True).start()
        return
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise StopNow(signum)


def install_startup_handlers() -> None:
    """SIGINT raises ``KeyboardInterrupt`` and SIGTERM ``StopNow`` (instead of killing the process mid-way), each
    held while an import runs (main thread only)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _startup_handler)
        signal.signal(signal.SIGTERM, _startup_handler)


class StopOnSignal:
    """SIGINT / SIGTERM ask the run to stop at the end of the current trial instead of killing it mid-write.

    A second signal while stopping raises ``StopNow`` (a hard stop that still unwinds: nothing half-written stays).
    """

    def __init__(self, *, quiet: bool = False, on_signal: Callable[[], None] | None = None) -> None:
        self.signum: int | None = None
        self._quiet = quiet
        self._on_signal = on_signal
        self._skippable = False
        self.stopping_message = "stopping at the end of this trial (again to stop at once)"
        """What the first signal says it does (the driver changes it once the trials are over)."""
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self._skippable:  # the first signal within the phase skips it, even after a stop was asked for
            self._skippable = False
            self.signum = self.signum or signum
            raise Skipped(signal.Signals(signum).name)
        if self.signum is not None:
            raise StopNow(signum)
        self.signum = signum
        if self._on_signal is not None:
            self._on_signal()
        if not self._quiet:
            name = signal.Signals(signum).name
            print(f"\n{name}: {self.stopping_message}", file=sys.stderr)

    @contextlib.contextmanager
    def skippable(self) -> Iterator[None]:
        """Inside, the first signal raises ``Skipped`` (the phase is given up, the run goes on to write)."""
        self._skippable = True
        try:
            yield
        finally:
            self._skippable = False

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
