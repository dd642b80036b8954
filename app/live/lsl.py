"""Lab Streaming Layer plumbing: inlets read in their own threads, outlets, and a machine-only configuration.

The only module besides ``app.live.stream`` that imports ``pylsl`` (the live commands import it when they run).
An inlet is opened with ``recover=False`` so that a stream that disappears is *seen* to disappear (liblsl raises
``LostError`` at once); the reader says so, resolves the stream by name again until it is back, and goes on. Each
sample's timestamp gets the inlet's ``time_correction()`` added (refreshed every few seconds), so both streams
are on this machine's clock. See docs/references.md (Lab Streaming Layer).
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
from dataclasses import dataclass

import numpy as np
import pylsl
from pylsl.util import LostError

from app.live.config import write_machine_config

__all__ = [
    "ACTIONS_STREAM",
    "InletReader",
    "LostError",
    "StreamEvent",
    "decode_marker",
    "local_clock",
    "marker_outlet",
    "neural_outlet",
    "resolve",
    "write_machine_config",
]

ACTIONS_STREAM = "rlbmi-actions"
"""Default name of the marker outlet the decoded actions go out on."""
TIME_CORRECTION_EVERY_SECS = 5.0
"""How often a reader refreshes its clock offset."""

BUFFER_SECS = 360
"""An inlet's buffer: this many seconds of samples, or this many hundred samples of an irregular stream (liblsl)."""

local_clock = pylsl.local_clock


def buffer_samples(nominal_rate_hz: float) -> int:
    """How many samples an inlet of a stream of that rate buffers before liblsl drops the oldest."""
    if nominal_rate_hz > 0:
        return max(1, int(BUFFER_SECS * nominal_rate_hz))
    return BUFFER_SECS * 100


def decode_marker(raw: bytes | str) -> str | bytes:
    """A marker's text; its bytes as they came when they are not valid UTF-8."""
    if isinstance(raw, str):
        return raw
    try:
        return bytes(raw).decode("utf-8")
    except UnicodeDecodeError:
        return bytes(raw)


def resolve(name: str, *, timeout_secs: float) -> pylsl.StreamInfo | None:
    """The first stream of that name found within the timeout, or None."""
    found = pylsl.resolve_byprop("name", name, minimum=1, timeout=timeout_secs)
    return found[0] if found else None


def neural_outlet(name: str, n_units: int, *, source_id: str, nominal_rate_hz: float = 0.0) -> pylsl.StreamOutlet:
    """A float32 outlet of binned spike counts, one channel per unit (rate 0 = irregular)."""
    info = pylsl.StreamInfo(name, "SpikeCounts", n_units, nominal_rate_hz or pylsl.IRREGULAR_RATE, "float32", source_id)
    return pylsl.StreamOutlet(info)


def marker_outlet(name: str, *, source_id: str) -> pylsl.StreamOutlet:
    """A string marker outlet (one channel, irregular)."""
    return pylsl.StreamOutlet(pylsl.StreamInfo(name, "Markers", 1, pylsl.IRREGULAR_RATE, "string", source_id))


@dataclass(frozen=True)
class StreamEvent:
    """What a reader puts on the queue."""

    stream: str
    """Which reader: "neural" or "markers"."""
    kind: str
    """"data" (samples), "found" (connected; ``channels`` set), "lost" (gone; waiting for it), "failed" (an error),
    "overflow" (the inlet's buffer was full when pulled: liblsl dropped its oldest samples; ``channels`` = the
    buffer's size in samples)."""
    timestamps: np.ndarray | None = None
    """(n,) sample timestamps on this machine's LSL clock (data)."""
    values: np.ndarray | list[str | bytes] | None = None
    """(n, channels) float64 (neural) or n markers (str; the raw bytes of one that is not valid UTF-8)."""
    arrived_at: float = math.nan
    """``local_clock()`` just after the samples were pulled."""
    channels: int = 0
    """Channel count of the stream found."""
    text: str = ""
    """A message (found, lost, failed)."""


class InletReader(threading.Thread):
    """Reads one named stream into ``events`` until ``stop`` is set; reconnects when the stream comes back.

    ``numeric``: float samples (the neural stream) or strings (markers). ``pull_sample`` blocks (without the GIL)
    until a sample comes, then whatever else is queued is drained with ``pull_chunk(timeout=0)``: a sample is
    handed on as soon as it arrives, and bursts go on in one event.
    """

    def __init__(
        self,
        label: str,
        name: str,
        events: queue.Queue[StreamEvent],
        stop: threading.Event,
        *,
        numeric: bool,
        resolve_secs: float = 0.5,
    ) -> None:
        super().__init__(name=f"rlbmi-lsl-{label}", daemon=True)
        self.label = label
        self.stream_name = name
        self.events = events
        self.stop_event = stop
        self.numeric = numeric
        self.resolve_secs = resolve_secs

    def run(self) -> None:
        try:
            self._run()
        except Exception as error:  # never a silent thread death: the loop hears of it and stops cleanly
            self.events.put(StreamEvent(self.label, "failed", text=f"{type(error).__name__}: {error}"))

    def _run(self) -> None:
        while not self.stop_event.is_set():
            info = resolve(self.stream_name, timeout_secs=self.resolve_secs)
            if info is None:
                continue
            # Markers as raw bytes (as_numpy): one that is not valid UTF-8 is the loop's to report, not the end of
            # the reader (pylsl's own decoding would raise and lose the whole chunk).
            inlet = pylsl.StreamInlet(info, max_buflen=BUFFER_SECS, recover=False, as_numpy=not self.numeric)
            try:
                inlet.open_stream(timeout=5.0)
                offset = inlet.time_correction(timeout=5.0)
            except (LostError, pylsl.util.TimeoutError):
                inlet.close_stream()
                continue
            channels = info.channel_count()
            self.events.put(StreamEvent(self.label, "found", channels=channels, text=info.source_id()))
            try:
                self._read(inlet, offset, channels, info.nominal_srate())
            except LostError:
                self.events.put(StreamEvent(self.label, "lost", arrived_at=local_clock()))
            finally:
                inlet.close_stream()

    def _read(self, inlet: pylsl.StreamInlet, offset: float, channels: int, inlet_rate: float) -> None:
        refreshed = local_clock()
        while not self.stop_event.is_set():
            sample, stamp = inlet.pull_sample(timeout=0.1)
            if sample is None:
                continue
            arrived = local_clock()
            samples, stamps = [sample], [stamp]
            more, more_stamps = inlet.pull_chunk(timeout=0.0, max_samples=4096)
            if len(more_stamps):
                samples.extend(more)
                stamps.extend(more_stamps)
            if arrived - refreshed > TIME_CORRECTION_EVERY_SECS:
                with contextlib.suppress(pylsl.util.TimeoutError):  # no new estimate yet: the last one holds
                    offset = inlet.time_correction(timeout=1.0)
                refreshed = arrived
            timestamps = np.asarray(stamps, dtype=np.float64) + offset
            if self.numeric:
                values: np.ndarray | list[str | bytes] = np.asarray(samples, dtype=np.float64).reshape(
                    len(stamps), channels
                )
            else:
                values = [decode_marker(s[0]) for s in samples]
            self.events.put(StreamEvent(self.label, "data", timestamps, values, arrived_at=arrived))
            capacity = buffer_samples(inlet_rate)
            if inlet.samples_available() + len(stamps) >= capacity:
                self.events.put(StreamEvent(self.label, "overflow", arrived_at=arrived, channels=capacity))
