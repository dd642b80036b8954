"""The Rerun picture of a multi-epoch replay: learning curves on an ``epoch`` timeline beside the trial views.

Timelines: ``trial`` (the drawn run's learning step, continuous over the runs when every run is drawn),
``epoch`` and ``run`` (sequences, from 1), set on every entity logged per trial or per epoch.

Entities beside those of ``app.viz.recording`` (which draws the trials frame by frame):

- ``epochs/success/<split>/run_<r>``: success per epoch of run r, ``split`` = train or test (Fig. 2 per epoch);
- ``epochs/success/<split>/mean``, ``.../min``, ``.../max``: over the runs, logged at the end on ``epoch``.

Fig. 3 (Q per action, policy) is logged at the last trial of every epoch of a drawn run.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from app.analysis.projection import AnalysisFrame
from app.viz.blueprint import build_blueprint
from app.viz.paths import TRIAL
from app.viz.recording import SessionRecorder

EPOCH = "epoch"
RUN = "run"
_SPLIT_COLORS = {"train": (40, 90, 200), "test": (220, 110, 20)}


def _run_color(color: tuple[int, int, int]) -> tuple[int, int, int, int]:
    """Every run in the split's colour, translucent: the runs read as a band around their mean."""
    return (*color, 90)


def _tint(color: tuple[int, int, int]) -> tuple[int, int, int]:
    """The split's colour halfway to white: min and max over runs."""
    return tuple((c + 255) // 2 for c in color)  # type: ignore[return-value]


def epoch_blueprint(action_names: Sequence[str]) -> rrb.Blueprint:
    """The replay layout of ``build_blueprint`` in one tab, the learning curves in another (shown first)."""
    base = build_blueprint(action_names, arm=False)
    curves = rrb.Vertical(
        rrb.TimeSeriesView(name="Success per epoch: train", origin="epochs/success/train"),
        rrb.TimeSeriesView(name="Success per epoch: held-out test", origin="epochs/success/test"),
        name="Learning curves",
    )
    return rrb.Blueprint(
        rrb.Tabs(curves, rrb.Horizontal(base.root_container, name="Trials (drawn run)")),
        rrb.TimePanel(timeline=EPOCH, expanded=False),
        rrb.BlueprintPanel(expanded=False),
        rrb.SelectionPanel(expanded=False),
        collapse_panels=False,
    )


class EpochRecorder:
    """Logs a multi-epoch replay to a recording stream: the drawn trials and every run's learning curves."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        action_names: Sequence[str],
        target_labels: Sequence[str],
        description: str,
    ) -> None:
        self.rec = rec
        self.trials = SessionRecorder(
            rec, action_names=action_names, target_labels=target_labels, arm=None, description=description
        )
        self._styled: set[str] = set()
        if rec.is_enabled():
            for split, color in _SPLIT_COLORS.items():
                self._style(f"epochs/success/{split}/mean", color, f"{split}: mean over runs", 3.0)
                for stat in ("min", "max"):
                    self._style(f"epochs/success/{split}/{stat}", _tint(color), f"{split}: {stat} over runs", 1.5)

    def _style(self, path: str, color: tuple[int, ...], name: str, width: float) -> None:
        if path not in self._styled:
            self.rec.log(path, rr.SeriesLines(colors=[color], names=[name], widths=[width]), static=True)
            self._styled.add(path)

    def _times(self, *, run: int, epoch: int, trial: int) -> None:
        self.rec.set_time(RUN, sequence=run)
        self.rec.set_time(EPOCH, sequence=epoch)
        self.rec.set_time(TRIAL, sequence=trial)

    def log_trial(self, record: Any, frame: AnalysisFrame | None = None, *, offset: int = 0) -> None:
        """One drawn trial (with Fig. 3 when ``frame`` is given), ``offset`` added to its trial number."""
        if not self.rec.is_enabled():
            return
        shown = dataclasses.replace(record, trial=record.trial + offset) if offset else record
        self._times(run=record.run, epoch=record.epoch, trial=shown.trial)
        self.trials.log_trial(shown, frame)

    def log_epoch(self, end: Any, *, offset: int = 0) -> None:
        """An epoch's end (an ``app.experiment.epochs.EpochEnd``): each split's success of that run."""
        if not self.rec.is_enabled():
            return
        self._times(run=end.run, epoch=end.epoch, trial=end.trial + offset)
        for score in end.scores:
            path = f"epochs/success/{score.split}/run_{end.run}"
            self._style(path, _run_color(_SPLIT_COLORS[score.split]), f"{score.split}: run {end.run}", 1.0)
            if not np.isnan(score.success):
                self.rec.log(path, rr.Scalars(score.success))

    def log_means(self, summary: Sequence[Any]) -> None:
        """Mean, min and max over runs per epoch (``app.experiment.epochs.EpochSummary`` rows), on ``epoch``."""
        if not self.rec.is_enabled() or not summary:
            return
        for split in _SPLIT_COLORS:
            rows = [s for s in summary if s.split == split]
            if not rows:
                continue
            epochs = np.array([s.epoch for s in rows])
            for stat, values in (
                ("mean", [s.mean for s in rows]),
                ("min", [s.low for s in rows]),
                ("max", [s.high for s in rows]),
            ):
                self.rec.send_columns(
                    f"epochs/success/{split}/{stat}",
                    indexes=[rr.TimeColumn(EPOCH, sequence=epochs)],
                    columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
                )

    def close(self) -> None:
        """Flush and close the stream's sinks (an .rrd file gets its footer)."""
        self.rec.flush()
        self.rec.disconnect()
