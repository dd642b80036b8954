"""The metrics table: one CSV row per trial, the columns named in the README (declared in ``app.experiment.table``).

Written once per run, whole and atomically, by ``write_metrics`` when the session has ended.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.analysis.attribution import attribute_session
from app.experiment import table
from app.experiment.outputs import atomic_text
from app.experiment.records import Session, TrialRecord
from app.experiment.verdicts import form_pair


# ---------------------------------------------------------------- metrics
def metrics_columns(action_names: tuple[str, ...], *, recorded: bool = False) -> list[str]:
    """The table's columns (``app.experiment.table.COLUMNS``); ``recorded`` adds ``recorded_success`` (a replay of a
    file with outcomes)."""
    return table.column_names(action_names, recorded=recorded)


def metrics_row(
    record: TrialRecord,
    action_names: tuple[str, ...],
    *,
    recorded: bool = False,
    attribution: table.Attributions = table.NO_ATTRIBUTION,
) -> list[str]:
    """One row's cells (``app.experiment.table.text_row``); ``attribution`` = (hindsight, causal)
    ``TrialAttribution`` of a failed trial (``app.analysis.attribution``; None: a success, or a form not computed),
    whose verdict and p_user the row's attribution cells hold (``app.experiment.verdicts``)."""
    return table.text_row(record, action_names, recorded=recorded, attribution=attribution)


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
            metrics_row(record, action_names, recorded=recorded, attribution=form_pair(attribution, record.trial))
            for record in records
        )
