"""What every reader returns and checks: ``RecordedSession``, ``RecordingError`` and the validation they share.

Each format's module (``nwb``, ``npz``, ``table``, ``mat``) turns its file into arrays; the checks here make the
same problem give the same message in every format: rates (finite, >= 0, a plausible firing rate, no trial without
a spike), targets (their labels and action order) and outcomes (the words and numbers accepted).

Targets and actions: the target labels are the distinct recorded targets, stripped of surrounding spaces, sorted
(numerically when every label is an integer, else as text), unless ``target_labels`` gives the set and its order.
Label k is reached by action k; the decoder has one action per label, named by the label itself, so a target has
one name in the table, the recording and the live actions outlet alike.
Outcomes: booleans, the numbers 1/0, or (any case) "success"/"failure", "hit"/"miss", "correct"/"incorrect",
"true"/"false", "1"/"0".

Every problem with a file raises ``RecordingError`` (a ``ValueError``) with one line that names the file and the
problem, never the reader's own traceback; trials are numbered from 1 in its messages as everywhere else.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "MAX_RATE_HZ",
    "MIN_RATE_HZ",
    "OUTCOME_COLUMNS",
    "RecordedSession",
    "RecordingError",
    "as_text",
    "check_labels",
    "check_rates",
    "encode_targets",
    "first_index",
    "make_session",
    "one_line",
    "parse_outcomes",
    "pick_outcome_column",
]

OUTCOME_COLUMNS = ("outcome", "success")
"""Outcome columns looked for, in this order, when ``outcome_column`` is not given (NWB and CSV)."""


_SUCCESS_WORDS = frozenset({"success", "hit", "correct", "true", "1"})
_FAILURE_WORDS = frozenset({"failure", "miss", "incorrect", "false", "0"})
_INTEGER = re.compile(r"[+-]?\d+")


class RecordingError(ValueError):
    """A recording that cannot be replayed; the message is one line naming the file and the problem."""


@dataclass(frozen=True, eq=False)
class RecordedSession:
    """A recorded session as the replay needs it. Arrays are read-only."""

    states: np.ndarray
    """(trials, units) float64 firing rates, Hz."""
    targets: np.ndarray
    """(trials,) int64 index into ``target_labels`` = the action that reaches the trial's target."""
    target_labels: tuple[str, ...]
    """The targets, in action order (module docstring)."""
    outcomes: np.ndarray | None
    """(trials,) bool: the recorded outcome of each trial as the session was run; None when the file has none."""
    unit_names: tuple[str, ...]
    """One name per column of ``states``."""
    go_cue_times: np.ndarray | None
    """(trials,) float64 go-cue times, s (NWB); None for NPZ, CSV and MAT."""
    source: Path
    """The file it was read from."""
    format: str
    """"nwb", "npz", "csv" or "mat"."""
    window_secs: float | None = None
    """Window after the go cue the rates were counted over, s (NWB); None for NPZ, CSV and MAT (rates given)."""

    @property
    def n_trials(self) -> int:
        return int(self.states.shape[0])

    @property
    def n_units(self) -> int:
        return int(self.states.shape[1])

    @property
    def action_names(self) -> tuple[str, ...]:
        """The decoder's action names: the target labels, in action order (module docstring)."""
        return self.target_labels

    @property
    def target_counts(self) -> tuple[int, ...]:
        """Trials per target, in label order."""
        return tuple(int(c) for c in np.bincount(self.targets, minlength=len(self.target_labels)))


def check_labels(target_labels: Sequence[str] | None) -> tuple[str, ...] | None:
    """``target_labels`` as distinct stripped strings (None stays None); ``ValueError`` for a bad argument."""
    if target_labels is None:
        return None
    if isinstance(target_labels, str):
        raise ValueError(f"target_labels must be a sequence of labels, not the string {target_labels!r}")
    labels = tuple(str(label).strip() for label in target_labels)
    if len(set(labels)) != len(labels) or "" in labels:
        raise ValueError(f"target_labels must be distinct non-empty labels, got {target_labels!r}")
    if len(labels) < 2:
        raise ValueError(f"target_labels needs at least 2 labels, got {target_labels!r}")
    return labels


MAX_RATE_HZ = 10_000.0
"""Firing rates above this are refused: no neuron fires at 10 kHz (spikes last about 1 ms), so such a value is
another unit or a corrupt file. (It also keeps the adaptive kernel size finite.)"""

MIN_RATE_HZ = 1e-6
"""Nonzero firing rates below this (one spike in about 12 days, or a denormal number) are refused: not a rate in
Hz. (It also keeps the kernel size's square from underflowing.)"""


def check_rates(
    source: Path, states: np.ndarray, unit_names: tuple[str, ...], *, row_name: Callable[[int], str]
) -> None:
    bad = np.argwhere(~np.isfinite(states))
    if bad.size:
        k, u = bad[0]
        raise RecordingError(f"{source}: {row_name(k)} has a NaN or infinite rate for {unit_names[u]}")
    bad = np.argwhere(states < 0.0)
    if bad.size:
        k, u = bad[0]
        raise RecordingError(f"{source}: {row_name(k)} has a negative rate {states[k, u]:g} Hz for {unit_names[u]}")
    bad = np.argwhere(states > MAX_RATE_HZ)
    if bad.size:
        k, u = bad[0]
        raise RecordingError(
            f"{source}: {row_name(k)} has a rate of {states[k, u]:g} Hz for {unit_names[u]}, above "
            f"{MAX_RATE_HZ:g} Hz (not a firing rate)"
        )
    bad = np.argwhere((states > 0.0) & (states < MIN_RATE_HZ))
    if bad.size:
        k, u = bad[0]
        raise RecordingError(
            f"{source}: {row_name(k)} has a rate of {states[k, u]:g} Hz for {unit_names[u]}, below "
            f"{MIN_RATE_HZ:g} Hz (not a firing rate in Hz)"
        )
    silent = first_index(~states.any(axis=1))
    if silent is not None:
        raise RecordingError(f"{source}: {row_name(silent)} has no spikes (every rate is 0)")


def pick_outcome_column(source: Path, columns: tuple[str, ...], outcome_column: str | None, *, what: str) -> str | None:
    if outcome_column is None:
        return next((name for name in OUTCOME_COLUMNS if name in columns), None)
    if outcome_column not in columns:
        raise RecordingError(
            f"{source}: the {what} has no outcome column {outcome_column!r} (columns: {', '.join(columns)})"
        )
    return outcome_column


def encode_targets(
    source: Path, raw: np.ndarray, column: str, labels: tuple[str, ...] | None
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Recorded targets -> (indices into the labels, labels); see the module docstring for the label order."""
    if raw.dtype.kind in "US":
        texts = [as_text(v).strip() for v in raw]
    elif raw.dtype.kind in "iu":
        texts = [str(int(v)) for v in raw]
    elif raw.dtype.kind == "O" and all(isinstance(v, str | bytes) for v in raw):  # hdmf's string datasets
        texts = [as_text(v).strip() for v in raw]
    else:
        raise RecordingError(f"{source}: {column} must be strings or integers, got dtype {raw.dtype}")
    empty = first_index(np.array([not t for t in texts]))
    if empty is not None:
        raise RecordingError(f"{source}: trial {empty + 1} has an empty target ({column})")
    distinct = sorted(set(texts), key=_label_key(texts))
    if labels is not None:
        unknown = next((k for k, t in enumerate(texts) if t not in labels), None)
        if unknown is not None:
            raise RecordingError(
                f"{source}: trial {unknown + 1}'s target {texts[unknown]!r} is not one of the labels "
                f"{', '.join(labels)} ({column})"
            )
    if len(distinct) < 2:
        raise RecordingError(
            f"{source}: only one target {distinct[0]!r} in {len(texts)} trials ({column}); a replay needs at least 2"
        )
    order = labels if labels is not None else tuple(distinct)
    lookup = {label: k for k, label in enumerate(order)}
    return np.array([lookup[t] for t in texts], dtype=np.int64), order


def _label_key(texts: list[str]) -> Callable[[str], Any]:
    if all(_INTEGER.fullmatch(t) for t in texts):
        return int
    return str


def parse_outcomes(source: Path, raw: np.ndarray, column: str) -> np.ndarray:
    if raw.dtype.kind == "b":
        return raw.astype(bool)
    out = np.empty(raw.shape[0], dtype=bool)
    for k, value in enumerate(raw):
        if isinstance(value, str | bytes | np.str_ | np.bytes_):
            word = as_text(value).strip().lower()
            if word in _SUCCESS_WORDS or word in _FAILURE_WORDS:
                out[k] = word in _SUCCESS_WORDS
                continue
        elif isinstance(value, int | float | np.integer | np.floating | np.bool_) and value in (0, 1):
            out[k] = bool(value)
            continue
        raise RecordingError(
            f"{source}: trial {k + 1}'s outcome {as_text(value)!r} is not a success or failure ({column}; accepted: "
            f"true/false, 1/0, success/failure, hit/miss, correct/incorrect)"
        )
    return out


def make_session(
    *,
    states: np.ndarray,
    targets: np.ndarray,
    target_labels: tuple[str, ...],
    outcomes: np.ndarray | None,
    unit_names: tuple[str, ...],
    go_cue_times: np.ndarray | None,
    source: Path,
    fmt: str,
    window_secs: float | None = None,
) -> RecordedSession:
    for array in (states, targets, outcomes, go_cue_times):
        if array is not None:
            array.flags.writeable = False
    return RecordedSession(
        states=states,
        targets=targets,
        target_labels=target_labels,
        outcomes=outcomes,
        unit_names=unit_names,
        go_cue_times=go_cue_times,
        source=source,
        format=fmt,
        window_secs=window_secs,
    )


def first_index(mask: np.ndarray) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else None


def as_text(value: Any) -> str:
    return value.decode("utf-8", errors="replace") if isinstance(value, bytes) else str(value)


def one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return text if len(text) <= 200 else text[:197] + "..."
