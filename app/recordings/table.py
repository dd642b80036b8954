"""CSV recordings (UTF-8, comma-separated, one header row, one row per trial in session order): rates as given.

Layout. A target column (``target`` unless ``TableOptions.target_column`` says otherwise), optionally an outcome
column (``outcome_column``; by default ``outcome``, else ``success``, else none), optionally a ``trial`` column (a
label for the reader, ignored), and every other column is a unit, in header order, named by its header: its cells
are firing rates in Hz. For example::

    trial,target,outcome,unit_0,unit_1,unit_2
    1,A,success,12.5,3.0,0.5
    2,B,failure,4.0,11.5,2.0

(Named ``table`` so that it does not shadow the standard library's ``csv``, which it uses.)
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.recordings.session import (
    RecordedSession,
    RecordingError,
    check_rates,
    encode_targets,
    make_session,
    one_line,
    parse_outcomes,
    pick_outcome_column,
)

__all__ = ["TRIAL_COLUMN", "TableOptions", "read_csv"]


@dataclass(frozen=True)
class TableOptions:
    """Which columns of a CSV file hold the targets and the outcomes."""

    target_column: str = "target"
    """The target column."""
    outcome_column: str | None = None
    """The outcome column; None looks for ``OUTCOME_COLUMNS`` and takes none if absent."""


TRIAL_COLUMN = "trial"
"""A column of trial labels, not a unit (ignored)."""


def read_csv(source: Path, options: TableOptions, *, labels: tuple[str, ...] | None) -> RecordedSession:
    """The session of a CSV file (module docstring). ``labels``: the targets' action order, None: sorted."""
    target_column, outcome_column = options.target_column, options.outcome_column
    try:
        with open(source, newline="", encoding="utf-8-sig") as handle:
            rows = [(number, row) for number, row in enumerate(csv.reader(handle), start=1) if row]
    except UnicodeDecodeError:
        raise RecordingError(f"{source}: not UTF-8 text") from None
    except (OSError, csv.Error) as error:
        raise RecordingError(f"{source}: cannot be read as CSV ({one_line(error)})") from None
    if not rows:
        raise RecordingError(f"{source}: the file has no header row")
    header = [name.strip() for name in rows[0][1]]
    duplicated = sorted({name for name in header if header.count(name) > 1})
    if duplicated:
        raise RecordingError(f"{source}: the column {duplicated[0]!r} appears more than once in the header")
    if target_column not in header:
        raise RecordingError(f"{source}: no target column {target_column!r} (columns: {', '.join(header)})")
    outcome_name = pick_outcome_column(source, tuple(header), outcome_column, what="header")
    reserved = {target_column, outcome_name, TRIAL_COLUMN}
    unit_names = tuple(name for name in header if name not in reserved)
    if not unit_names:
        raise RecordingError(f"{source}: no unit columns (columns: {', '.join(header)})")
    data = rows[1:]
    if not data:
        raise RecordingError(f"{source}: no trials (only a header)")
    for line, row in data:
        if len(row) != len(header):
            raise RecordingError(f"{source}: line {line} has {len(row)} cells, the header has {len(header)}")
    lines = [line for line, _ in data]
    unit_index = [header.index(name) for name in unit_names]
    states = np.empty((len(data), len(unit_names)), dtype=np.float64)
    for k, (line, row) in enumerate(data):
        for u, i in enumerate(unit_index):
            cell = row[i].strip()
            try:
                states[k, u] = float(cell)
            except ValueError:
                raise RecordingError(
                    f"{source}: trial {k + 1} (line {line}) has {cell!r} for {unit_names[u]}, not a rate in Hz"
                ) from None
    check_rates(source, states, unit_names, row_name=lambda k: f"trial {k + 1} (line {lines[k]})")
    target_index = header.index(target_column)
    targets, target_labels = encode_targets(
        source, np.array([row[target_index] for _, row in data]), target_column, labels
    )
    outcomes = None
    if outcome_name is not None:
        outcome_index = header.index(outcome_name)
        outcomes = parse_outcomes(source, np.array([row[outcome_index] for _, row in data]), outcome_name)
    return make_session(
        states=states,
        targets=targets,
        target_labels=target_labels,
        outcomes=outcomes,
        unit_names=unit_names,
        go_cue_times=None,
        source=source,
        fmt="csv",
    )
