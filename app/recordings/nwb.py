"""NWB recordings (read with pynwb): trials with a go cue and a target, units with spike times.

Layout. A trials table (``NWBFile.trials``) with ``start_time``, ``stop_time``, a go-cue time column in seconds
(``go_cue_time`` unless ``NWBOptions.go_cue_column`` says otherwise) and a target column (``target`` unless
``target_column`` says otherwise; strings or integers), and optionally an outcome column (``outcome_column``; by
default ``outcome``, else ``success``, else none). A units table (``NWBFile.units``) with ``spike_times`` in seconds.
The state of a trial is each unit's firing rate in Hz over the half-open window [go_cue, go_cue + window_secs): a
spike exactly at the go cue counts, one exactly at go_cue + window_secs belongs to what comes after. Units are named
``unit_<id>`` from the units table's ids.

What a file says of itself. A file may hold, in its scratch space, ``window_secs`` (a positive number, s) and
``target_labels`` (strings, in action order); ``rlbmi live`` writes both (``app.live.nwb``). They are the defaults
of a replay: the window unless ``NWBOptions.window_secs`` is given (else ``DEFAULT_WINDOW_SECS``), the labels and
their order unless ``target_labels`` is given. So a replay of a live session counts its states over the window the
session used and numbers its actions as the session did, even when a target never came up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.experiment.outputs import commit, discard, make_temp
from app.recordings.session import (
    RecordedSession,
    RecordingError,
    as_text,
    check_labels,
    check_rates,
    encode_targets,
    first_index,
    make_session,
    one_line,
    parse_outcomes,
    pick_outcome_column,
)
from checks import check_real

__all__ = [
    "DEFAULT_WINDOW_SECS",
    "LABELS_SCRATCH",
    "WINDOW_SCRATCH",
    "NWBOptions",
    "firing_rates",
    "read_nwb",
    "unfinished_live_session",
    "write_nwb",
]

DEFAULT_WINDOW_SECS = 2.0
"""The decode window after the go cue when neither the options nor the file give one, s (the paper's 2 s)."""
WINDOW_SCRATCH = "window_secs"
"""Scratch entry of a file's own decode window, s (module docstring)."""
LABELS_SCRATCH = "target_labels"
"""Scratch entry of a file's target labels in action order (module docstring)."""


@dataclass(frozen=True)
class NWBOptions:
    """How an NWB file's trials and units become states, targets and outcomes."""

    window_secs: float | None = None
    """The decode window after each go cue, s; None: the file's own (``WINDOW_SCRATCH``), else 2 s."""
    go_cue_column: str = "go_cue_time"
    """The trials table's go-cue time column."""
    target_column: str = "target"
    """The trials table's target column."""
    outcome_column: str | None = None
    """The trials table's outcome column; None looks for ``OUTCOME_COLUMNS`` and takes none if absent."""

    def __post_init__(self) -> None:
        if self.window_secs is not None:
            object.__setattr__(self, "window_secs", check_real("window_secs", self.window_secs, low=0.0, low_open=True))


@dataclass(frozen=True)
class _Tables:
    """What the replay needs, copied out of the open file (its datasets close with it)."""

    start_time: np.ndarray
    stop_time: np.ndarray
    go_cue: np.ndarray
    target: np.ndarray
    outcome_column: str | None
    outcome: np.ndarray | None
    spikes: list[np.ndarray]
    unit_ids: np.ndarray
    window_secs: float | None
    target_labels: tuple[str, ...] | None


LIVE_JOURNAL_SUFFIX = ".journal"
"""``rlbmi live --nwb PATH`` journals its session to ``PATH.journal`` till the NWB is written (``app.live.journal``)."""


def unfinished_live_session(source: Path) -> str | None:
    """Where the NWB of a live session that never ended should be: what to do (``rlbmi recover``), or None."""
    journal = source.with_name(source.name + LIVE_JOURNAL_SUFFIX)
    try:
        if source.suffix.lower() != ".nwb" or not journal.is_file():
            return None
    except OSError:  # e.g. a name with no room for the suffix: no live session could have journaled there
        return None
    if not source.exists():
        return f"its live session did not end (killed?): rlbmi recover {journal} writes it from the session's journal"
    return (
        f"{journal} holds a later live session that did not end: rlbmi recover {journal} writes it here "
        f"(or remove the journal to replay this file)"
    )


def read_nwb(source: Path, options: NWBOptions, *, labels: tuple[str, ...] | None) -> RecordedSession:
    """The session of an NWB file (module docstring). ``labels``: the targets' action order, None: the file's."""
    from pynwb import NWBHDF5IO  # the NWB stack takes a while to import; only NWB replays need it

    unfinished = unfinished_live_session(source)
    if unfinished is not None:
        raise RecordingError(f"{source}: {unfinished}")

    try:
        with NWBHDF5IO(str(source), mode="r") as io:
            raw = _read_tables(source, io.read(), options)
    except RecordingError:
        raise
    except Exception as error:  # h5py and hdmf raise many types for a truncated or foreign file
        raise RecordingError(f"{source}: cannot be read as NWB ({one_line(error)})") from None
    window_secs = options.window_secs or raw.window_secs or DEFAULT_WINDOW_SECS
    go = raw.go_cue
    _check_trial_times(source, raw, options.go_cue_column)
    if not raw.spikes:
        raise RecordingError(f"{source}: the units table has no units")
    unit_names = tuple(f"unit_{int(i)}" for i in raw.unit_ids)
    for name, times in zip(unit_names, raw.spikes, strict=True):
        if not np.isfinite(times).all():
            raise RecordingError(f"{source}: {name} has NaN or infinite spike times")
    spikes = [times if np.all(times[1:] >= times[:-1]) else np.sort(times) for times in raw.spikes]
    states, counts = firing_rates(spikes, go, window_secs=window_secs)
    silent = first_index(counts.sum(axis=1) == 0)
    if silent is not None:
        raise RecordingError(
            f"{source}: trial {silent + 1} has no spikes: no unit fired in [go cue, go cue + {window_secs:g} s) "
            f"after its go cue at {go[silent]:g} s"
        )
    check_rates(source, states, unit_names, row_name=lambda k: f"trial {k + 1} (window {window_secs:g} s)")
    order = labels if labels is not None else raw.target_labels
    targets, target_labels = encode_targets(source, raw.target, options.target_column, order)
    outcomes = None
    if raw.outcome_column is not None and raw.outcome is not None:
        outcomes = parse_outcomes(source, raw.outcome, raw.outcome_column)
    return make_session(
        states=states,
        targets=targets,
        target_labels=target_labels,
        outcomes=outcomes,
        unit_names=unit_names,
        go_cue_times=go,
        source=source,
        fmt="nwb",
        window_secs=window_secs,
    )


def firing_rates(
    spike_times: Sequence[np.ndarray], go_cue_times: np.ndarray, *, window_secs: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each unit's rate in Hz over [go_cue, go_cue + window_secs) of each trial: ((trials, units) rates, counts).

    ``spike_times[u]`` are unit u's spike times in s, sorted ascending. The window is half-open so that two
    back-to-back windows never count one spike twice: searchsorted "left" on both ends puts a spike at the go cue
    inside and one at go_cue + window_secs outside.
    """
    go = np.asarray(go_cue_times, dtype=np.float64)
    end = go + window_secs
    counts = np.zeros((go.shape[0], len(spike_times)), dtype=np.int64)
    for u, times in enumerate(spike_times):
        counts[:, u] = np.searchsorted(times, end, side="left") - np.searchsorted(times, go, side="left")
    return counts / window_secs, counts


def _check_trial_times(source: Path, raw: _Tables, go_cue_column: str) -> None:
    start, stop, go = raw.start_time, raw.stop_time, raw.go_cue
    if go.shape[0] == 0:
        raise RecordingError(f"{source}: the trials table has no trials")
    for name, values in (("start_time", start), ("stop_time", stop)):
        bad = first_index(~np.isfinite(values))
        if bad is not None:
            raise RecordingError(f"{source}: trial {bad + 1} has no {name} ({values[bad]})")
    bad = first_index(stop < start)
    if bad is not None:
        raise RecordingError(f"{source}: trial {bad + 1} stops ({stop[bad]:g} s) before it starts ({start[bad]:g} s)")
    bad = first_index(np.isnan(go))
    if bad is not None:
        raise RecordingError(f"{source}: trial {bad + 1} has no go cue ({go_cue_column} is NaN)")
    bad = first_index(~((go >= start) & (go <= stop)))  # also catches an infinite go cue
    if bad is not None:
        raise RecordingError(
            f"{source}: trial {bad + 1}'s go cue {go[bad]:g} s is outside the trial "
            f"[{start[bad]:g}, {stop[bad]:g}] s ({go_cue_column})"
        )


def _read_tables(source: Path, nwb: Any, options: NWBOptions) -> _Tables:
    from hdmf.common.table import VectorIndex

    trials = nwb.trials
    if trials is None:
        raise RecordingError(f"{source}: the file has no trials table")
    columns = tuple(trials.colnames)

    def column(name: str, *, what: str = "column") -> np.ndarray:
        if name not in columns:
            raise RecordingError(
                f"{source}: the trials table has no {what} {name!r} (columns: {', '.join(columns) or 'none'})"
            )
        data = trials[name]
        if isinstance(data, VectorIndex):
            raise RecordingError(f"{source}: the trials column {name!r} has several values per trial, not one")
        return np.asarray(data.data[:])

    outcome_name = pick_outcome_column(source, columns, options.outcome_column, what="trials table")
    go_cue_column = options.go_cue_column
    units = nwb.units
    if units is None:
        raise RecordingError(f"{source}: the file has no units table")
    if "spike_times" not in units.colnames:
        listed = ", ".join(units.colnames) or "none"
        raise RecordingError(f"{source}: the units table has no column 'spike_times' (columns: {listed})")
    index = units["spike_times"]
    ends = np.asarray(index.data[:], dtype=np.int64)
    flat = _numbers(source, np.asarray(index.target.data[:]), "spike_times")
    starts = np.concatenate([[0], ends]).astype(np.int64)[:-1]
    return _Tables(
        start_time=_numbers(source, column("start_time"), "start_time"),
        stop_time=_numbers(source, column("stop_time"), "stop_time"),
        go_cue=_numbers(source, column(go_cue_column, what="go-cue column"), go_cue_column),
        target=column(options.target_column, what="target column"),
        outcome_column=outcome_name,
        outcome=column(outcome_name) if outcome_name is not None else None,
        spikes=[flat[a:b] for a, b in zip(starts, ends, strict=True)],
        unit_ids=np.asarray(units.id.data[:]),
        window_secs=_stored_window(source, nwb),
        target_labels=_stored_labels(source, nwb),
    )


def _stored_window(source: Path, nwb: Any) -> float | None:
    """The file's own decode window (``WINDOW_SCRATCH``), s; None when it has none."""
    if WINDOW_SCRATCH not in nwb.scratch:
        return None
    value = np.asarray(nwb.get_scratch(WINDOW_SCRATCH))
    if value.shape != () or value.dtype.kind not in "iuf" or not (math.isfinite(value) and value > 0):
        raise RecordingError(f"{source}: scratch {WINDOW_SCRATCH!r} must be one positive number (s), got {value!r}")
    return float(value)


def _stored_labels(source: Path, nwb: Any) -> tuple[str, ...] | None:
    """The file's target labels in action order (``LABELS_SCRATCH``); None when it has none."""
    if LABELS_SCRATCH not in nwb.scratch:
        return None
    value = np.asarray(nwb.get_scratch(LABELS_SCRATCH))
    if value.ndim != 1 or not all(isinstance(v, str | bytes) for v in value.tolist()):
        raise RecordingError(f"{source}: scratch {LABELS_SCRATCH!r} must be a list of target labels, got {value!r}")
    try:
        return check_labels([as_text(v) for v in value.tolist()])
    except ValueError as error:
        raise RecordingError(f"{source}: scratch {LABELS_SCRATCH!r}: {error}") from None


def _numbers(source: Path, values: np.ndarray, column: str) -> np.ndarray:
    if values.dtype.kind not in "iuf":
        raise RecordingError(f"{source}: {column} must be numbers (s), got dtype {values.dtype}")
    return values.astype(np.float64)


def write_nwb(nwb: Any, path: Path) -> Path:
    """Write an ``NWBFile`` whole or not at all: to a temporary file beside ``path``, then renamed over it
    (``app.experiment.outputs``); on any failure the temporary file is removed and ``path`` is as it was."""
    from pynwb import NWBHDF5IO

    temp: Path | None = make_temp(path, extension=".nwb")
    try:
        with NWBHDF5IO(str(temp), mode="w") as io:
            io.write(nwb)
        commit(temp, path)
        temp = None
    finally:
        discard(temp)
    return path
