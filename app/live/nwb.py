"""A live session as NWB, written so that ``rlbmi replay`` of the file decides exactly as the live run did.

The file holds (pynwb; see docs/references.md, Neurodata Without Borders):

- ``acquisition/binned_spike_counts``: a ``TimeSeries`` of every bin received, (bins, units) counts with the bins'
  timestamps (the end of each bin, s), as the rig sent them (NaN where it sent NaN);
- the units table: one unit per channel, its ``spike_times`` placed inside the bins (below);
- the trials table: one row per decided trial, ``start_time`` = ``go_cue_time`` = the go cue,
  ``stop_time`` = go cue + window, ``target`` (the label the reward was judged against), ``action`` (the decoded
  target label), ``reward`` (+1 / -1) and ``success``: a replay reads ``success`` as the recorded outcome and
  compares its own with it;
- ``intervals/skipped_trials``: the go cues that gave no trial, with their ``reason``;
- the scratch entries ``window_secs`` (the decode window, s) and ``target_labels`` (the targets in action order):
  the NWB reader's defaults (``app.recordings.nwb``), so that ``rlbmi replay`` of the file counts over the same
  window and numbers the actions as the session did without being told.

Times are the session's LSL clock on this machine (``session_start_time`` is the wall time at which that clock
read 0), so no time is shifted or rounded on the way.

Spike times. The live state counts the bins whose timestamps lie in (go, go + window]; the replay reader counts
spike times in [go, go + window). A bin's count is written as that many spikes at one time ``s`` just before the
bin's timestamp ``t``: ``s = t - eps``, with ``eps`` half the distance from ``t`` down to the nearest window edge
(go cue or window end) below it, and at most half a bin. Then ``s`` lies in [go, go + window) exactly when ``t`` lies
in (go, go + window], for every trial, and each trial's replayed counts are its live counts. The writer checks this
on the arrays it writes and refuses to write a file that would not replay identically.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from app.live.assembler import SkippedTrial
from app.live.lsl import local_clock
from app.recordings.nwb import LABELS_SCRATCH, WINDOW_SCRATCH, firing_rates, write_nwb

__all__ = ["MAX_SPIKE_TIMES", "DecidedTrial", "spike_times_of_bins", "write_live_nwb"]

MAX_SPIKE_TIMES = 100_000_000
"""At most this many spike times in one file (800 MB of float64): more is a glitch, refused before any is made."""


class DecidedTrial(Protocol):
    """What the file keeps of a decided trial (a ``TrialRecord``, or a ``JournalTrial`` recovered)."""

    @property
    def state(self) -> Any: ...
    @property
    def target(self) -> int: ...
    @property
    def action(self) -> int: ...
    @property
    def reward(self) -> float: ...
    @property
    def success(self) -> bool: ...


def spike_times_of_bins(timestamps: np.ndarray, counts: np.ndarray, edges: np.ndarray) -> list[np.ndarray]:
    """Per unit, the spike times that stand for the bins' counts (module docstring): sorted, NaN bins left out.

    timestamps: (bins,) increasing bin ends, s; counts: (bins, units) whole counts (or NaN); edges: the window
    edges (go cues and window ends), s.
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    n_bins = ts.shape[0]
    edges = np.sort(np.asarray(edges, dtype=np.float64))
    below = np.searchsorted(edges, ts, side="left") - 1  # the nearest edge strictly below each bin end
    gap_edge = np.full(n_bins, np.inf)  # no edge below (or none at all: a session without a decided trial)
    has_edge = below >= 0
    gap_edge[has_edge] = ts[has_edge] - edges[below[has_edge]]
    gap_bin = np.empty(n_bins)
    gap_bin[:1] = np.inf
    gap_bin[1:] = np.diff(ts)
    eps = np.minimum(np.minimum(gap_edge, gap_bin) / 2.0, 1e-3)
    spike_at = ts - eps
    # Counted in float before any int cast or allocation: a glitched bin (1e11) must not ask for 745 GiB.
    whole = np.maximum(np.where(np.isfinite(counts), counts, 0.0), 0.0)
    total = float(whole.sum())
    if total > MAX_SPIKE_TIMES:
        b, u = np.unravel_index(int(np.argmax(whole)), whole.shape)
        raise ValueError(
            f"the bins hold {total:g} spikes, more than {MAX_SPIKE_TIMES:g} spike times (the largest: {whole[b, u]:g} "
            f"for unit {u} at {ts[b]:.3f} s): not spike counts"
        )
    whole = whole.astype(np.int64)
    return [np.repeat(spike_at, whole[:, u]) for u in range(counts.shape[1])]


def write_live_nwb(
    path: str | os.PathLike[str],
    *,
    timestamps: np.ndarray,
    counts: np.ndarray,
    go_secs: Sequence[float],
    trials: Sequence[DecidedTrial],
    target_labels: Sequence[str],
    window_secs: float,
    skipped: Sequence[SkippedTrial] = (),
    description: str = "rlbmi live session",
) -> Path:
    """Write the session (module docstring), whole or not at all (``app.recordings.nwb.write_nwb``). Returns the
    path. ``target_labels`` are in action order; ``TrialRecord.target`` and ``.action`` index them."""
    from pynwb import NWBFile  # the NWB stack takes a while to import: only when writing

    ts = np.asarray(timestamps, dtype=np.float64)
    counts = np.asarray(counts, dtype=np.float64)
    go = np.asarray(go_secs, dtype=np.float64)
    if go.shape[0] != len(trials):
        raise ValueError(f"{len(trials)} trials but {go.shape[0]} go cues")
    spikes = spike_times_of_bins(ts, counts, np.concatenate([go, go + window_secs]))
    _check_replays(spikes, go, trials, window_secs=window_secs)
    clock_zero = datetime.now(UTC) - timedelta(seconds=local_clock())
    nwb = NWBFile(
        session_description=description,
        identifier=f"rlbmi-live-{clock_zero:%Y%m%dT%H%M%S}-{os.getpid()}",
        session_start_time=clock_zero,
        timestamps_reference_time=clock_zero,
    )
    if ts.size:
        nwb.add_acquisition(_bins_series(ts, counts))
    labels = tuple(target_labels)
    _add_trials(nwb, go, trials, labels, window_secs=window_secs)
    for times in spikes:
        nwb.add_unit(spike_times=times)
    if skipped:
        nwb.add_time_intervals(_skipped_table(skipped, window_secs=window_secs))
    nwb.add_scratch(np.float64(window_secs), name=WINDOW_SCRATCH, description="the decode window after each go cue, s")
    nwb.add_scratch(np.array(labels, dtype=str), name=LABELS_SCRATCH, description="the target labels, in action order")
    return write_nwb(nwb, Path(path))


def _check_replays(
    spikes: list[np.ndarray], go: np.ndarray, trials: Sequence[DecidedTrial], *, window_secs: float
) -> None:
    """Refuse spike times whose replayed counts would not be each trial's live counts (module docstring)."""
    if not trials or not spikes:
        return
    expected = np.stack([np.asarray(t.state) for t in trials]) * window_secs
    _, replayed = firing_rates(spikes, go, window_secs=window_secs)
    if not np.allclose(replayed, expected, rtol=0.0, atol=1e-6):
        trial = int(np.flatnonzero(~np.isclose(replayed, expected, rtol=0.0, atol=1e-6).all(axis=1))[0]) + 1
        raise RuntimeError(f"the NWB spike times would not replay trial {trial}'s live counts (a bug)")


def _bins_series(ts: np.ndarray, counts: np.ndarray) -> Any:
    from pynwb import TimeSeries

    return TimeSeries(
        name="binned_spike_counts",
        data=counts,
        unit="spikes per bin",
        timestamps=ts,
        description="each sample: every unit's spike count in the bin ending at its timestamp (LSL clock, s)",
    )


def _add_trials(
    nwb: Any, go: np.ndarray, trials: Sequence[DecidedTrial], labels: tuple[str, ...], *, window_secs: float
) -> None:
    if trials:
        nwb.add_trial_column(name="go_cue_time", description="the go marker's time, s (LSL clock)")
        nwb.add_trial_column(name="target", description="the target the reward was judged against")
        nwb.add_trial_column(name="action", description="the decoded action, as the label of the target it reaches")
        nwb.add_trial_column(name="reward", description="+1 / -1")
        nwb.add_trial_column(name="success", description="the decoded action reached the target (live)")
    for g, record in zip(go, trials, strict=True):
        nwb.add_trial(
            start_time=float(g),
            stop_time=float(g + window_secs),
            go_cue_time=float(g),
            target=labels[record.target],
            action=labels[record.action],
            reward=float(record.reward),
            success=bool(record.success),
        )


def _skipped_table(skipped: Sequence[SkippedTrial], *, window_secs: float) -> Any:
    from pynwb.epoch import TimeIntervals

    table = TimeIntervals(name="skipped_trials", description="go cues that gave no trial, and why")
    table.add_column(name="reason", description="why the trial was skipped")
    for item in skipped:
        start = float(item.go_secs) if np.isfinite(item.go_secs) else 0.0
        table.add_interval(start_time=start, stop_time=start + window_secs, reason=item.reason)
    return table
