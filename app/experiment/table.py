"""The per-trial table's one schema: every column of the metrics table (README), declared once.

A ``Column`` names a column (``q_{action}`` stands for one column per action), says what its cells hold (its
``Kind``: a whole number, a number, a 0/1 flag or text), how its value is read from a ``TrialRecord`` and the
trial's attribution cells, whether a cell may be empty, and whether the column is optional (present only in a
table of recorded trials). From these declarations come the CSV table of ``rlbmi run --metrics``
(``app.experiment.metrics``), the typed rows and Arrow types of a study's ``trials.parquet`` (``app.study``) and
the report's reader of a CSV table (``app.viz.report.read_metrics``), so the four cannot drift apart.

A cell is written as text exactly and deterministically (a float as its ``repr``, so the same run gives a
byte-identical table), and typed as ``None`` where the text cell is empty (a NaN, an unknown lapse, no
attribution). Arrow types are named here and made only when asked for, so that writing a CSV table does not
import pyarrow.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from app.analysis.attribution import TrialAttribution
from app.experiment.records import NO_GROUND_TRUTH, TrialRecord
from app.experiment.verdicts import verdict_of

ACTION = "{action}"
"""The placeholder of a per-action column's name (``q_{action}``)."""


class CellError(ValueError):
    """A CSV cell that is not what its column holds: the reason, e.g. ``'yes' is not 0 or 1``."""


def _float_cell(value: Any) -> str:
    # repr is exact and deterministic; NaN (and None) is an empty cell.
    return "" if value is None or math.isnan(value) else repr(float(value))


def _float_cells(values: Iterable[Any]) -> list[str]:
    # A float's repr is "nan" exactly when it is NaN: one pass over a row's numbers without a call per number.
    return ["" if text == "nan" else text for text in map(repr, map(float, values))]


def _float_value(value: Any) -> float | None:
    return None if value is None or math.isnan(value) else float(value)


def _flag(text: str) -> bool:
    if text not in ("0", "1"):
        raise ValueError(text)
    return text == "1"


@dataclass(frozen=True)
class Kind:
    """What a column's cells hold: how a value is written as a CSV cell and typed, and how a cell is read back."""

    noun: str
    """What a cell must be, for error messages ("a whole number", "0 or 1")."""
    arrow: str
    """The Arrow type's name in pyarrow (``pa.int64``): ``arrow_type`` makes it."""
    cell: Callable[[Any], str]
    """The CSV text of a value (None: an empty cell)."""
    value: Callable[[Any], Any]
    """The typed value (the Parquet cell) of a value: None where the CSV cell is empty."""
    parse: Callable[[str], Any]
    """The value of a non-empty CSV cell; raises ``ValueError`` when the text is not one."""
    empty: Any = None
    """The value read from an empty CSV cell."""

    def cells(self, values: Iterable[Any]) -> list[str]:
        """``cell`` of each value (a per-action column's cells)."""
        return _float_cells(values) if self is FLOAT else [self.cell(v) for v in values]

    def arrow_type(self) -> Any:
        """The ``pyarrow.DataType`` of the column (pyarrow imported here, only when asked for)."""
        import pyarrow as pa

        return getattr(pa, self.arrow)()


INT = Kind(
    noun="a whole number",
    arrow="int64",
    cell=lambda v: "" if v is None else str(int(v)),
    value=lambda v: None if v is None else int(v),
    parse=int,
)
FLOAT = Kind(noun="a number", arrow="float64", cell=_float_cell, value=_float_value, parse=float, empty=math.nan)
FLAG = Kind(
    noun="0 or 1",
    arrow="bool_",
    cell=lambda v: "" if v is None else str(int(v)),
    value=lambda v: None if v is None else bool(v),
    parse=_flag,
)
TEXT = Kind(
    noun="text",
    arrow="string",
    cell=lambda v: "" if v is None else str(v),
    value=lambda v: None if v is None or v == "" else str(v),
    parse=str,
    empty="",
)

Attributions = tuple[TrialAttribution | None, TrialAttribution | None]
"""A trial's (hindsight, causal) attribution; None for a success or a form that was not computed."""
NO_ATTRIBUTION: Attributions = (None, None)

Reader = Callable[[TrialRecord, Sequence[str], Attributions], Any]
"""How a column's value is read: (record, action names, (hindsight, causal) attribution) -> value (a per-action
column: one value per action). The attribution columns read it through ``app.experiment.verdicts.verdict_of``, the
one verdict the recording, the report and compare also print."""


@dataclass(frozen=True)
class Column:
    """One column of the per-trial table (or one per action, when ``name`` holds ``{action}``)."""

    name: str
    """The column's name; ``q_{action}`` is one column per action name, in the actions' order."""
    kind: Kind
    """What its cells hold."""
    read: Reader
    """Its value of a trial (None where the cell is empty)."""
    doc: str
    """What it holds, in the README's words."""
    empty: bool = True
    """Whether a cell may be empty (a NaN, an unknown value); a cell of a column that may not be is an error."""
    optional: bool = False
    """Present only in a table of recorded trials (``recorded=True``: a replay of a file with outcomes)."""

    @property
    def per_action(self) -> bool:
        return ACTION in self.name

    def names(self, action_names: Sequence[str]) -> list[str]:
        """The column's name, or its names, one per action."""
        return [self.name.replace(ACTION, a) for a in action_names] if self.per_action else [self.name]

    def action(self, name: str) -> str | None:
        """The action whose column ``name`` is, when it is one of this per-action column's; else None."""
        if not self.per_action:
            return None
        head, tail = self.name.split(ACTION)
        fits = name.startswith(head) and name.endswith(tail) and len(name) > len(head) + len(tail)
        return name[len(head) : len(name) - len(tail)] if fits else None

    def parse(self, text: str) -> Any:
        """The value of a CSV cell; raises ``CellError`` naming the cell's text and what it should be."""
        if text == "":
            if self.empty:
                return self.kind.empty
        else:
            try:
                return self.kind.parse(text)
            except ValueError:
                pass
        raise CellError(f"{text!r} is not {self.kind.noun}")


def _known(record: TrialRecord) -> bool:
    return record.lapse_kind != NO_GROUND_TRUTH


COLUMNS: tuple[Column, ...] = (
    Column("trial", INT, lambda r, n, c: r.trial, "trial number, from 1", empty=False),
    Column("target", TEXT, lambda r, n, c: n[r.target], "the assigned target (its action's name)", empty=False),
    Column("action", TEXT, lambda r, n, c: n[r.action], "the decoded action", empty=False),
    Column("reward", FLOAT, lambda r, n, c: r.reward, "reward of the trial's last step (+1 / -1)", empty=False),
    Column("success", FLAG, lambda r, n, c: r.success, "1 when the arm reached the target", empty=False),
    Column("td_error", FLOAT, lambda r, n, c: r.td_error, "TD error of the trial's last step"),
    Column(
        f"q_{ACTION}", FLOAT, lambda r, n, c: r.q, "Q value of each action for the decoded state, before the update"
    ),
    Column("kernel_size", FLOAT, lambda r, n, c: r.kernel_size, "the decoder's kernel size after the update"),
    Column("n_centers", INT, lambda r, n, c: r.n_centers, "its dictionary size (empty: a decoder without centres)"),
    Column("lapse", FLAG, lambda r, n, c: r.lapse if _known(r) else None, "ground truth (empty: none known)"),
    Column("lapse_kind", TEXT, lambda r, n, c: r.lapse_kind, "none, wrong_target or baseline (empty: none known)"),
    Column("steps", INT, lambda r, n, c: r.steps, "steps the trial took", empty=False),
    Column(
        "attribution",
        TEXT,
        lambda r, n, c: verdict_of(c[0]).word,
        "who failed, in hindsight: user, decoder or undetermined (empty: success)",
    ),
    Column(
        "attribution_causal",
        TEXT,
        lambda r, n, c: verdict_of(c[1]).word,
        "who failed, as known at the trial: user, decoder or undetermined (empty: success)",
    ),
    Column(
        "p_user",
        FLOAT,
        lambda r, n, c: verdict_of(c[0]).p_user,
        "posterior that the failure is the user's, in hindsight (empty: success, or not computed)",
    ),
    Column(
        "p_user_causal",
        FLOAT,
        lambda r, n, c: verdict_of(c[1]).p_user,
        "the same posterior, as known at the trial (empty: success, or not computed)",
    ),
    Column(
        "recorded_success",
        FLAG,
        lambda r, n, c: r.recorded_success,
        "the outcome the trial had when it was recorded",
        optional=True,
    ),
)
"""The table's columns, in order (the README's metrics table)."""

COLUMN = {column.name: column for column in COLUMNS}
"""Each column by its name (``q_{action}`` for the per-action one)."""

OPTIONAL = frozenset(column.name for column in COLUMNS if column.optional)
"""The names of the optional columns (present in a table of recorded trials)."""


def table_columns(*, recorded: bool = False) -> tuple[Column, ...]:
    """The columns of a table: the optional ones only when ``recorded``."""
    return tuple(c for c in COLUMNS if recorded or not c.optional)


def column_names(action_names: Sequence[str], *, recorded: bool = False) -> list[str]:
    """The table's header: every column's name, the per-action one expanded."""
    return [name for column in table_columns(recorded=recorded) for name in column.names(action_names)]


def text_row(
    record: TrialRecord,
    action_names: Sequence[str],
    *,
    recorded: bool = False,
    attribution: Attributions = NO_ATTRIBUTION,
) -> list[str]:
    """A trial's CSV cells, in the header's order."""
    row: list[str] = []
    for column in table_columns(recorded=recorded):
        value = column.read(record, action_names, attribution)
        if column.per_action:
            row.extend(column.kind.cells(value))
        else:
            row.append(column.kind.cell(value))
    return row


def typed_row(
    record: TrialRecord,
    action_names: Sequence[str],
    *,
    recorded: bool = False,
    attribution: Attributions = NO_ATTRIBUTION,
) -> dict[str, Any]:
    """A trial's typed cells by column name (numbers as numbers, flags as booleans, empty cells as None)."""
    row: dict[str, Any] = {}
    for column in table_columns(recorded=recorded):
        value = column.read(record, action_names, attribution)
        if column.per_action:
            row.update(zip(column.names(action_names), map(column.kind.value, value), strict=True))
        else:
            row[column.name] = column.kind.value(value)
    return row


_FIRST_PER_ACTION = next(c for c in COLUMNS if c.per_action)


def actions_of(names: Iterable[str]) -> dict[str, str]:
    """The per-action columns (``q_<action>``) among the column ``names``, in their order: name -> action."""
    return {name: action for name in names if (action := _FIRST_PER_ACTION.action(name)) is not None}


def has_optional(names: Iterable[str]) -> bool:
    """Whether the column ``names`` hold the optional columns (a table of recorded trials)."""
    return any(name in OPTIONAL for name in names)


def arrow_fields(action_names: Sequence[str], *, recorded: bool = False) -> list[tuple[str, Any]]:
    """(name, ``pyarrow.DataType``) of each column of the table, the per-action one expanded."""
    return [
        (name, column.kind.arrow_type())
        for column in table_columns(recorded=recorded)
        for name in column.names(action_names)
    ]
