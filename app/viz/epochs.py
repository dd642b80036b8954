"""The Rerun picture of a multi-epoch replay: learning curves on an ``epoch`` timeline beside the trial views.

Timelines: ``trial`` (the drawn run's learning step, continuous over the runs when every run is drawn),
``epoch`` and ``run`` (sequences, from 1), set on every entity logged per trial or per epoch.

Entities beside those of ``app.viz.recording`` (which draws the trials frame by frame):

- ``epochs/success/<split>/run_<r>``: success per epoch of run r, ``split`` = train or test (Fig. 2 per epoch),
  run r in ``app.viz.styles.line_color(r - 1)`` in both splits;
- ``epochs/success/<split>/mean``, ``.../min``, ``.../max``: over the runs, logged at the end on ``epoch``, grey;
- ``epochs/note/<split>``: why a split's panel is empty (no held-out trials in this replay);
- ``projection/states/heldout``: the epoch's held-out trials on the plane, hollow squares by target (decoded after
  the epoch, never learned from), logged with the epoch's Fig. 3.

Fig. 3 (Q per action, policy) is logged at the last trial of every epoch of a drawn run; the first tab shows it
beside the learning curves, so that moving the ``epoch`` cursor shows that epoch's Fig. 3 and its success.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from app.analysis.projection import AnalysisFrame
from app.viz import styles
from app.viz.blueprint import build_blueprint, plane_views
from app.viz.layers import LegendContext, Plane
from app.viz.paths import TRIAL
from app.viz.recording import SessionRecorder

EPOCH = "epoch"
RUN = "run"
SPLITS = ("train", "test")
HELDOUT = "projection/states/heldout"
NO_HELDOUT = (
    "**No held-out trials in this replay**: every trial is learned from. Hold some out with `--test-fraction 0.2` "
    "(stratified by target): they are decoded after each epoch, never learned from, and drawn here."
)
SPLIT_TITLES = {"train": "Success per epoch: training trials", "test": "Success per epoch: held-out test trials"}


def _curve_view(split: str) -> rrb.TimeSeriesView:
    """A split's success per epoch: y fixed to [0, 1] (a rate; automatic ranges made 0.97-1.00 look like a fall)."""
    return rrb.TimeSeriesView(
        name=f"{SPLIT_TITLES[split]} (a line per run; grey: the mean over runs, dark grey: min and max)",
        origin=f"epochs/success/{split}",
        axis_y=rrb.ScalarAxis(range=(0.0, 1.05), zoom_lock=True),
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop, visible=True),  # rising curves leave it free
    )


def _context(action_names: Sequence[str], projection: str, *, held_out: bool) -> LegendContext:
    names = tuple(action_names)
    return LegendContext(names, names, styles.target_colors(names), projection, held_out=held_out)


def epoch_blueprint(
    action_names: Sequence[str], *, held_out: bool = True, projection: str = "pca", grid_size: int = 128
) -> rrb.Blueprint:
    """First tab: the learning curves (train, held-out test) beside Fig. 3 of the epoch under the cursor; second
    tab: the replay layout of ``build_blueprint`` (every view of the drawn trials).

    ``held_out`` False: the test panel is a note saying why it is empty."""
    base = build_blueprint(action_names, arm=False, projection=projection, grid_size=grid_size)
    test = (
        _curve_view("test") if held_out else rrb.TextDocumentView(name=SPLIT_TITLES["test"], origin="epochs/note/test")
    )
    first = rrb.Horizontal(
        rrb.Vertical(_curve_view("train"), test, rrb.TextDocumentView(name="About", origin="description")),
        plane_views(
            "projection", _context(action_names, projection, held_out=held_out), grid_size=grid_size, tall=True
        ),
        column_shares=[2, 3],
        name="Learning curves and Fig. 3 per epoch",
    )
    return rrb.Blueprint(
        rrb.Tabs(first, rrb.Horizontal(base.root_container, name="Trials (drawn run)")),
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
        held_out: bool = True,
    ) -> None:
        self.rec = rec
        self.trials = SessionRecorder(
            rec, action_names=action_names, target_labels=target_labels, arm=None, description=description
        )
        self._styled: set[str] = set()
        if rec.is_enabled():
            if not held_out:  # the test panel of ``epoch_blueprint(held_out=False)`` says why it is empty
                rec.log("epochs/note/test", rr.TextDocument(NO_HELDOUT, media_type=rr.MediaType.MARKDOWN), static=True)
            for split in SPLITS:
                self._style(f"epochs/success/{split}/mean", styles.MEAN_COLOR, "mean over runs", 3.0)
                for stat in ("min", "max"):
                    self._style(f"epochs/success/{split}/{stat}", styles.RANGE_COLOR, f"{stat} over runs", 1.0)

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
            self._style(path, styles.line_color(end.run - 1), f"run {end.run}", 2.0)
            if not np.isnan(score.success):
                self.rec.log(path, rr.Scalars(score.success))

    def log_heldout(self, end: Any, frame: AnalysisFrame | None, *, offset: int = 0) -> None:
        """The epoch's held-out trials (``end.test_trials``) on ``frame``'s plane: hollow squares by target, at the
        epoch's last trial (with its Fig. 3). Nothing without a linear plane (kernel PCA) or held-out trials."""
        if not self.rec.is_enabled() or frame is None or not frame.ready or frame.basis is None:
            return
        self._times(run=end.run, epoch=end.epoch, trial=end.trial + offset)
        if not end.test_trials:
            self.rec.log(HELDOUT, rr.Clear(recursive=False))
            return
        states = np.stack([np.asarray(t.state, dtype=np.float64) for t in end.test_trials])
        plane = Plane.of(frame)
        pixels = plane.to_pixels((states - frame.mean) @ frame.basis)  # y = W^T (x - mean), as for every state
        self.rec.log(
            HELDOUT,
            rr.Boxes2D(
                centers=pixels,
                # Just outside a state's disc, thin: 6 grid pixels (at 128) made squares as large as a cluster,
                # which buried the 8-target policy plane. The sizes' count is the archetype's: one per box.
                half_sizes=np.full((len(pixels), 2), 2.2 * plane.u),
                class_ids=np.array([t.target for t in end.test_trials]) + 1,
                radii=[-1.0],
                draw_order=3.5,
                show_labels=False,
            ),
        )

    def log_means(self, summary: Sequence[Any]) -> None:
        """Mean, min and max over runs per epoch (``app.experiment.epochs.EpochSummary`` rows), on ``epoch``."""
        if not self.rec.is_enabled() or not summary:
            return
        for split in SPLITS:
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
