"""The metrics table: one CSV row per trial, the columns named in the README.

Written once per run, whole and atomically, by ``write_metrics`` when the session has ended.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from app.analysis.attribution import attribute_session
from app.experiment.outputs import atomic_text
from app.experiment.records import NO_GROUND_TRUTH, Session, TrialRecord


# ---------------------------------------------------------------- metrics
def metrics_columns(action_names: tuple[str, ...], *, recorded: bool = False) -> list[str]:
    """The table's columns; ``recorded`` adds ``recorded_success`` (a replay of a file with outcomes)."""
    return [
        "trial",
        "target",
        "action",
        "reward",
        "success",
        "td_error",
        *(f"q_{name}" for name in action_names),
        "kernel_size",
        "n_centers",
        "lapse",
        "lapse_kind",
        "steps",
        "attribution",
        "attribution_causal",
        *(["recorded_success"] if recorded else []),
    ]


def _number(value: float) -> str:
    # repr is exact and deterministic, so the same run gives a byte-identical table; NaN is an empty cell.
    return "" if math.isnan(value) else repr(float(value))


def _numbers(values: Iterable[float]) -> list[str]:
    """``_number`` of each value, in one pass (a float's repr is "nan" exactly when it is NaN): a row's numbers
    without a Python call per number, over the 5 x 10^4 of a long session's table."""
    return ["" if text == "nan" else text for text in map(repr, map(float, values))]


def metrics_row(
    record: TrialRecord,
    action_names: tuple[str, ...],
    *,
    recorded: bool = False,
    attribution: tuple[str, str] = ("", ""),
) -> list[str]:
    """One row; ``attribution`` = (hindsight, causal) labels of a failed trial (``app.analysis.attribution``), else
    empty."""
    known = record.lapse_kind != NO_GROUND_TRUTH
    reward, td_error, *q, kernel_size = _numbers((record.reward, record.td_error, *record.q, record.kernel_size))
    row = [
        str(record.trial),
        action_names[record.target],
        action_names[record.action],
        reward,
        str(int(record.success)),
        td_error,
        *q,
        kernel_size,
        "" if record.n_centers is None else str(record.n_centers),
        str(int(record.lapse)) if known else "",
        record.lapse_kind,
        str(record.steps),
        *attribution,
    ]
    if recorded:
        recorded_success = record.recorded_success
        row.append("" if recorded_success is None else str(int(recorded_success)))
    return row


def write_metrics(session: Session, path: Path, *, attribution: Any = None) -> None:
    """The table of a finished session (``write_table``); ``attribution`` defaults to one computed here."""
    cells = attribution if attribution is not None else attribute_session(session)
    recorded = any(t.recorded_success is not None for t in session.trials)
    write_table(path, session.trials, session.action_names, attribution=cells, recorded=recorded)


def write_table(
    path: Path,
    records: Sequence[TrialRecord],
    action_names: tuple[str, ...],
    *,
    attribution: Any,
    recorded: bool = False,
) -> None:
    """The whole table at once, written to a temporary file beside ``path`` and renamed over it only when complete
    (``app.experiment.outputs``): a reader never sees half a table, and a failed write keeps the old file.

    ``attribution``: an ``app.analysis.attribution.SessionAttribution``; one whose hindsight form was skipped leaves
    the hindsight cells empty. Raises ``OutputError`` (one line naming the file) when the file cannot be written,
    e.g. on a full disk.
    """
    with atomic_text(path, what="the metrics table") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(metrics_columns(action_names, recorded=recorded))
        writer.writerows(
            metrics_row(record, action_names, recorded=recorded, attribution=attribution.cells(record.trial))
            for record in records
        )
