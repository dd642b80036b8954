"""``rlbmi replay`` over many epochs and runs: the table, the per-epoch summary, the recording and the printout.

The learning itself is ``app.experiment.epochs``; this module writes what the options ask for:

- the metrics table (``--metrics``): the columns of ``rlbmi run`` after ``run, epoch, split, file_trial``, one
  row per training trial as learned and one per held-out trial per epoch (``split`` = test), written to a
  partial file renamed over the target at the end (a reader never sees half a table);
- the per-epoch summary (``--summary``): ``run, epoch, split, success, n``;
- the Rerun recording (``app.viz.epochs``): the first run (or every run, ``draw_runs="all"``) frame by frame
  on the ``trial`` timeline, with ``run`` and ``epoch`` timelines beside it; Fig. 3 at the end of every epoch;
  the learning curves of every run and their mean.

Ctrl-C / SIGTERM stop at the end of the current trial; everything finished is written.
"""

from __future__ import annotations

import csv
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
from tqdm import tqdm

from app.analysis.attribution import CausalAttributor, SessionAttribution, attribute_failures
from app.analysis.projection import ProjectionTracker
from app.cli.driver import open_in_viewer
from app.cli.options import RunOptions
from app.cli.signals import StopOnSignal, hold_signals
from app.experiment.epochs import (
    TEST,
    TRAIN,
    EpochPlan,
    EpochScore,
    EpochSummary,
    EpochTrial,
    epoch_loop,
    summarize,
)
from app.experiment.loop import derived_seed
from app.experiment.metrics import metrics_columns, metrics_row
from app.recordings import RecordedSession
from app.viz.epochs import EpochRecorder, epoch_blueprint
from app.viz.recorder import open_stream, recording_disabled_by_env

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
    n_centers: int = 0
    """Dictionary size of the last run's decoder at its end."""


def _number(value: float) -> str:
    return "" if math.isnan(value) else repr(float(value))


class _Table:
    """The metrics table of a multi-epoch replay, streamed to ``.<name>.partial`` and renamed at the end."""

    def __init__(self, path: Path, action_names: tuple[str, ...], *, recorded: bool) -> None:
        self.path = path
        self.names = action_names
        self.recorded = recorded
        self.partial = path.with_name(f".{path.name}.partial")
        self._file: TextIO = open(self.partial, "w", newline="", encoding="utf-8")  # noqa: SIM115 (closed in close)
        self._writer = csv.writer(self._file, lineterminator="\n")
        self._writer.writerow([*EPOCH_COLUMNS, *metrics_columns(action_names, recorded=recorded)])

    def write(self, record: EpochTrial, attribution: tuple[str, str] = ("", "")) -> None:
        cells = metrics_row(record, self.names, recorded=self.recorded, attribution=attribution)
        self._writer.writerow([str(record.run), str(record.epoch), record.split, str(record.file_trial), *cells])

    def close(self, *, keep: bool) -> None:
        if self._file.closed:
            return
        self._file.close()
        if keep:
            os.replace(self.partial, self.path)
        else:
            self.partial.unlink(missing_ok=True)


def write_summary(path: Path, scores: list[EpochScore]) -> None:
    """The per-epoch summary table (``SUMMARY_COLUMNS``), written whole and renamed over ``path``."""
    partial = path.with_name(f".{path.name}.partial")
    with open(partial, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(SUMMARY_COLUMNS)
        for score in scores:
            writer.writerow([score.run, score.epoch, score.split, _number(score.success), score.n])
    os.replace(partial, path)


def _attribute_epoch(trials: list[EpochTrial]) -> SessionAttribution:
    """Who failed in one epoch's training trials, judged as one session (causal in their order, hindsight)."""
    numbers = np.array([t.trial for t in trials])
    states = np.stack([t.state for t in trials])
    targets = np.array([t.target for t in trials])
    success = np.array([t.success for t in trials])
    causal = {}
    attributor = CausalAttributor()
    for t in trials:
        result = attributor.observe(t.state, target=t.target, success=t.success, trial=t.trial)
        if result is not None:
            causal[t.trial] = result
    hindsight = attribute_failures(states, targets, success, form="hindsight", trials=numbers)
    return SessionAttribution(trials=numbers, hindsight={a.trial: a for a in hindsight}, causal=causal)


def describe_epochs(recording: RecordedSession, plan: EpochPlan, settings: dict[str, object]) -> str:
    """The markdown description of a multi-epoch replay's recording."""
    decoder = ", ".join(f"{k} = {v}" for k, v in settings.items()) or "the paper's settings"
    test = (
        f"{plan.test_fraction:g} of the trials held out per run (stratified)" if plan.test_fraction else "no test set"
    )
    return f"""# Replay of `{recording.source.name}` over {plan.epochs} epochs x {plan.runs} runs

{recording.n_trials} recorded trials of {recording.n_units} units, targets {", ".join(recording.target_labels)};
{test}; order: {plan.trial_order}; rewards {plan.rewards[0]:g} / {plan.rewards[1]:g}; seed {plan.seed}.

- **Decoder**: Q-learning via KTD(lambda); {decoder}.
- **Learning curves** (`epochs/success`): success per epoch of every run, training and held-out, on the `epoch`
  timeline, and their mean over runs.
- **Frame by frame**: the drawn runs' trials on the `trial` timeline (`run` and `epoch` timelines beside it);
  Fig. 3 (Q per action, policy) at the end of every epoch, over that epoch's states.
"""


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
    """Run ``plan`` on ``recording`` and write what ``options`` and ``summary_path`` ask for."""
    if draw_runs not in DRAW_RUNS:
        raise ValueError(f"draw_runs must be one of {', '.join(DRAW_RUNS)}, got {draw_runs!r}")
    names = recording.action_names
    recorded = recording.outcomes is not None
    save = options.save
    wants_viewer = not options.headless and options.serve is None and options.connect is None
    if wants_viewer and save is None:
        save = Path("recordings") / f"{name}-seed{plan.seed}.rrd"
        save.parent.mkdir(exist_ok=True)
        print(
            f"saving the recording to {save} (opened in the viewer at the end where a display exists)", file=sys.stderr
        )
    if recording_disabled_by_env() and (save or options.serve or options.connect):
        print("RERUN=off: nothing is recorded", file=sys.stderr)
    stream = open_stream(
        recording_id=f"{name}-seed{plan.seed}-{derived_seed(plan.seed, 99):08x}",
        blueprint=epoch_blueprint(names),
        save=None if save is None else str(save),
        serve=options.serve,
        connect=options.connect,
        spawn=False,
    )
    stream.announce()
    recorder = None
    if stream.enabled:
        with hold_signals():  # a Ctrl-C inside Rerun's RecordingStream constructor leaves it half-made (and noisy)
            recorder = EpochRecorder(
                stream.open(),
                action_names=names,
                target_labels=recording.target_labels,
                description=describe_epochs(recording, plan, decoder_settings),
            )
    table = _Table(options.metrics, names, recorded=recorded) if options.metrics is not None else None
    outcome = EpochOutcome()
    n_test = math.ceil(plan.test_fraction * recording.n_trials) if plan.test_fraction else 0
    total = plan.runs * plan.epochs * (recording.n_trials - n_test)
    bar = tqdm(total=total, unit="trial", delay=2.0, disable=not options.progress, leave=False)
    loop = epoch_loop(recording, plan, decoder_settings=decoder_settings)
    last_epoch: list[EpochTrial] = []  # buffered for the attribution of the last epoch
    tracker: ProjectionTracker | None = None
    pending: EpochTrial | None = None  # the drawn trial not logged yet: the epoch's last gets Fig. 3
    offset = 0  # trial offset of the run drawn now (every run drawn: one continuous trial timeline)
    attribute = plan.attribution == "last-epoch"
    completed = False
    try:
        with StopOnSignal() as stop:
            for item in loop:
                if isinstance(item, EpochTrial):
                    outcome.n_trials += 1
                    if attribute and item.epoch == plan.epochs:
                        last_epoch.append(item)
                    elif table is not None:
                        table.write(item)
                    if recorder is not None and (item.run == 1 or draw_runs == "all"):
                        if tracker is None:  # Fig. 3 of an epoch shows that epoch's states and failures
                            tracker = ProjectionTracker(options.projection, grid_size=options.grid_size)
                        tracker.observe(item.state, target=item.target, success=item.success)
                        if pending is not None:
                            recorder.log_trial(pending, offset=offset)
                        pending = item
                    bar.update(1)
                else:
                    outcome.scores.extend(item.scores)
                    if item.last and attribute and last_epoch:
                        who = _attribute_epoch(last_epoch)
                        if table is not None:
                            for record in last_epoch:
                                table.write(record, who.cells(record.trial))
                        last_epoch.clear()
                    if table is not None:
                        for record in item.test_trials:
                            table.write(record)
                    if recorder is not None:
                        if pending is not None and tracker is not None:
                            recorder.log_trial(
                                pending, tracker.frame(item.decoder, trial=pending.trial + offset), offset=offset
                            )
                        pending, tracker = None, None
                        recorder.log_epoch(item, offset=offset)
                    if item.last:
                        outcome.n_centers = item.decoder.n_centers
                        if draw_runs == "all":
                            offset += item.trial
                if stop.signum is not None:
                    outcome.stop_signal = stop.signum
                    break
            completed = outcome.stop_signal is None
            if recorder is not None and pending is not None:
                recorder.log_trial(pending, offset=offset)
        outcome.summary = summarize(outcome.scores)
        if recorder is not None:
            recorder.log_means(outcome.summary)
        if summary_path is not None:
            write_summary(summary_path, outcome.scores)
    finally:
        loop.close()
        bar.close()
        if table is not None:
            if last_epoch and not completed:  # stopped within a last epoch: its rows, unattributed
                for record in last_epoch:
                    table.write(record)
            table.close(keep=True)
        if recorder is not None:
            recorder.close()
    if options.metrics is not None:
        print(f"metrics: {options.metrics}")
    if summary_path is not None:
        print(f"summary: {summary_path}")
    if stream.enabled and save is not None:
        print(f"recording: {save}")
        if wants_viewer and options.save is None:
            open_in_viewer(save)
    stream.serve_until_interrupted(stopped=outcome.stop_signal is not None)
    return outcome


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
