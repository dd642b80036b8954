"""A live session's crash-safe journal: what it received and decided, appended as it goes, beside its NWB.

A live session is irreplaceable data, and its NWB (``app.live.nwb``) is written only when the session ends. So
``rlbmi live --nwb PATH`` also appends, from the moment both streams are found, to ``PATH.journal``: every bin the
trial assembler accepted, every marker (cut to ``MARKER_CHARS``), every decision (before its action is pushed),
every learned outcome and every skipped trial. The file is flushed before each action is pushed and at least every
``FLUSH_SECS``, so whatever kills the process (SIGKILL, the OOM killer, a killed process group), the journal holds
every trial decided up to the kill, with the bins of its window. When the session ends and its NWB is written, the
journal is removed; a journal left behind is a session that did not end: ``rlbmi recover PATH`` writes its NWB
(each whole trial, as the live run decided it) and then removes the journal.

Format: JSON lines (the standard library's ``json``: floats are written with ``repr`` and read back exactly; NaN
and infinities as ``NaN`` / ``Infinity``), the first line a header. A kill can tear only the last line, which the
reader leaves out. JSON lines rather than Arrow IPC: records of five kinds in one ordered file, readable by eye.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from app.live.assembler import SkippedTrial
from app.recordings.nwb import LIVE_JOURNAL_SUFFIX

__all__ = [
    "FORMAT",
    "Journal",
    "JournalError",
    "JournalSession",
    "JournalTrial",
    "journal_path",
    "read_journal",
    "recover",
]

FORMAT = "rlbmi-live-journal"
"""The header's ``format``."""
VERSION = 1
MARKER_CHARS = 200
"""A marker is journaled cut to this many characters (with its length): a flood of huge markers stays small."""
FLUSH_SECS = 1.0
"""Bins are flushed at least this often, trial or not."""


class JournalError(Exception):
    """A journal that cannot be read (one line, naming the file)."""


def journal_path(nwb: str | os.PathLike[str]) -> Path:
    """The journal of the NWB at ``nwb``: ``<nwb>.journal`` beside it."""
    path = Path(nwb)
    return path.with_name(path.name + LIVE_JOURNAL_SUFFIX)


class Journal:
    """The journal being written (module docstring). A write that fails (a full disk) stops the journal:
    ``error`` says why, and the session goes on."""

    def __init__(self, path: Path, *, window_secs: float, target_labels: tuple[str, ...], description: str) -> None:
        self.path = path
        self.error: str | None = None
        self._file: IO[str] | None = None
        self._flushed = time.monotonic()
        header = {
            "format": FORMAT,
            "version": VERSION,
            "window_secs": window_secs,
            "target_labels": list(target_labels),
            "description": description,
        }
        try:
            self._file = open(path, "x", encoding="utf-8")  # noqa: SIM115 (closed in close)
        except OSError as error:
            self.error = f"cannot create {path} ({error.strerror or error})"
            return
        self._write(header)
        self.flush()

    def _write(self, record: dict[str, Any]) -> None:
        if self._file is None:
            return
        try:
            self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
        except (OSError, ValueError) as error:
            self._failed(error)

    def _failed(self, error: Exception) -> None:
        strerror = error.strerror if isinstance(error, OSError) else None
        self.error = f"cannot write {self.path} ({strerror or error})"
        file, self._file = self._file, None
        if file is not None:
            with contextlib.suppress(OSError):  # already failing: the first error is the one said
                file.close()

    def bins(self, timestamps: np.ndarray, counts: np.ndarray) -> None:
        if timestamps.size:
            self._write({"bins": {"t": timestamps.tolist(), "counts": counts.tolist()}})
        if time.monotonic() - self._flushed > FLUSH_SECS:
            self.flush()

    def marker(self, stamp: float, text: str | bytes) -> None:
        shown = text if isinstance(text, str) else text.decode("utf-8", errors="replace")
        self._write({"marker": shown[:MARKER_CHARS], "t": stamp, "chars": len(text)})

    def decided(self, *, go_secs: float, action: int, target: int | None, state: np.ndarray) -> None:
        """A decision, written and flushed before its action is pushed."""
        self._write({"decided": go_secs, "action": action, "target": target, "state": state.tolist()})
        self.flush()

    def learned(self, *, go_secs: float, target: int, reward: float, success: bool) -> None:
        self._write({"learned": go_secs, "target": target, "reward": reward, "success": success})
        self.flush()

    def skipped(self, item: SkippedTrial) -> None:
        go = None if math.isnan(item.go_secs) else item.go_secs
        self._write({"skipped": go, "target": item.target, "reason": item.reason})

    def flush(self) -> None:
        if self._file is None:
            return
        try:
            self._file.flush()
        except OSError as error:
            self._failed(error)
        self._flushed = time.monotonic()

    def close(self, *, remove: bool) -> None:
        """Close it; ``remove``: the session's NWB is written, the journal is not needed any more."""
        self.flush()
        if self._file is not None:
            try:
                self._file.close()
            except OSError as error:
                self._failed(error)
            self._file = None
        if remove:
            self.path.unlink(missing_ok=True)


@dataclass(frozen=True)
class JournalTrial:
    """A whole trial of the journal: what ``write_live_nwb`` needs of a decided trial."""

    go_secs: float
    state: np.ndarray
    target: int
    action: int
    reward: float
    success: bool


@dataclass
class JournalSession:
    """What a journal holds, read back."""

    window_secs: float
    target_labels: tuple[str, ...]
    description: str
    timestamps: np.ndarray
    counts: np.ndarray
    trials: list[JournalTrial] = field(default_factory=list)
    skipped: list[SkippedTrial] = field(default_factory=list)
    torn: bool = False
    """The last line was cut by the kill (left out)."""


def _lines(path: Path) -> tuple[list[dict[str, Any]], bool]:
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as error:
        raise JournalError(f"cannot read {path} ({error.strerror or error})") from None
    lines = text.split("\n")
    torn = lines[-1] != ""  # a complete journal ends with a newline
    records = []
    for number, line in enumerate(lines[:-1], start=1):
        try:
            records.append(json.loads(line))
        except ValueError:
            raise JournalError(f"{path}: line {number} is not a journal record (the file is damaged)") from None
    return records, torn


def read_journal(path: str | os.PathLike[str]) -> JournalSession:
    """The journal at ``path``: its bins, its whole trials (a decision whose target was known, or whose reward
    came), its skipped trials."""
    source = Path(path)
    records, torn = _lines(source)
    if not records or records[0].get("format") != FORMAT:
        raise JournalError(f"{source}: not an rlbmi live journal")
    header = records[0]
    session = JournalSession(
        window_secs=float(header["window_secs"]),
        target_labels=tuple(header["target_labels"]),
        description=str(header.get("description", "rlbmi live session")),
        timestamps=np.empty(0),
        counts=np.empty((0, 0)),
        torn=torn,
    )
    times: list[list[float]] = []
    counts: list[list[list[float]]] = []
    pending: dict[str, Any] | None = None
    for record in records[1:]:
        if "bins" in record:
            times.append(record["bins"]["t"])
            counts.append(record["bins"]["counts"])
        elif "decided" in record:
            pending = record
            if record["target"] is not None:
                session.trials.append(_trial(record, record["target"]))
        elif "learned" in record and pending is not None and pending["target"] is None:
            session.trials.append(_trial(pending, record["target"], record["reward"], record["success"]))
            pending = None
        elif "skipped" in record:
            go = math.nan if record["skipped"] is None else float(record["skipped"])
            session.skipped.append(SkippedTrial(go, record["target"], str(record["reason"])))
    if times:
        session.timestamps = np.asarray([t for chunk in times for t in chunk], dtype=np.float64)
        session.counts = np.asarray([row for chunk in counts for row in chunk], dtype=np.float64)
    return session


def _trial(
    decided: dict[str, Any], target: int, reward: float | None = None, success: bool | None = None
) -> JournalTrial:
    action = int(decided["action"])
    if success is None:  # the go marker named the target: rewarded as the live loop (and a replay) rewards
        success = action == target
        reward = 1.0 if success else -1.0
    return JournalTrial(
        go_secs=float(decided["decided"]),
        state=np.asarray(decided["state"], dtype=np.float64),
        target=int(target),
        action=action,
        reward=float(reward if reward is not None else (1.0 if success else -1.0)),
        success=bool(success),
    )


def recover(journal: str | os.PathLike[str], nwb: str | os.PathLike[str]) -> tuple[Path, JournalSession]:
    """Write the NWB of a journal's session (every whole trial, as the live run decided it), then remove the
    journal. Raises ``JournalError`` for a journal that cannot be read, ``OSError`` where the NWB cannot be written
    (the journal is kept)."""
    from app.live.nwb import write_live_nwb

    session = read_journal(journal)
    path = write_live_nwb(
        nwb,
        timestamps=session.timestamps,
        counts=session.counts if session.counts.size else np.empty((0, 0)),
        go_secs=[t.go_secs for t in session.trials],
        trials=session.trials,
        target_labels=session.target_labels,
        window_secs=session.window_secs,
        skipped=session.skipped,
        description=f"{session.description} (recovered from its journal)",
    )
    Path(journal).unlink(missing_ok=True)
    return path, session
