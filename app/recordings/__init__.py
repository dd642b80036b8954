"""Recorded sessions: read a lab's file (NWB, NPZ, CSV or MAT) into the states and targets a replay needs.

A recording brings, per trial, a neural state and the target the subject was asked to reach, and optionally the
outcome of the trial as the session was run. ``load_recording`` picks the reader from the file's extension
(case-insensitive) through ``READERS``, one row per format, each format in its own module with its layout in the
module's docstring and its options in a small frozen dataclass:

- ``.nwb``: ``app.recordings.nwb`` (pynwb), ``NWBOptions``: spike times counted over a window after each go cue;
- ``.npz``: ``app.recordings.npz``, no options: the states as given;
- ``.csv``: ``app.recordings.table``, ``TableOptions``: one row per trial, one column per unit;
- ``.mat``: ``app.recordings.mat`` (scipy or h5py), ``MATOptions``: a matrix, or a ``trial(n, k).spikes`` struct.

``ReadOptions`` holds the options of every format, so a command line can build them once (``app.cli.recording_args``)
and read whichever file it is given; each reader is handed its own. Checks shared by all formats (rates, target
labels and their action order, outcomes) and the ``RecordedSession`` they make are in ``app.recordings.session``;
every problem with a file is one ``RecordingError`` line naming the file. ``app.recordings.examples`` makes example
data. Reading imports neither ``decoder`` nor ``sim`` (nor torch, gymnasium or pybullet): only numpy, and the
format's own library when a file of that format is read.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

from app.recordings.mat import MATOptions, read_mat
from app.recordings.npz import read_npz
from app.recordings.nwb import DEFAULT_WINDOW_SECS, NWBOptions, firing_rates, read_nwb, unfinished_live_session
from app.recordings.session import OUTCOME_COLUMNS, RecordedSession, RecordingError, check_labels
from app.recordings.table import TableOptions, read_csv

__all__ = [
    "DEFAULT_WINDOW_SECS",
    "FORMATS",
    "OUTCOME_COLUMNS",
    "READERS",
    "MATOptions",
    "NWBOptions",
    "ReadOptions",
    "Reader",
    "RecordedSession",
    "RecordingError",
    "TableOptions",
    "firing_rates",
    "load_recording",
]


@dataclass(frozen=True)
class ReadOptions:
    """How to read a recording of any format: each format's own options, and the targets' action order."""

    nwb: NWBOptions = field(default_factory=NWBOptions)
    """NWB files."""
    table: TableOptions = field(default_factory=TableOptions)
    """CSV files."""
    mat: MATOptions = field(default_factory=MATOptions)
    """MAT files."""
    target_labels: tuple[str, ...] | None = None
    """The targets and their action order; every recorded target must be one of them. None: the file's own
    (an NWB file's ``target_labels``), else the sorted distinct recorded targets."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "target_labels", check_labels(self.target_labels))


@dataclass(frozen=True)
class Reader:
    """One row of ``READERS``: a format's name and how to read it with its part of the options."""

    name: str
    """"nwb", "npz", "csv" or "mat": ``RecordedSession.format``."""
    read: Callable[[Path, ReadOptions], RecordedSession]
    """Read and validate the file (its format's options taken from the ``ReadOptions``)."""


READERS: dict[str, Reader] = {
    ".nwb": Reader("nwb", lambda source, options: read_nwb(source, options.nwb, labels=options.target_labels)),
    ".npz": Reader("npz", lambda source, options: read_npz(source, labels=options.target_labels)),
    ".csv": Reader("csv", lambda source, options: read_csv(source, options.table, labels=options.target_labels)),
    ".mat": Reader("mat", lambda source, options: read_mat(source, options.mat, labels=options.target_labels)),
}
"""File extension (lower case) -> its reader. Adding a format: its module and one row here."""

FORMATS: dict[str, str] = {extension: reader.name for extension, reader in READERS.items()}
"""File extension -> format name."""


def load_recording(path: str | PathLike[str], options: ReadOptions | None = None) -> RecordedSession:
    """Read and validate a recorded session; the extension picks the reader (``READERS``), which gets its options.

    ``options``: every format's options (None: the defaults, ``ReadOptions()``). Raises ``RecordingError`` for any
    problem with the file. Writes nothing.
    """
    options = options if options is not None else ReadOptions()
    source = Path(path)
    if not source.exists():
        unfinished = unfinished_live_session(source)  # a killed live session: its journal names rlbmi recover
        raise RecordingError(f"recording {source} does not exist" + (f": {unfinished}" if unfinished else ""))
    if source.is_dir():
        raise RecordingError(f"recording {source} is a folder, not a file")
    reader = READERS.get(source.suffix.lower())
    if reader is None:
        expected = ", ".join(READERS)
        raise RecordingError(f"recording {source} has an unknown extension {source.suffix!r}; expected {expected}")
    if source.stat().st_size == 0:
        raise RecordingError(f"{source}: the file is empty")
    return reader.read(source, options)
