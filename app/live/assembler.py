"""Bins and markers in, trials out: the live loop's state of a trial, with every fault a logged reason.

The neural stream carries one sample per bin: the spike counts of each unit in the bin that *ends* at the sample's
timestamp. The marker stream carries ``go [<target>]`` at the go cue (``MarkerKind``). The state of the trial whose
go cue is at ``g`` is each unit's count summed over the bins whose timestamps lie in (g, g + window], divided by
the window, in Hz (the paper's state: firing rates over the 2 s after the go cue); it is complete, and the trial is
decided, as soon as a bin with timestamp >= g + window has arrived. All times are on this machine's LSL clock
(each inlet's ``time_correction`` already added by the reader).

Nothing here raises on bad data: a bin or marker that cannot be used is dropped with a message, and a trial whose
window cannot be trusted comes out as a ``SkippedTrial`` with its reason. Trials come out in go-cue order.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.recordings.session import MAX_RATE_HZ  # no neuron fires faster: the replay's own limit

__all__ = [
    "DUPLICATE_SECS",
    "FAR_SECS",
    "Marker",
    "MarkerKind",
    "ReadyTrial",
    "SkippedTrial",
    "TrialAssembler",
    "parse_marker",
]

DUPLICATE_SECS = 1e-3
"""Two go markers less than this apart (s) are one go cue sent twice: the second is ignored."""
FAR_SECS = 3600.0
"""A bin or go marker stamped more than this (s) ahead of where the neural stream can be is rejected: the stream's
clock is the last bin's timestamp plus the time elapsed on this machine since it arrived (a simulated rig faster
than real time is ahead of the wall clock by its speed, so the wall clock alone would not do)."""


class MarkerKind(enum.StrEnum):
    """What a marker string says (its first word)."""

    GO = "go"
    """``go`` or ``go <target>``: the go cue of a trial."""
    REWARD = "reward"
    """``reward +1`` or ``reward -1``: the rig's outcome of the last decided trial."""
    END = "end"
    """``end``: the session is over."""
    ACTION = "action"
    """``action <target>``: the decoder's action (what ``rlbmi live`` pushes)."""
    UNKNOWN = "unknown"
    """Anything else (ignored, with a message)."""


@dataclass(frozen=True)
class Marker:
    """A parsed marker string."""

    kind: MarkerKind
    """Its kind."""
    label: str | None = None
    """GO / ACTION: the target label (None: none given); REWARD: None."""
    reward: float | None = None
    """REWARD: +1.0 or -1.0."""
    text: str = ""
    """The marker as received."""


_REWARD = re.compile(r"[+-]?1(\.0*)?")


def parse_marker(text: str) -> Marker:
    """``go [target]``, ``reward +1|-1``, ``end``, ``action <target>``; anything else is ``UNKNOWN``."""
    words = text.split()
    if not words:
        return Marker(MarkerKind.UNKNOWN, text=text)
    head = words[0].lower()
    if head == MarkerKind.GO and len(words) <= 2:
        return Marker(MarkerKind.GO, label=words[1] if len(words) == 2 else None, text=text)
    if head == MarkerKind.REWARD and len(words) == 2 and _REWARD.fullmatch(words[1]):
        return Marker(MarkerKind.REWARD, reward=math.copysign(1.0, float(words[1])), text=text)
    if head == MarkerKind.END and len(words) == 1:
        return Marker(MarkerKind.END, text=text)
    if head == MarkerKind.ACTION and len(words) == 2:
        return Marker(MarkerKind.ACTION, label=words[1], text=text)
    return Marker(MarkerKind.UNKNOWN, text=text)


@dataclass(frozen=True)
class ReadyTrial:
    """A trial whose window is complete and clean: its state is ready for the decoder."""

    go_secs: float
    """Go cue, s (LSL clock of this machine)."""
    target: int | None
    """Index of the go marker's target label; None when the marker named none."""
    state: np.ndarray
    """(units,) firing rates over (go, go + window], Hz."""
    counts: np.ndarray
    """(units,) spike counts over the window."""
    n_bins: int
    """Bins in the window."""
    completed_at: float
    """``pylsl.local_clock()`` when the last piece (the closing bin, or the go marker if later) arrived."""


@dataclass(frozen=True)
class SkippedTrial:
    """A go cue that gives no trial, and why."""

    go_secs: float
    """Go cue, s (LSL clock); NaN when the marker itself was unusable before it had a time."""
    target: int | None
    """The go marker's target, where it named a known one."""
    reason: str
    """One line: why the trial is skipped."""


@dataclass
class _Go:
    go_secs: float
    target: int | None
    arrived_at: float


class TrialAssembler:
    """Keeps every bin it accepts and turns go cues into ``ReadyTrial`` / ``SkippedTrial`` in go order.

    window_secs:   the state window after the go cue, s.
    target_labels: the targets a go marker may name, in action order.
    n_units:       the session's channel count (None: taken from the first bin).
    """

    def __init__(self, *, window_secs: float, target_labels: Sequence[str], n_units: int | None = None) -> None:
        if not (math.isfinite(window_secs) and window_secs > 0.0):
            raise ValueError(f"window_secs must be a finite number > 0, got {window_secs!r}")
        self.window_secs = float(window_secs)
        self.target_labels = tuple(target_labels)
        self._lookup = {label: k for k, label in enumerate(self.target_labels)}
        self.n_units = n_units
        self._ts = np.empty(0, dtype=np.float64)
        self._counts = np.empty((0, n_units or 0), dtype=np.float64)
        self._n = 0
        self._pending: list[_Go] = []
        self._last_go = -math.inf
        self._out: list[ReadyTrial | SkippedTrial] = []
        self._last_arrival = math.nan
        # Times where data is known to be missing or unusable: dropped bins, and (last, first) gaps of outages.
        self._dropped: list[tuple[float, str]] = []
        self._gaps: list[tuple[float, float]] = []
        self._lost_at: float | None = None
        self._channels_seen: int | None = None
        self.messages: list[str] = []
        """Everything worth saying, in order; the caller prints and clears it."""

    # ------------------------------------------------------------------ data
    @property
    def n_bins(self) -> int:
        return self._n

    @property
    def timestamps(self) -> np.ndarray:
        """(bins,) timestamps of the accepted bins, s (a view)."""
        return self._ts[: self._n]

    @property
    def counts(self) -> np.ndarray:
        """(bins, units) counts of the accepted bins (NaN where the rig sent NaN; a view)."""
        return self._counts[: self._n]

    @property
    def last_secs(self) -> float:
        """Timestamp of the latest accepted bin (-inf before any)."""
        return float(self._ts[self._n - 1]) if self._n else -math.inf

    @property
    def pending(self) -> int:
        """Go cues waiting for their window."""
        return len(self._pending)

    def add_bins(self, timestamps: np.ndarray, values: np.ndarray, *, arrived_at: float) -> None:
        """Bins as pulled: (n,) timestamps (corrected) and (n, channels) counts."""
        values = np.asarray(values, dtype=np.float64)
        timestamps = np.asarray(timestamps, dtype=np.float64)
        if values.ndim != 2 or values.shape[0] != timestamps.shape[0] or values.shape[0] == 0:
            return
        channels = values.shape[1]
        if self.n_units is None:
            self.n_units = channels
            self._counts = np.empty((0, channels), dtype=np.float64)
        if channels != self.n_units:
            if self._channels_seen != channels:
                self.messages.append(
                    f"the neural stream now has {channels} channels, the session {self.n_units}: its samples are "
                    f"dropped (and trials over them skipped) until it has {self.n_units} again"
                )
            self._channels_seen = channels
            self._dropped.extend(
                (float(t), f"the neural stream had {channels} channels, not {self.n_units}") for t in timestamps
            )
            self._settle(arrived_at)
            return
        if self._channels_seen is not None:
            self.messages.append(f"the neural stream has {channels} channels again")
            self._channels_seen = None
        timestamps, values = self._drop_far(timestamps, values, arrived_at)
        timestamps, values = self._drop_glitches(timestamps, values)
        # Out of order or repeated timestamps: dropped (a bin's place in time is all it means).
        last = self.last_secs
        keep = np.empty(timestamps.shape[0], dtype=bool)
        for i, t in enumerate(timestamps):
            keep[i] = math.isfinite(t) and t > last
            if keep[i]:
                last = t
        if not keep.all():
            bad = timestamps[~keep]
            self.messages.append(
                f"{bad.size} neural sample(s) out of order or repeated (first at {bad[0]:.4f} s, the stream was at "
                f"{self.last_secs if self._n else math.nan:.4f} s): dropped"
            )
            timestamps, values = timestamps[keep], values[keep]
        if timestamps.size:
            if self._lost_at is not None:
                gap = (self._lost_at, float(timestamps[0]))
                self._gaps.append(gap)
                self._lost_at = None
                if math.isfinite(gap[0]):
                    self.messages.append(
                        f"the neural stream is back: nothing between its bins at {gap[0]:.3f} and {gap[1]:.3f} s "
                        f"({gap[1] - gap[0]:.3f} s) was received; trials over that gap are skipped"
                    )
            self._append(timestamps, values)
            self._last_arrival = arrived_at
        self._settle(arrived_at)

    def _stream_now(self, arrived_at: float) -> float:
        """Where the neural stream's clock can be at ``arrived_at`` (``FAR_SECS``)."""
        if not self._n or not math.isfinite(self._last_arrival):
            return arrived_at
        return self.last_secs + max(0.0, arrived_at - self._last_arrival)

    def _far(self, timestamp: float, arrived_at: float) -> bool:
        return timestamp > self._stream_now(arrived_at) + FAR_SECS

    def _drop_far(self, timestamps: np.ndarray, values: np.ndarray, arrived_at: float) -> tuple[np.ndarray, np.ndarray]:
        """Bins stamped far ahead of the stream's clock: dropped with a message (never taken as the new order)."""
        far = timestamps > self._stream_now(arrived_at) + FAR_SECS
        if far.any():
            self.messages.append(
                f"{int(far.sum())} neural sample(s) stamped far ahead of the stream's clock (first at "
                f"{timestamps[far][0]:.4f} s, the stream at {self._stream_now(arrived_at):.4f} s): dropped"
            )
            timestamps, values = timestamps[~far], values[~far]
        return timestamps, values

    def _drop_glitches(self, timestamps: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bins with a count no neuron can fire in a whole window (``MAX_RATE_HZ``): dropped, and a trial over
        them skipped, like any other fault (a glitch of 1e11 counts would otherwise become 1e11 spike times)."""
        limit = MAX_RATE_HZ * self.window_secs
        with np.errstate(invalid="ignore"):  # NaN and inf are the window's to judge (a NaN / infinite sample)
            glitch = (np.isfinite(values) & (np.abs(values) > limit)).any(axis=1)
        if glitch.any():
            first = values[glitch][0]
            worst = np.max(np.abs(np.where(np.isfinite(first), first, 0.0)))
            self.messages.append(
                f"{int(glitch.sum())} neural sample(s) with a count no neuron can fire (first {worst:g} "
                f"at {timestamps[glitch][0]:.4f} s; above {MAX_RATE_HZ:g} Hz over the {self.window_secs:g} s window): "
                f"dropped"
            )
            reason = f"a count above {MAX_RATE_HZ:g} Hz over the window (a glitch) was dropped"
            self._dropped.extend((float(t), reason) for t in timestamps[glitch] if math.isfinite(t))
            timestamps, values = timestamps[~glitch], values[~glitch]
        return timestamps, values

    def stream_lost(self) -> None:
        """The neural stream is gone: data between its last bin and the first after it returns is missing."""
        if self._lost_at is None:
            self._lost_at = self.last_secs

    def add_marker(self, timestamp: float, marker: Marker, *, arrived_at: float) -> None:
        """A go marker (other kinds are the caller's)."""
        if marker.kind != MarkerKind.GO:
            raise ValueError(f"add_marker takes go markers, got {marker.text!r}")
        target = None
        if marker.label is not None:
            target = self._lookup.get(marker.label)
            if target is None:
                labels = ", ".join(self.target_labels)
                self._out.append(
                    SkippedTrial(timestamp, None, f"go marker names an unknown target {marker.label!r} ({labels})")
                )
                return
        if not math.isfinite(timestamp):
            self._out.append(SkippedTrial(math.nan, target, f"go marker {marker.text!r} has no valid time"))
            return
        if self._far(timestamp, arrived_at):
            self._out.append(
                SkippedTrial(
                    math.nan,
                    target,
                    f"go marker at {timestamp:.4f} s is stamped far ahead of the stream's clock "
                    f"({self._stream_now(arrived_at):.4f} s): rejected",
                )
            )
            return
        if abs(timestamp - self._last_go) < DUPLICATE_SECS:
            self.messages.append(f"duplicate go marker at {timestamp:.4f} s: ignored")
            return
        if timestamp < self._last_go:
            self._out.append(
                SkippedTrial(
                    timestamp,
                    target,
                    f"go marker at {timestamp:.4f} s arrived after the one at {self._last_go:.4f} s (out of order)",
                )
            )
            return
        self._last_go = timestamp
        self._pending.append(_Go(timestamp, target, arrived_at))
        self._settle(arrived_at)

    def drain_pending(self) -> list[float]:
        """The go cues still waiting for their window (forgotten here): the session ends without them."""
        gos = [go.go_secs for go in self._pending]
        self._pending.clear()
        return gos

    def pop(self) -> list[ReadyTrial | SkippedTrial]:
        """The trials completed since the last call, in go order."""
        out, self._out = self._out, []
        return out

    # ------------------------------------------------------------- internals
    def _append(self, timestamps: np.ndarray, values: np.ndarray) -> None:
        n = self._n + timestamps.shape[0]
        if n > self._ts.shape[0]:
            capacity = max(1024, 2 * n)
            ts = np.empty(capacity, dtype=np.float64)
            counts = np.empty((capacity, self.n_units or 0), dtype=np.float64)
            ts[: self._n] = self._ts[: self._n]
            counts[: self._n] = self._counts[: self._n]
            self._ts, self._counts = ts, counts
        self._ts[self._n : n] = timestamps
        self._counts[self._n : n] = values
        self._n = n

    def _settle(self, arrived_at: float) -> None:
        """Resolve every pending go cue whose window has closed (the oldest first)."""
        while self._pending:
            go = self._pending[0]
            end = go.go_secs + self.window_secs
            if self.last_secs < end:
                return
            self._pending.pop(0)
            self._out.append(self._resolve(go, end, max(arrived_at, go.arrived_at)))

    def _resolve(self, go: _Go, end: float, completed_at: float) -> ReadyTrial | SkippedTrial:
        ts = self._ts[: self._n]
        lo = int(np.searchsorted(ts, go.go_secs, side="right"))  # first bin after the go cue
        hi = int(np.searchsorted(ts, end, side="right"))  # bins up to and including go + window
        for t, reason in self._dropped:
            if go.go_secs < t <= end:
                return SkippedTrial(go.go_secs, go.target, f"{reason} during its window (at {t:.3f} s)")
        for start, stop in self._gaps:
            if go.go_secs < stop and end > start:
                return SkippedTrial(
                    go.go_secs, go.target, f"the neural stream was lost during its window ({start:.3f}-{stop:.3f} s)"
                )
        if hi == lo:
            return SkippedTrial(go.go_secs, go.target, f"no neural data in its window ({go.go_secs:.3f}, {end:.3f}] s")
        window = self._counts[lo:hi]
        bad = np.argwhere(~np.isfinite(window))
        if bad.size:
            b, u = bad[0]
            what = "NaN" if np.isnan(window[b, u]) else "infinite"
            return SkippedTrial(
                go.go_secs, go.target, f"{what} sample for unit {u} at {ts[lo + b]:.3f} s in its window"
            )
        bad = np.argwhere((window < 0) | (window != np.round(window)))
        if bad.size:
            b, u = bad[0]
            return SkippedTrial(
                go.go_secs,
                go.target,
                f"unit {u} has {window[b, u]:g} at {ts[lo + b]:.3f} s in its window, not a spike count",
            )
        counts = window.sum(axis=0)
        if (counts / self.window_secs > MAX_RATE_HZ).any():
            u = int(np.argmax(counts))
            return SkippedTrial(
                go.go_secs,
                go.target,
                f"unit {u} fires {counts[u] / self.window_secs:g} Hz in its window, above the {MAX_RATE_HZ:g} Hz a "
                f"neuron can (a glitch)",
            )
        if not counts.any():
            # The replay reader refuses a trial where no unit fired; the live loop skips it alike.
            return SkippedTrial(go.go_secs, go.target, "no unit fired in its window")
        return ReadyTrial(
            go_secs=go.go_secs,
            target=go.target,
            state=counts / self.window_secs,
            counts=counts,
            n_bins=hi - lo,
            completed_at=completed_at,
        )
