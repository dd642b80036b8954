"""Where a recording goes (file, native viewer, web viewer, a viewer to connect to) and the recorder process.

The recorder runs in a forked child process fed one message per trial, off the loop's core. Every child this
module starts ends with the run: the recorder and the ``--serve`` web server are asked to die with their parent
(``PR_SET_PDEATHSIG`` on Linux, and the recorder also watches its pipe), and the driver closes them on every way
out (normal end, error, SIGINT, SIGTERM). Only the native viewer window a run opens for its user stays open.
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime
import multiprocessing
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb

from app.analysis.projection import AnalysisFrame
from app.experiment.outputs import OutputError, viewer_url
from app.experiment.records import AttributionSnapshot, TrialRecord
from app.viz.display import recording_disabled_by_env
from app.viz.paths import APP_ID
from app.viz.recording import SessionRecorder

# ------------------------------------------------------------------ sinks
CONNECT_WAIT_SECS = 10.0
"""``--connect`` waits this long for a viewer to answer at its address before the run gives up (exit 1)."""


class ViewerError(OutputError):
    """No viewer to stream to, or the web server could not start: one line, the run does not start."""


_PR_SET_PDEATHSIG = 1


def die_with_parent(signum: int = signal.SIGTERM) -> None:
    """Ask the kernel to send ``signum`` to this process when its parent dies (Linux; elsewhere nothing).

    Called in a child right after it starts (``preexec_fn`` of a ``subprocess``, or first thing in a fork).
    """
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0)


def wait_for_viewer(url: str, *, wait_secs: float = CONNECT_WAIT_SECS) -> None:
    """Return once something accepts connections at ``url``'s address; ``ViewerError`` after ``wait_secs``."""
    parts = urllib.parse.urlsplit(url)
    deadline = time.monotonic() + wait_secs
    while True:
        try:
            with socket.create_connection((parts.hostname, parts.port), timeout=1.0):
                return
        except OSError:
            if time.monotonic() >= deadline:
                raise ViewerError(
                    f"no viewer answers at {url} (waited {wait_secs:g} s): start one with `rerun`, "
                    "or use --save / --serve"
                ) from None
            time.sleep(0.2)


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def rerun_binary() -> str:
    """The ``rerun`` viewer binary that ships in the rerun-sdk wheel (the one of this interpreter, PATH or not).

    The binary itself, not the ``rerun`` wrapper script: a process started from it ends when its own pid is
    signalled (the wrapper's child would outlive the wrapper).
    """
    import rerun_cli  # the wheel's package holding the binary; tiny, imported only when a viewer is started

    binary = Path(rerun_cli.__file__).parent / "rerun"
    if not binary.exists():
        raise RuntimeError(f"the rerun viewer binary is missing from the rerun-sdk install ({binary})")
    return str(binary)


@dataclass
class Stream:
    """Where a recording goes: its sinks (made in the recorder process) and a ``--serve`` server to keep alive."""

    recording_id: str
    sinks: list[tuple[str, str]]
    """("file", path) and ("grpc", url) sinks; empty: nothing is recorded."""
    blueprint: rrb.Blueprint | None = None
    spawn_viewer: bool = False
    served_at: str | None = None
    server: Any = None  # a `rerun --serve-web` process to keep alive, then stop
    grpc_port: int = 9876
    announced: bool = False
    """Whether ``announce`` has said where the web viewer is."""

    @property
    def enabled(self) -> bool:
        return bool(self.sinks) or self.spawn_viewer

    def open(self) -> rr.RecordingStream:
        """The recording stream itself, with its sinks (called in the process that logs)."""
        if self.spawn_viewer:
            rr.spawn(port=self.grpc_port, connect=False, hide_welcome_screen=True)
        sinks = [rr.FileSink(where) if kind == "file" else rr.GrpcSink(where or None) for kind, where in self.sinks]
        if self.spawn_viewer:
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"))
        # Chunks batched over a quarter second rather than cut at every trial: per-chunk overhead dominated long
        # runs (a 10,000-trial recording shrank by about 40%); a live viewer lags by at most that quarter second.
        batching = rr.ChunkBatcherConfig(flush_tick=datetime.timedelta(seconds=0.25), flush_num_bytes=8 << 20)
        rec = rr.RecordingStream(APP_ID, recording_id=self.recording_id, default_enabled=True, batcher_config=batching)
        rec.set_sinks(*sinks, default_blueprint=self.blueprint)
        return rec

    def close(self) -> None:
        """Stop the ``--serve`` web server (SIGTERM, then SIGKILL after 5 s); nothing when there is none."""
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.server.kill()
                self.server.wait(timeout=5)

    def announce(self) -> None:
        """With ``--serve``: say where the web viewer is, once, on stdout (flushed), as soon as it serves: before
        the trials, so that it can be opened while they run."""
        if self.served_at is not None and not self.announced:
            print(f"web viewer: {self.served_at}", flush=True)
            self.announced = True


WEB_VIEWER_THEME = "dark"
"""The web viewer's theme, pinned in the address ``--serve`` prints: the recording's colours and grey labels are
chosen for a dark background, and a browser set to light opened it light, where the labels were nearly invisible."""


def web_viewer_url(host: str, *, grpc_port: int, web_port: int) -> str:
    """The web viewer's address for a ``rerun --serve-web`` on ``host``: connected to its gRPC proxy, dark theme."""
    host = f"[{host}]" if ":" in host else host
    return f"http://{host}:{web_port}/?url=rerun+http://{host}:{grpc_port}/proxy&theme={WEB_VIEWER_THEME}"


def open_stream(
    *,
    recording_id: str,
    blueprint: rrb.Blueprint,
    save: str | None = None,
    connect: str | None = None,
    serve: str | None = None,
    spawn: bool = False,
    grpc_port: int = 9876,
    web_port: int = 9090,
) -> Stream:
    """Plan the sinks asked for (any combination); starts the web server of ``serve`` right away.

    ``save`` is the file the recorder writes (the driver passes a temporary file and renames it when complete).
    ``connect``: a viewer must answer at its address within ``CONNECT_WAIT_SECS``, else ``ViewerError``.
    """
    stream = Stream(recording_id, [], blueprint, grpc_port=grpc_port)
    if recording_disabled_by_env():
        return stream
    if connect is not None:
        connect = viewer_url(connect)
        wait_for_viewer(connect)
    if save is not None:
        stream.sinks.append(("file", str(save)))
    if serve is not None:
        # The rerun binary binds where it is told (the SDK's own server has no bind option): loopback by default.
        for port in (grpc_port, web_port):
            if _listening("127.0.0.1" if serve in ("0.0.0.0", "::") else serve, port):
                raise ViewerError(f"rerun --serve-web cannot bind {serve}:{port}: the port is in use")
        binary = rerun_binary()
        stream.server = subprocess.Popen(
            [binary, "--serve-web", "--bind", serve, "--port", str(grpc_port), "--web-viewer-port", str(web_port)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C in the terminal reaches the run, which then stops the server itself
            preexec_fn=die_with_parent,
        )
        deadline = time.monotonic() + 10.0
        while not _listening("127.0.0.1" if serve in ("0.0.0.0", "::") else serve, grpc_port):
            if stream.server.poll() is not None or time.monotonic() > deadline:
                stream.close()
                raise ViewerError(f"rerun --serve-web could not bind {serve}:{grpc_port} (is the port in use?)")
            time.sleep(0.1)
        if stream.server.poll() is not None:
            raise ViewerError(f"rerun --serve-web stopped at once (exit code {stream.server.returncode})")
        host = f"[{serve}]" if ":" in serve else serve
        stream.sinks.append(("grpc", f"rerun+http://{host}:{grpc_port}/proxy"))
        stream.served_at = web_viewer_url(serve, grpc_port=grpc_port, web_port=web_port)
    if connect is not None:
        stream.sinks.append(("grpc", connect))
    stream.spawn_viewer = spawn
    return stream


# ---------------------------------------------------------- recorder process
@dataclass(frozen=True)
class TrialMessage:
    """One finished trial, sent to the recorder process: what ``SessionRecorder.log_trial`` takes."""

    record: TrialRecord
    """The trial."""
    frame: AnalysisFrame | None
    """Its heavy frame (Q images, projection), or None on a light trial."""
    motion_stride: int = 1
    """Every k-th frame of the arm's motion."""
    attribution: AttributionSnapshot | None = None
    """Who failed so far, or None."""


@dataclass(frozen=True)
class SummaryMessage:
    """The session's closing text, logged at its last trial."""

    markdown: str
    """The text (Markdown)."""
    trial: int
    """The trial it is logged at."""


@dataclass(frozen=True)
class CloseMessage:
    """No more messages: log what is queued, close the recording and exit."""


RecorderMessage = TrialMessage | SummaryMessage | CloseMessage
"""What the parent sends the recorder process, one message at a time."""


QUEUE_TRIALS = 8
"""The recorder's queue holds at most this many trials; the loop waits while it is full (bounded memory)."""

STALL_SECS = 60.0
"""A recorder that takes no message for this long while the loop waits on it is given up as stalled."""

HURRY_STALL_SECS = 5.0
"""Once the run is asked to stop (a signal), a recorder is given up after this long without progress."""

CLOSE_SECS = 60.0
"""The recorder has this long to write what is queued, flush its sinks and close after the last trial."""


class RecorderProcess:
    """A child process that owns the recording stream and logs the trials it is sent.

    Why a process: logging runs beside the loop, on another core, and a failing recorder cannot take the run down
    with it. The trials go through a bounded queue (``QUEUE_TRIALS``) to a thread that writes them to the child's
    pipe. A recorder that dies, or that takes nothing for ``stall_secs`` while the queue is full, is given up:
    ``failure`` says why in one line, later trials are dropped and the run goes on (its table stays whole).

    The child ignores SIGINT and SIGTERM from others (Ctrl-C reaches the whole process group): the parent decides
    when the run ends. When the parent dies (its pipe closes, or ``PR_SET_PDEATHSIG``), the child removes its
    unfinished file and exits: nothing half-written is left behind.
    """

    def __init__(
        self,
        stream: Stream,
        *,
        queue_trials: int = QUEUE_TRIALS,
        stall_secs: float = STALL_SECS,
        close_secs: float = CLOSE_SECS,
        **recorder_kwargs: Any,
    ) -> None:
        self.failure: str | None = None
        """Why the recorder was given up (one line), or None while it works."""
        self._stall_secs = stall_secs
        self._close_secs = close_secs
        # fork: the child starts at once with the modules already loaded; it touches no torch or pybullet state.
        context = multiprocessing.get_context("fork")
        reader, self._writer = context.Pipe(duplex=False)
        self._status, status_writer = context.Pipe(duplex=False)
        parent = os.getpid()
        # SIGINT / SIGTERM stay blocked across the fork until the child has set its own handlers.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            self._process = context.Process(
                target=_recorder_main,
                args=(reader, (self._writer, self._status), status_writer, stream, recorder_kwargs, parent),
                name="rlbmi-recorder",
            )
            self._process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        reader.close()
        status_writer.close()
        self._queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue(maxsize=queue_trials)
        self._progress = time.monotonic()
        self._sender = threading.Thread(target=self._send_all, name="rlbmi-recorder-sender", daemon=True)
        self._sender.start()

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def log_trial(
        self, record: Any, frame: AnalysisFrame | None, *, motion_stride: int = 1, attribution: Any = None
    ) -> None:
        self._put(TrialMessage(record, frame, motion_stride, attribution))

    def log_summary(self, markdown: str, *, trial: int) -> None:
        self._put(SummaryMessage(markdown, trial))

    def close(self) -> str | None:
        """Finish: the child logs what is queued, closes the recording and exits. Returns ``failure``: None when
        the recording is whole (its file may be kept), else why not, in one line."""
        self._put(CloseMessage())
        if self.failure is None:
            self._put(None)  # the sender thread ends after the close message
        deadline = time.monotonic() + self._close_secs
        while self._sender.is_alive() and self.failure is None:
            self._sender.join(timeout=0.2)
            if time.monotonic() - self._progress > self._stall_secs:
                self._give_up(f"the recorder process took nothing for {self._stall_secs:g} s (stalled)")
        if self.failure is None:
            report: tuple[str, str | None] | None = None
            while report is None and time.monotonic() < deadline:
                if self._status.poll(0.2):
                    with contextlib.suppress(EOFError, OSError):
                        report = self._status.recv()
                    if report is None:
                        break  # the child closed its end without a word: it died
                elif not self._process.is_alive():
                    break
            if report is None:
                alive = self._process.is_alive()
                self._give_up(
                    f"the recorder process did not close the recording within {self._close_secs:g} s"
                    if alive
                    else f"the recorder process stopped before closing the recording (exit code "
                    f"{self._process.exitcode})"
                )
            elif report[1] is not None:
                self.failure = report[1]
        self._process.join(timeout=10)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=10)
        self._status.close()
        return self.failure

    def hurry(self) -> None:
        """The run is stopping (a signal): wait at most ``HURRY_STALL_SECS`` more on a recorder that takes nothing."""
        self._stall_secs = min(self._stall_secs, HURRY_STALL_SECS)

    def kill(self) -> None:
        """End the child now (an error or a hard stop in the parent): its unfinished file is not kept."""
        self._give_up("stopped")
        self._status.close()

    def _put(self, message: RecorderMessage | None) -> None:
        """Queue one message; while the queue is full, watch the child (dead or stalled: give it up)."""
        while self.failure is None:
            try:
                self._queue.put(message, timeout=0.2)
                return
            except queue.Full:
                if not self._process.is_alive():
                    self._give_up(
                        self._last_word() or f"the recorder process stopped (exit code {self._process.exitcode})"
                    )
                elif time.monotonic() - self._progress > self._stall_secs:
                    self._give_up(f"the recorder process took nothing for {self._stall_secs:g} s (stalled)")

    def _send_all(self) -> None:
        while True:
            message = self._queue.get()
            if message is None:
                return
            try:
                self._writer.send(message)
            except (OSError, EOFError, ValueError):
                if self.failure is None:
                    self._process.join(timeout=5)
                    self.failure = self._last_word() or (
                        f"the recorder process stopped (exit code {self._process.exitcode})"
                    )
                return
            self._progress = time.monotonic()

    def _last_word(self) -> str | None:
        """The error the child sent before it ended, if any."""
        with contextlib.suppress(EOFError, OSError):
            if self._status.poll(1.0):
                report = self._status.recv()
                return report[1]
        return None

    def _give_up(self, why: str) -> None:
        if self.failure is None:
            self.failure = why
        if self._process.is_alive():
            self._process.kill()  # a stalled child would never read again; its unfinished file is discarded
        self._process.join(timeout=10)
        with contextlib.suppress(queue.Empty):
            while True:
                self._queue.get_nowait()  # the sender thread is then free to see the broken pipe and end


def _recorder_main(
    reader: Any,
    parents_ends: tuple[Any, ...],
    status: Any,
    stream: Stream,
    recorder_kwargs: dict[str, Any],
    parent: int,
) -> None:
    die_with_parent(signal.SIGTERM)
    files = [where for kind, where in stream.sinks if kind == "file"]

    def parent_gone(*_: object) -> None:
        for path in files:  # an unfinished file is not left behind: the old output stays as it was
            with contextlib.suppress(OSError):
                os.unlink(path)
        os._exit(0)

    def on_term(signum: int, frame: object) -> None:
        if os.getppid() != parent:
            parent_gone()

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, on_term)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    if os.getppid() != parent:
        parent_gone()
    for end in parents_ends:
        end.close()  # the parent's ends: without closing them here, the pipe would never report the parent's death
    log = _capture_stderr()
    error: str | None = None
    try:
        rec = stream.open()
        recorder = SessionRecorder(rec, **recorder_kwargs)
        while True:
            try:
                message = reader.recv()
            except (EOFError, OSError):
                parent_gone()  # the parent is gone (killed) without closing: its outputs are not kept
            if isinstance(message, CloseMessage):
                break
            if isinstance(message, SummaryMessage):
                recorder.log_summary(message.markdown, trial=message.trial)
            else:
                recorder.log_trial(
                    message.record, message.frame, motion_stride=message.motion_stride, attribution=message.attribution
                )
        error = _close_stream(rec, log)
    except BaseException as failed:  # one line to the parent, never a traceback on the user's terminal
        error = f"the recorder failed: {type(failed).__name__}: {failed}".splitlines()[0]
    error = error or _first_error(log)
    with contextlib.suppress(OSError):
        status.send(("closed", error))
    status.close()
    os._exit(0)  # not through the interpreter's exit: Rerun's atexit flush could wait on a dead sink


def _close_stream(rec: rr.RecordingStream, log: Any) -> str | None:
    """Flush and close the stream (the file gets its footer), within CLOSE_SECS / 2; the error, if any.

    In a thread: a file sink whose writer died (a full disk) can keep ``flush`` waiting past its own timeout, so
    the wait ends as soon as Rerun has logged the failure.
    """
    outcome: list[str | None] = []

    def close() -> None:
        try:
            rec.flush(timeout_sec=CLOSE_SECS / 2)
        except RuntimeError as failed:
            outcome.append(str(failed).splitlines()[0] if str(failed) else "the recording could not be flushed")
        rec.disconnect()  # closes the file sink: writes the .rrd footer
        outcome.append(None)

    worker = threading.Thread(target=close, name="rlbmi-recorder-close", daemon=True)
    worker.start()
    deadline = time.monotonic() + CLOSE_SECS / 2
    while worker.is_alive():
        worker.join(timeout=0.2)
        failure = _first_error(log)
        if failure is not None and "grpc" not in failure.lower():
            return failure  # a file sink failed (e.g. a full disk): its file is not kept, nothing to wait for
        if time.monotonic() > deadline:
            return f"the recording could not be flushed within {CLOSE_SECS / 2:g} s"
    return outcome[0] if outcome else None


def _capture_stderr() -> Any:
    """Send this process's stderr (Rerun's own log lines included) to an in-memory file read at the end."""
    try:
        log = os.memfd_create("rlbmi-recorder-log")
    except (AttributeError, OSError):
        return None
    os.dup2(log, 2)
    return log


def _first_error(log: Any) -> str | None:
    """The first ERROR line Rerun wrote (e.g. a file sink on a full disk), without its time stamp and colours."""
    if log is None:
        return None
    os.lseek(log, 0, os.SEEK_SET)
    chunks = []
    while chunk := os.read(log, 1 << 16):
        chunks.append(chunk)
    text = b"".join(chunks).decode("utf-8", errors="replace")
    for line in text.splitlines():
        plain = _strip_ansi(line)
        if " ERROR " in f" {plain} ":
            return plain.split("ERROR", 1)[1].strip()
    return None


def _strip_ansi(text: str) -> str:
    out, skipping = [], False
    for char in text:
        if char == "\x1b":
            skipping = True
        elif skipping:
            skipping = not char.isalpha()
        else:
            out.append(char)
    return "".join(out)
