"""The table of a session's series (the paper's Fig. 2 and the learning views): one row per series, from which their
static styles, their per-trial values, the series views' contents and the reading guide are generated.

A ``SeriesRow`` names its entity path, the view that shows it (``SERIES_VIEWS``), its style (a ``SeriesLines`` or
``SeriesPoints``, whose name is the plot legend's text) and the value it takes at each trial. Adding a series is
adding a row.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from app.experiment.records import AttributionSnapshot, TrialRecord
from app.viz import styles
from app.viz.layers import LegendContext
from app.viz.paths import part

MOVING_WINDOW_TRIALS = 20
"""The window of the moving averages drawn beside the raw success and TD error (past ~100 trials the raw values
become solid bands)."""
LAPSE_OFFSET = 1.12
"""Lapses are drawn at +-1.12 on the success view: above (or below) the trial's +1 / -1 dot, never under it."""


@dataclass
class SeriesState:
    """What the series remember between trials."""

    successes: int = 0
    recent_success: deque = field(default_factory=lambda: deque(maxlen=MOVING_WINDOW_TRIALS))
    recent_td: deque = field(default_factory=lambda: deque(maxlen=MOVING_WINDOW_TRIALS))

    def update(self, record: TrialRecord) -> None:
        self.successes += int(record.success)
        self.recent_success.append(float(record.success))
        self.recent_td.append(float(record.td_error))


@dataclass(frozen=True)
class SeriesInput:
    """One trial's inputs to every series."""

    record: TrialRecord
    state: SeriesState
    attribution: AttributionSnapshot | None
    scenario_event: bool
    agreement: float | None


Value = Callable[[SeriesInput, int], float | None]


@dataclass(frozen=True)
class SeriesView:
    name: str
    """The view's title: what the y axis shows against the trial (x)."""
    y_range: tuple[float, float] | None = None
    """A fixed y range (rates in [0, 1], the success index in +-1), None: automatic."""
    legend_corner: str = "LeftTop"
    """Where its plot legend sits: the corner its data leaves most free."""
    legend_visible: bool = True
    """False where the lines are the targets' colours of the Legend view: a plot legend of 8 actions was cut after
    3 rows in the view's height and covered the lines."""


SERIES_VIEWS: dict[str, SeriesView] = {
    "success": SeriesView("Success (y: +1 / -1) and success rate (y: 0-1) by trial", (-1.3, 1.3), "RightBottom"),
    "td_error": SeriesView("TD error (y) by trial", None, "LeftBottom"),
    "q": SeriesView("Q of the decoded state (y) by trial", None, "LeftBottom"),
    "q_all": SeriesView(
        "Q of the decoded state per action (y) by trial; colours: the targets' (Legend)", None, legend_visible=False
    ),
    "performance": SeriesView("Separability, decoder success (y: 0-1) by trial", (0.0, 1.05), "RightBottom"),
    "failures": SeriesView("Failures so far (y: count) by who failed, by trial"),
    "agreement": SeriesView("Agreement of the policy plane (y: 0-1) by trial", (0.0, 1.05), "RightBottom"),
    "kernel_size": SeriesView("Kernel size h (y) by trial"),
    "n_centers": SeriesView("Dictionary size (y: centres) by trial"),
}
"""The series views, by key; the blueprint lays them out."""


@dataclass(frozen=True)
class SeriesRow:
    path: str
    """Entity path; ``{action}`` is replaced by each action's escaped name."""
    view: str
    """Key of the ``SERIES_VIEWS`` view that shows it."""
    style: Callable[[LegendContext, int], Any]
    """The static ``SeriesLines`` / ``SeriesPoints`` (its name is the plot legend's text), per action k."""
    value: Value
    """Its value at a trial (None: nothing logged at that trial)."""
    guide: str = ""
    when: Callable[[LegendContext], bool] = field(default=lambda ctx: True)

    def paths(self, ctx: LegendContext) -> list[str]:
        if "{action}" not in self.path:
            return [self.path]
        return [self.path.format(action=part(name)) for name in ctx.action_names]


def _points(color: styles.RGB, name: str, marker: str, size: float) -> Callable[[LegendContext, int], Any]:
    return lambda ctx, k: rr.SeriesPoints(colors=[color], markers=[marker], marker_sizes=[size], names=[name])


def _line(color: styles.RGB, name: str, width: float = 1.0) -> Callable[[LegendContext, int], Any]:
    return lambda ctx, k: rr.SeriesLines(colors=[color], names=[name], widths=[width])


def _index(inp: SeriesInput) -> float:
    return 1.0 if inp.record.success else -1.0


def _recorded(inp: SeriesInput, k: int) -> float | None:
    recorded = inp.record.recorded_success
    return None if recorded is None else (1.0 if recorded else -1.0)


def _attr(field_of: Callable[[AttributionSnapshot], float]) -> Value:
    def value(inp: SeriesInput, k: int) -> float | None:
        return None if inp.attribution is None else float(field_of(inp.attribution))

    return value


def _q_pair(best_other: bool) -> Value:
    def value(inp: SeriesInput, k: int) -> float | None:
        q = np.asarray(inp.record.q, dtype=np.float64)
        if not best_other:
            return float(q[inp.record.action])
        others = np.delete(q, inp.record.action)
        return float(others.max()) if others.size else None

    return value


def _many(ctx: LegendContext) -> bool:
    return len(ctx.action_names) > 2


def _few(ctx: LegendContext) -> bool:
    return len(ctx.action_names) <= 2


def _reinforcement_kernel(inp: SeriesInput, k: int) -> float | None:
    return None if math.isnan(inp.record.kernel_size) else float(inp.record.kernel_size)


W = MOVING_WINDOW_TRIALS

SERIES_ROWS: tuple[SeriesRow, ...] = (
    SeriesRow(
        "metrics/success",
        "success",
        _points(styles.SUCCESS_INDEX, "success index", "circle", 2.5),
        lambda inp, k: _index(inp),
        guide="success index (+1 reached / -1 missed, dots)",
    ),
    SeriesRow(
        "metrics/recorded_success",
        "success",
        _points(styles.RECORDED_OUTCOME, "recorded outcome", "cross", 4.0),
        _recorded,
        guide="a replay's recorded outcome (crosses)",
    ),
    SeriesRow(
        "metrics/lapse",
        "success",
        _points(styles.LABEL, "lapse (ground truth)", "asterisk", 4.0),
        lambda inp, k: _index(inp) * LAPSE_OFFSET if inp.record.lapse else None,
        guide=f"ground-truth lapses as asterisks just outside their trial's dot (at +-{LAPSE_OFFSET})",
    ),
    SeriesRow(
        "metrics/events/scenario",
        "success",
        _points(styles.EVENT, "session event", "diamond", 7.0),
        lambda inp, k: 0.0 if inp.scenario_event else None,
        guide="session events (a reorganization) as diamonds at their trial, also in the events log",
    ),
    SeriesRow(
        "metrics/success_rate",
        "success",
        _line(styles.SUCCESS_RATE, "running success rate", 2.0),
        lambda inp, k: inp.state.successes / inp.record.trial,
        guide="running success rate (line)",
    ),
    SeriesRow(
        "metrics/success_rate/moving",
        "success",
        _line(styles.MOVING, f"success rate, last {W} trials", 1.5),
        lambda inp, k: float(np.mean(inp.state.recent_success)),
        guide=f"the success rate over the last {W} trials",
    ),
    SeriesRow(
        "metrics/td_error",
        "td_error",
        _line(styles.TD_ERROR, "TD error"),
        lambda inp, k: float(inp.record.td_error),
        guide="TD error",
    ),
    SeriesRow(
        "metrics/td_error/moving",
        "td_error",
        _line(styles.MOVING, f"TD error, mean of the last {W} trials", 2.0),
        lambda inp, k: float(np.mean(inp.state.recent_td)),
        guide=f"its mean over the last {W} trials",
    ),
    SeriesRow(
        "metrics/q/{action}",
        "q",
        lambda ctx, k: rr.SeriesLines(colors=[ctx.colors[k]], names=[f"Q {ctx.action_names[k]}"]),
        lambda inp, k: float(inp.record.q[k]),
        guide="Q of the decoded state per action (two actions)",
        when=_few,
    ),
    SeriesRow(
        "metrics/q/{action}",
        "q_all",
        lambda ctx, k: rr.SeriesLines(colors=[ctx.colors[k]], names=[f"Q {ctx.action_names[k]}"]),
        lambda inp, k: float(inp.record.q[k]),
        when=_many,
    ),
    SeriesRow(
        "metrics/q_pair/decoded",
        "q",
        _line(styles.Q_DECODED, "Q of the decoded action", 1.5),
        _q_pair(False),
        guide="with more than two actions: Q of the decoded action and the best Q of the others (every action's Q "
        "in the tab behind)",
        when=_many,
    ),
    SeriesRow(
        "metrics/q_pair/best_other",
        "q",
        _line(styles.Q_BEST_OTHER, "best Q of the other actions", 1.5),
        _q_pair(True),
        when=_many,
    ),
    SeriesRow(
        "metrics/kernel_size",
        "kernel_size",
        _line(styles.KERNEL_SIZE, "kernel size h"),
        _reinforcement_kernel,
        guide="the kernel size h",
    ),
    SeriesRow(
        "metrics/n_centers",
        "n_centers",
        _line(styles.DICTIONARY_SIZE, "centres"),
        lambda inp, k: None if inp.record.n_centers is None else float(inp.record.n_centers),
        guide="the dictionary size",
    ),
    SeriesRow(
        "projection/agreement",
        "agreement",
        _line(styles.HIGHLIGHT, "agreement of the policy plane"),
        lambda inp, k: inp.agreement,
        guide="the policy plane's agreement with the decoder",
    ),
    SeriesRow(
        "attribution/failures/user",
        "failures",
        _line(styles.USER, "failures: the user's"),
        _attr(lambda a: a.user_failures),
        guide="failures so far called the user's, the decoder's and undetermined (the three add up to the failures)",
    ),
    SeriesRow(
        "attribution/failures/decoder",
        "failures",
        _line(styles.DECODER, "failures: the decoder's"),
        _attr(lambda a: a.decoder_failures),
    ),
    SeriesRow(
        "attribution/failures/undetermined",
        "failures",
        _line(styles.UNCERTAIN, "failures: undetermined"),
        _attr(lambda a: a.undetermined_failures),
    ),
    SeriesRow(
        "attribution/performance/separability",
        "performance",
        _line(styles.SEPARABILITY, "subject: separability (CV accuracy)"),
        _attr(lambda a: a.separability),
        guide="the subject's separability against the decoder's success when separable",
    ),
    SeriesRow(
        "attribution/performance/decoder_success",
        "performance",
        _line(styles.DECODER_SUCCESS, "decoder: success when separable"),
        _attr(lambda a: a.decoder_success),
    ),
)
"""Every series of a session's recording."""


def rows_for(ctx: LegendContext) -> list[SeriesRow]:
    return [row for row in SERIES_ROWS if row.when(ctx)]


def log_series_styles(rec: rr.RecordingStream, ctx: LegendContext) -> None:
    """Every series' style, statically."""
    for row in rows_for(ctx):
        for k, path in enumerate(row.paths(ctx)):
            rec.log(path, row.style(ctx, k), static=True)


def log_series_values(rec: rr.RecordingStream, ctx: LegendContext, inp: SeriesInput) -> None:
    """Every series' value at the current trial (the stream's time is set)."""
    for row in rows_for(ctx):
        for k, path in enumerate(row.paths(ctx)):
            value = row.value(inp, k)
            if value is not None and math.isfinite(value):
                rec.log(path, rr.Scalars(value))


def view_paths(ctx: LegendContext, view: str) -> list[str]:
    """The entity paths of a series view's contents."""
    return [f"+ {path}" for row in rows_for(ctx) if row.view == view for path in row.paths(ctx)]


def guide_line() -> str:
    """The reading guide's sentence on the series."""
    texts = [row.guide for row in SERIES_ROWS if row.guide]
    return (
        "**Series** (Fig. 2 and the learning views; each view names its y axis and has its legend): "
        + "; ".join(texts)
        + "."
    )
