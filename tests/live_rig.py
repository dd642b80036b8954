"""What the live tests share: LSL kept on this machine, a scripted rig, a live session in a thread.

LSL is kept on this machine by an ``lsl_api.cfg`` written here (ResolveScope = machine, KnownPeers = {127.0.0.1},
IPv6 off) and named in ``LSLAPICFG`` before pylsl loads; liblsl reads it once per process, so the SessionID is this
test run's own, set once by whichever live test module imports this first (shared by all of them and the
subprocesses they start). Import this module before anything that loads pylsl.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from app.live.config import write_machine_config

if "LSLAPICFG" not in os.environ or not os.environ.get("RLBMI_TEST_LSL"):
    _CONFIG_DIR = Path(tempfile.mkdtemp(prefix="rlbmi-lsl-"))
    os.environ["LSLAPICFG"] = str(
        write_machine_config(_CONFIG_DIR / "lsl_api.cfg", session_id=f"rlbmi-tests-{uuid.uuid4().hex[:12]}")
    )
    os.environ["RLBMI_TEST_LSL"] = "1"

import pylsl

from app.live.lsl import local_clock, marker_outlet, neural_outlet, resolve
from app.live.session import LiveConfig, LiveSession, run_live
from app.runs.options import RunOptions

__all__ = ["Collector", "LiveThread", "Rig", "pylsl", "scenario_session"]


class Collector:
    """The live session's messages, readable while it runs."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, text: str) -> None:
        with self._lock:
            self.lines.append(text)

    def wait_for(self, fragment: str, *, timeout: float = 20.0, count: int = 1) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if sum(fragment in line for line in self.lines) >= count:
                    return
            time.sleep(0.01)
        raise AssertionError(f"never said {fragment!r}: {self.lines}")


class LiveThread(threading.Thread):
    def __init__(self, config: LiveConfig, options: RunOptions | None = None) -> None:
        super().__init__(daemon=True)
        self.config, self.options = config, options or RunOptions(headless=True)
        self.log = Collector()
        self.stop = threading.Event()
        self.result: LiveSession | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.result = run_live(self.config, self.options, stop=self.stop, log=self.log)
        except BaseException as error:  # surfaced by finish()
            self.error = error

    def finish(self, timeout: float = 60.0) -> LiveSession:
        self.join(timeout)
        assert not self.is_alive(), "the live session did not end"
        if self.error is not None:
            raise self.error
        assert self.result is not None
        return self.result


@contextlib.contextmanager
def scenario_session(
    options: RunOptions, *, speed: float, scenario: str = "paper-exp2", seed: int = 0
) -> Iterator[tuple[LiveThread, threading.Thread]]:
    """A live session (in a thread) decoding ``scenario``'s simulated subject, streamed over LSL by a rig thread at
    ``speed`` times real time: yields (the session, the rig) once both run; on exit the rig is stopped, then the
    session, which is finished (``live.result``; an error of the session is raised)."""
    from app.experiment.scenarios import get_scenario
    from app.live.stream import ScenarioSubject, StreamConfig, run_stream

    tag = uuid.uuid4().hex[:8]
    stream = StreamConfig(neural=f"neural-{tag}", markers=f"markers-{tag}", actions=f"actions-{tag}", speed=speed)
    live = LiveThread(LiveConfig(neural=stream.neural, markers=stream.markers, actions_out=stream.actions), options)
    stop = threading.Event()
    rig = threading.Thread(
        target=run_stream,
        args=(ScenarioSubject(get_scenario(scenario), seed), stream),
        kwargs={"stop": stop, "log": lambda _: None},
        daemon=True,
    )
    try:
        live.start()
        live.log.wait_for("waiting for the LSL streams")
        rig.start()
        yield live, rig
    finally:
        stop.set()
        rig.join(30)
        live.stop.set()
        live.finish()


class Rig:
    """A scripted acquisition system and task computer: a neural outlet, a marker outlet, the actions inlet."""

    def __init__(self, tag: str, *, n_units: int = 2, bin_secs: float = 0.05) -> None:
        self.neural_name, self.markers_name, self.actions_name = f"neural-{tag}", f"markers-{tag}", f"actions-{tag}"
        self.n_units, self.bin_secs = n_units, bin_secs
        self.neural = neural_outlet(self.neural_name, n_units, source_id=f"neural-{tag}")
        self.markers = marker_outlet(self.markers_name, source_id=f"markers-{tag}")
        self.actions: pylsl.StreamInlet | None = None
        self.now = local_clock()
        self.pushed: list[float] = []
        """Timestamps of the bins pushed with the session's first channel count."""
        self.first_n_units = n_units

    def config(self, **kwargs) -> LiveConfig:
        return LiveConfig(neural=self.neural_name, markers=self.markers_name, actions_out=self.actions_name, **kwargs)

    def connect(self) -> None:
        info = None
        deadline = time.monotonic() + 20
        while info is None and time.monotonic() < deadline:
            info = resolve(self.actions_name, timeout_secs=0.5)
        assert info is not None, "the live session's actions outlet never appeared"
        self.actions = pylsl.StreamInlet(info)
        self.actions.open_stream(timeout=10)
        assert self.neural.wait_for_consumers(10) and self.markers.wait_for_consumers(10)
        time.sleep(0.2)

    def reopen_neural(self, n_units: int) -> None:
        """The acquisition system restarts (possibly with another channel count)."""
        self.neural = None  # the outlet is destroyed: connected inlets see the stream lost
        time.sleep(0.3)
        self.neural = neural_outlet(self.neural_name, n_units, source_id=f"{self.neural_name}")
        self.n_units = n_units
        assert self.neural.wait_for_consumers(20)
        time.sleep(0.2)

    def bins(self, counts) -> None:
        for row in np.atleast_2d(np.asarray(counts, dtype=np.float32)):
            self.now += self.bin_secs
            self.neural.push_sample(row, self.now)
            if self.n_units == self.first_n_units:
                self.pushed.append(self.now)

    def marker(self, text: str, stamp: float | None = None) -> float:
        stamp = self.now + self.bin_secs / 4 if stamp is None else stamp
        self.markers.push_sample([text], stamp)
        return stamp

    def action(self, timeout: float = 10.0) -> str | None:
        assert self.actions is not None
        sample, _ = self.actions.pull_sample(timeout=timeout)
        return None if sample is None else sample[0]

    def trial(self, label: str | None, window_counts, *, hold: int = 2, wait: bool = True) -> str | None:
        """Hold bins, the go marker a quarter bin after a bin's end, the window's bins, the closing bin."""
        self.bins(np.ones((hold, self.n_units)))
        self.marker("go" if label is None else f"go {label}")
        self.bins(window_counts)
        self.bins(np.ones((1, self.n_units)))
        return self.action() if wait else None
