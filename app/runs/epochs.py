"""``rlbmi replay`` over many epochs and runs, through the session pipeline's plan and observers.

The learning itself is ``app.experiment.epochs`` (its ``epoch_loop`` yields each training trial and an
``EpochEnd`` after each epoch). Observers here see both (``observe`` a trial, ``epoch_end`` an epoch) and write:

- the metrics table (``--metrics``): the columns of ``rlbmi run`` after ``run, epoch, split, file_trial``, one
  row per training trial as learned and one per held-out trial per epoch (``split`` = test), streamed to a
  uniquely named temporary file that replaces the target only once the replay has ended (a reader never sees
  half a table; a failed write keeps the old one);
- the per-epoch summary (``--summary``): ``run, epoch, split, success, n``, written whole at the end;
- the Rerun recording (``app.viz.epochs``): the first run (or every run, ``draw_runs="all"``) frame by frame
  on the ``trial`` timeline, with ``run`` and ``epoch`` timelines beside it; Fig. 3 at the end of every epoch;
  the learning curves of every run and their mean; saved like every recording (``app.runs.plan``).

Ctrl-C / SIGTERM stop at the end of the current trial; everything finished is written.
"""

from __future__ import annotations

import csv
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from app.analysis.attribution import SessionAttribution, attribute_forms
from app.experiment.epochs import (
    TEST,
    TRAIN,
    EpochEnd,
    EpochPlan,
    EpochScore,
    EpochSummary,
    EpochTrial,
    epoch_loop,
    summarize,
)
from app.experiment.metrics import metrics_columns, metrics_row
from app.experiment.outputs import LeftoverGuard, OutputError, atomic_text, commit, discard, make_temp
from app.experiment.replay import replay_scenario
from app.experiment.table import NO_ATTRIBUTION, Attributions
from app.experiment.verdicts import form_pair
from app.runs.describe import describe_epochs
from app.runs.observers import FrameObserver, ProgressObserver
from app.runs.options import RunOptions
from app.runs.plan import OutputPlan, commit_recording, open_in_viewer, plan_outputs
from app.runs.signals import StopOnSignal, hold_signals

if TYPE_CHECKING:
    from app.recordings import RecordedSession

__all__ = ["DRAW_RUNS", "EpochOutcome", "print_outcome", "run_epochs", "write_summary"]

DRAW_RUNS = ("first", "all")
"""Which runs the recording draws frame by frame (the learning curves of every run are always drawn)."""
SUMMARY_COLUMNS = ("run", "epoch", "split", "success", "n")
EPOCH_COLUMNS = ("run", "epoch", "split", "file_trial")
CURVE_PRINT_EPOCHS = 30
"""Up to this many epochs, the closing lines also print the mean learning curve."""


@dataclass
class EpochOutcome:
    """What a multi-epoch replay produced."""

    scores: list[EpochScore] = field(default_factory=list)
    summary: list[EpochSummary] = field(default_factory=list)
    n_trials: int = 0
    """Training trials learned, over every run."""
    stop_signal: int | None = None
    n_centers: int | None = None
    """Dictionary size of the decoder after the last trial learned (None: none learned, or no centres)."""
    run: int = 0
    """The run of the last trial learned."""

    def decoder_line(self, plan: EpochPlan) -> str:
        """What is true of the decoder at the end: its size after the last trial learned, and whether that is the
        end of the last run or a stop ("" when no trial was learned or the decoder has no centres)."""
        if self.n_centers is None:
            return ""
        if self.stop_signal is None:
            return f"; last decoder {self.n_centers} centres"
        return f"; stopped in run {self.run} of {plan.runs}, its decoder at {self.n_centers} centres"


def _number(value: float) -> str:
    return "" if math.isnan(value) else repr(float(value))


class EpochTable:
    """The metrics table of a multi-epoch replay. ``attribute`` (``EpochPlan.attribution``) says which epochs'
    training trials are buffered and written with who failed (each epoch's training trials judged as one session):
    "last-epoch" each run's last, "every-epoch" every one, "none" none."""

    def __init__(
        self, path: Path, action_names: tuple[str, ...], *, recorded: bool, attribute: str, guard: LeftoverGuard
    ) -> None:
        self.path, self.names, self.recorded, self.attribute = path, action_names, recorded, attribute
        self.last_epoch: list[EpochTrial] = []  # the training trials of the epoch to attribute, until it ends
        self.guard = guard
        with hold_signals():  # a Ctrl-C between making the file and listing it would leave it behind
            self.temp = make_temp(path)
            guard.add(self.temp)
        self._file: TextIO = open(self.temp, "w", newline="", encoding="utf-8")  # noqa: SIM115 (closed in close)
        self._writer = csv.writer(self._file, lineterminator="\n")
        self._writer.writerow([*EPOCH_COLUMNS, *metrics_columns(action_names, recorded=recorded)])

    def _write(self, record: EpochTrial, attribution: Attributions = NO_ATTRIBUTION) -> None:
        cells = metrics_row(record, self.names, recorded=self.recorded, attribution=attribution)
        self._writer.writerow([str(record.run), str(record.epoch), record.split, str(record.file_trial), *cells])

    def _attributed(self, *, last_epoch: bool) -> bool:
        return self.attribute == "every-epoch" or (self.attribute == "last-epoch" and last_epoch)

    def observe(self, item: EpochTrial, *, last_epoch: bool) -> None:
        if self._attributed(last_epoch=last_epoch):
            self.last_epoch.append(item)
        else:
            self._write(item)

    def epoch_end(self, end: EpochEnd) -> None:
        if self._attributed(last_epoch=end.last) and self.last_epoch:
            who = _attribute_epoch(self.last_epoch)
            for record in self.last_epoch:
                self._write(record, form_pair(who, record.trial))
            self.last_epoch.clear()
        for record in end.test_trials:
            self._write(record)

    def close(self) -> str | None:
        """Commit the table (a stopped last epoch's rows unattributed); an error line, the old file kept, or None."""
        try:
            for record in self.last_epoch:
                self._write(record)
            self._file.close()
            commit(self.temp, self.path)
            return None
        except OSError as error:
            return f"could not write the metrics table {self.path}: {error.strerror or error} (the old file is kept)"
        finally:
            self.abort()

    def abort(self) -> None:
        if not self._file.closed:
            self._file.close()
        discard(self.temp)
        self.guard.drop(self.temp)


def write_summary(path: Path, scores: list[EpochScore]) -> None:
    """The per-epoch summary table (``SUMMARY_COLUMNS``), written whole and renamed over ``path``."""
    with atomic_text(path, what="the summary table") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(SUMMARY_COLUMNS)
        for score in scores:
            writer.writerow([score.run, score.epoch, score.split, _number(score.success), score.n])


def _attribute_epoch(trials: list[EpochTrial]) -> SessionAttribution:
    """Who failed in one epoch's training trials, judged as one session (both forms, one pass)."""
    numbers = np.array([t.trial for t in trials])
    states = np.stack([t.state for t in trials])
    targets = np.array([t.target for t in trials])
    success = np.array([t.success for t in trials])
    forms = attribute_forms(states, targets, success, trials=numbers)
    return SessionAttribution(
        trials=numbers,
        hindsight={a.trial: a for a in forms["hindsight"]},
        causal={a.trial: a for a in forms["causal"]},
    )


class EpochDrawing:
    """The recording of a multi-epoch replay: the drawn runs' trials (Fig. 3 of each epoch at its last trial) and
    every run's learning curves (``app.viz.epochs.EpochRecorder``)."""

    def __init__(self, plan: OutputPlan, recorder: Any, options: RunOptions, *, draw_runs: str) -> None:
        self.plan, self.recorder, self.draw_all = plan, recorder, draw_runs == "all"
        self.temp = plan.save_temp
        """The recording's temporary file (listed with the replay's ``LeftoverGuard``)."""
        self.frames = FrameObserver(options.projection, options.grid_size, preimage=options.preimage)
        self.pending: EpochTrial | None = None  # the drawn trial not logged yet: the epoch's last gets Fig. 3
        self.offset = 0  # trial offset of the run drawn now (every run drawn: one continuous trial timeline)

    def observe(self, item: EpochTrial) -> None:
        if item.run == 1 or self.draw_all:
            self.frames.tracker.observe(item.state, target=item.target, success=item.success)
            if self.pending is not None:
                self.recorder.log_trial(self.pending, offset=self.offset)
            self.pending = item

    def epoch_end(self, end: EpochEnd) -> None:
        if self.pending is not None:
            frame = self.frames.frame_now(end.decoder, trial=self.pending.trial + self.offset)
            self.recorder.log_trial(self.pending, frame, offset=self.offset)
            self.recorder.log_heldout(end, frame, offset=self.offset)
        self.pending = None
        self.frames.restart()  # Fig. 3 of an epoch shows that epoch's states and failures
        self.recorder.log_epoch(end, offset=self.offset)
        if end.last and self.draw_all:
            self.offset += end.trial

    def close(self, summary: list[EpochSummary] | None) -> str | None:
        """Log what is pending (and the means), close the stream, commit the file when whole."""
        failure = None
        try:
            if self.pending is not None:
                self.recorder.log_trial(self.pending, offset=self.offset)
            if summary is not None:
                self.recorder.log_means(summary)
        except Exception as error:  # a recording that cannot be written: said at the end, the tables still kept
            failure = str(error)
        finally:
            self.recorder.close()
        return commit_recording(self.plan, failure, started=True)


def _drawing(
    recording: RecordedSession,
    plan: EpochPlan,
    scenario: Any,
    options: RunOptions,
    *,
    name: str,
    draw_runs: str,
    summary_path: Path | None,
) -> tuple[OutputPlan, EpochDrawing | None]:
    from app.viz.epochs import epoch_blueprint  # Rerun: only when something is recorded

    names = recording.action_names
    n_test = math.ceil(plan.test_fraction * recording.n_trials) if plan.test_fraction else 0
    outputs = plan_outputs(
        name=name,
        seed=plan.seed,
        options=options,
        n_trials=plan.runs * plan.epochs * (recording.n_trials - n_test),
        n_actions=len(names),
        blueprint=lambda: epoch_blueprint(
            names, held_out=n_test > 0, projection=options.projection, grid_size=options.grid_size
        ),
        live_viewer=False,
        extra_outputs=None if summary_path is None else {"--summary": summary_path},  # vs a default recording
    )
    outputs.say_notices()
    if not outputs.recording:
        return outputs, None
    from app.viz.epochs import EpochRecorder

    with hold_signals():  # a Ctrl-C inside Rerun's RecordingStream constructor leaves it half-made (and noisy)
        recorder = EpochRecorder(
            outputs.stream.open(),
            action_names=names,
            target_labels=recording.target_labels,
            description=describe_epochs(recording, plan, scenario),
            held_out=n_test > 0,
        )
    return outputs, EpochDrawing(outputs, recorder, options, draw_runs=draw_runs)


def run_epochs(
    recording: RecordedSession,
    plan: EpochPlan,
    *,
    decoder_settings: dict[str, object],
    options: RunOptions,
    summary_path: Path | None = None,
    draw_runs: str = "first",
    name: str = "replay",
) -> EpochOutcome:
    """Run ``plan`` on ``recording`` and write what ``options`` and ``summary_path`` ask for.

    Raises ``OutputError`` (exit 1) after the replay when an output could not be written (the old file kept)."""
    if draw_runs not in DRAW_RUNS:
        raise ValueError(f"draw_runs must be one of {', '.join(DRAW_RUNS)}, got {draw_runs!r}")
    scenario = replay_scenario(recording, decoder=decoder_settings)
    outputs, drawing = _drawing(
        recording, plan, scenario, options, name=name, draw_runs=draw_runs, summary_path=summary_path
    )
    # Written in this process as the replay goes: if it is killed, the guard removes the unfinished files.
    guard = LeftoverGuard() if outputs.save_temp is not None or options.metrics is not None else None
    if outputs.save_temp is not None:
        guard.add(outputs.save_temp)
    table = None
    outcome, errors, completed = EpochOutcome(), [], False
    n_test = math.ceil(plan.test_fraction * recording.n_trials) if plan.test_fraction else 0
    progress = ProgressObserver(plan.runs * plan.epochs * (recording.n_trials - n_test), enabled=options.progress)
    loop = epoch_loop(recording, plan, decoder_settings=decoder_settings)
    try:
        if options.metrics is not None:
            recorded = recording.outcomes is not None
            assert guard is not None
            table = EpochTable(
                options.metrics, recording.action_names, recorded=recorded, attribute=plan.attribution, guard=guard
            )
        with StopOnSignal() as stop:
            for item in loop:
                _observe(item, plan, outcome, table, drawing, progress)
                if stop.signum is not None:
                    outcome.stop_signal = stop.signum
                    break
            completed = True
        loop.close()
        progress.close()
        outcome.summary = summarize(outcome.scores)
        if summary_path is not None:
            try:
                write_summary(summary_path, outcome.scores)
            except OutputError as error:
                errors.append(f"{error} (the old file, if any, is kept)")
        errors += [e for e in (table.close() if table else None, _close(drawing, outcome.summary)) if e is not None]
    finally:
        loop.close()
        progress.close()
        if not completed:
            if table is not None:
                table.abort()
            if drawing is not None:
                drawing.recorder.close()
            outputs.discard()
        if guard is not None:
            if drawing is not None:
                guard.drop(drawing.temp)
            guard.close()
    _say(outputs, options, summary_path, errors)
    outputs.serve_until_stopped(stopped=outcome.stop_signal is not None or bool(errors))
    if errors:
        raise OutputError("; ".join(errors))
    return outcome


def _observe(
    item: EpochTrial | EpochEnd,
    plan: EpochPlan,
    outcome: EpochOutcome,
    table: EpochTable | None,
    drawing: EpochDrawing | None,
    progress: ProgressObserver,
) -> None:
    """One item of the epoch loop, to every observer."""
    if isinstance(item, EpochTrial):
        outcome.n_trials += 1
        outcome.n_centers, outcome.run = item.n_centers, item.run
        if table is not None:
            table.observe(item, last_epoch=item.epoch == plan.epochs)
        if drawing is not None:
            drawing.observe(item)
        progress.observe()
        return
    outcome.scores.extend(item.scores)
    if table is not None:
        table.epoch_end(item)
    if drawing is not None:
        drawing.epoch_end(item)


def _close(drawing: EpochDrawing | None, summary: list[EpochSummary]) -> str | None:
    return None if drawing is None else drawing.close(summary)


def _say(outputs: OutputPlan, options: RunOptions, summary_path: Path | None, errors: list[str]) -> None:
    if options.metrics is not None and not any(str(options.metrics) in e for e in errors):
        print(f"metrics: {options.metrics}")
    if summary_path is not None and not any(str(summary_path) in e for e in errors):
        print(f"summary: {summary_path}")
    if outputs.save is not None and not any("recording" in e for e in errors):
        print(f"recording: {outputs.save}")
        if outputs.open_when_done:
            open_in_viewer(outputs.save)


def print_outcome(outcome: EpochOutcome, plan: EpochPlan, *, file: TextIO | None = None) -> None:
    """The closing lines: per split, the last epoch's mean / min / max over runs, the best epoch's mean and (up to
    ``CURVE_PRINT_EPOCHS`` epochs) the mean per epoch."""
    file = file if file is not None else sys.stdout
    for split in (TRAIN, TEST):
        rows = [s for s in outcome.summary if s.split == split]
        if not rows:
            continue
        last = rows[-1]
        best = max(rows, key=lambda s: s.mean)
        print(
            f"{split}: epoch {last.epoch} success mean {last.mean:.3f} (min {last.low:.3f}, max {last.high:.3f}) "
            f"over {last.runs} run{'s' if last.runs > 1 else ''}; best epoch {best.epoch} mean {best.mean:.3f}",
            file=file,
        )
        if len(rows) <= CURVE_PRINT_EPOCHS:
            print(f"{split} mean per epoch: " + " ".join(f"{s.mean:.3f}" for s in rows), file=file)
