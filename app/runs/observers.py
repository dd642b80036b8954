"""The observers of a session: small objects the pipeline calls once per trial and once at the end.

The protocol (``Observer``): ``observe(step)`` sees every trial as it ends (``Step``: the record, the decoder
right after its update, the session so far, and whether a heavy frame is due); ``finish(ending)`` sees the end
(``Ending``: the session and its final attribution) and returns an error line or None; ``abort()`` is called
instead of ``finish`` when the session ends by an error or a hard stop. Every command composes its session from
these, in this order:

- ``AttributionObserver``: who failed, as the session goes (causal), and both forms at the end;
- ``FrameObserver``: the projection of the states so far and the Section III frame (Q images, policy) on the
  trials it is due; the recorder, a comparison and the report read their frames from it;
- ``RecorderObserver``: the trial and its frame to the recorder process (Rerun), the summary at the end;
- ``MetricsObserver``: the per-trial table, written whole at the end; ``GrowingTableObserver``: a live table
  flushed row by row, rewritten whole at the end;
- ``ProgressObserver``: the progress bar on a terminal, one line per 10% of the trials elsewhere.
"""

from __future__ import annotations

import csv
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from tqdm import tqdm

from app.experiment.live_attribution import LiveAttribution, summary_markdown
from app.experiment.metrics import metrics_columns, metrics_row, write_table
from app.experiment.outputs import OutputError
from app.experiment.records import Session, TrialRecord
from app.runs.options import RunOptions
from app.runs.plan import LIGHT_MOTION_STRIDE, OutputPlan, commit_recording

if TYPE_CHECKING:
    from app.analysis.attribution import SessionAttribution, TrialAttribution
    from app.analysis.projection import AnalysisFrame, ProjectionTracker
    from app.viz.recorder import RecorderProcess
    from decoder import Decoder

__all__ = [
    "AttributionObserver",
    "Ending",
    "FrameObserver",
    "GrowingTableObserver",
    "MetricsObserver",
    "Observer",
    "ProgressObserver",
    "RecorderObserver",
    "Step",
]


@dataclass(frozen=True, eq=False)
class Step:
    """One trial as the observers see it."""

    record: TrialRecord
    """The trial that has just ended."""
    decoder: Decoder
    """The decoder right after it learned from the trial."""
    session: Session
    """The session so far (its last trial is ``record``)."""
    frame_due: bool = False
    """Whether this trial gets a heavy frame (Q images, projection): chosen by the source (every k-th trial and
    the last; a live session's latest trial whose decoder state was sent)."""


@dataclass(frozen=True, eq=False)
class Ending:
    """How a session ended, as the observers' ``finish`` sees it."""

    session: Session
    attribution: SessionAttribution
    """Both forms (the hindsight one empty when it was skipped by a signal)."""
    stop_signal: int | None = None
    """The signal that stopped the session early, if one did."""


class Observer:
    """The protocol (module docstring); the defaults do nothing."""

    def observe(self, step: Step) -> None:
        """One trial, as it ends."""

    def finish(self, ending: Ending) -> str | None:
        """The end: write what this observer writes; an error line (the old file kept) or None."""
        return None

    def abort(self) -> None:
        """The session ended by an error or a hard stop: stop children, keep nothing half-written."""


class AttributionObserver(Observer):
    """Who failed, as the session goes (``LiveAttribution``: the causal form of each failed trial), then both forms.

    ``causal`` is the current trial's causal attribution (None on a success), for a table that is written as the
    session goes. Each failure is judged at its trial only when an observer reads the verdicts as they come (it
    says so: ``judge_each_trial``); otherwise with its block (``LiveAttribution``'s ``immediate``: the same verdicts,
    at a fraction of the cost when failures are many)."""

    def __init__(self) -> None:
        self._who: LiveAttribution | None = None  # made at the first trial (the mixture: one class per target)
        self.causal: TrialAttribution | None = None
        self.immediate = False

    def judge_each_trial(self) -> None:
        """An observer reads each trial's verdict (``causal``, ``snapshot``) at that trial: said before the first."""
        if self._who is not None:
            raise RuntimeError("judge_each_trial must be asked for before the session's first trial")
        self.immediate = True

    @property
    def who(self) -> LiveAttribution:
        """The session's ``LiveAttribution`` (asked before any trial: one whose classes grow as targets come)."""
        if self._who is None:
            self._who = LiveAttribution(immediate=self.immediate)
        return self._who

    def observe(self, step: Step) -> None:
        if self._who is None:
            self._who = LiveAttribution(n_targets=len(step.session.target_labels), immediate=self.immediate)
        self.causal = self._who.observe(step.record)

    def snapshot(self, *, with_separability: bool) -> Any:
        """What the recording shows of who failed at this trial (``AttributionSnapshot``)."""
        return self.who.live(with_separability=with_separability)

    def final(self, session: Session) -> SessionAttribution:
        """Both forms for the whole session (the hindsight one computed now)."""
        return self.who.session_attribution(session)

    def causal_only(self, session: Session) -> SessionAttribution:
        return self.who.causal_only(session)


class FrameObserver(Observer):
    """The projection of the states so far (``ProjectionTracker``) and the Section III frame on due trials.

    ``frame`` is this trial's frame (None on a trial without one); with ``keep``, every frame computed stays in
    ``frames`` by trial number. ``due`` overrides the step's own ``frame_due`` (e.g. the report's one trial);
    ``last_trial``: states after it are not projected (a frame of an earlier trial shows the states up to it).
    """

    def __init__(
        self,
        projection: str,
        grid_size: int,
        *,
        preimage: str = "conditional",
        keep: bool = False,
        due: Callable[[Step], bool] | None = None,
        last_trial: int | None = None,
    ) -> None:
        from app.analysis.projection import ProjectionTracker  # scikit-learn: only where something is drawn

        self.projection, self.grid_size, self.preimage = projection, grid_size, preimage
        self.tracker: ProjectionTracker = ProjectionTracker(projection, preimage=preimage, grid_size=grid_size)
        self.keep, self.due, self.last_trial = keep, due, last_trial
        self.frame: AnalysisFrame | None = None
        self.frames: dict[int, AnalysisFrame] = {}
        self.enabled = True
        """False: the trials are no longer projected (the recorder they were for has given up)."""

    def observe(self, step: Step) -> None:
        self.frame = None
        record = step.record
        if not self.enabled or (self.last_trial is not None and record.trial > self.last_trial):
            return
        self.tracker.observe(record.state, target=record.target, success=record.success)
        if self.due(step) if self.due is not None else step.frame_due:
            self.frame = self.frame_now(step.decoder, trial=record.trial)

    def frame_now(self, decoder: Decoder, *, trial: int) -> AnalysisFrame:
        """The frame of the states observed so far with ``decoder`` (kept with ``keep``)."""
        frame = self.tracker.frame(decoder, trial=trial)
        if self.keep:
            self.frames[trial] = frame
        return frame

    def restart(self) -> None:
        """Forget the states observed (a new epoch's Fig. 3 shows that epoch's states)."""
        from app.analysis.projection import ProjectionTracker

        self.tracker = ProjectionTracker(self.projection, preimage=self.preimage, grid_size=self.grid_size)
        self.frame = None


class RecorderObserver(Observer):
    """Per trial: the trial, its frame and who failed so far, sent to the recorder process; at the end the summary,
    then the recording closed and the saved file renamed into place when whole.

    The recorder process starts at the first trial (it needs the session's names and arm)."""

    def __init__(
        self,
        plan: OutputPlan,
        *,
        options: RunOptions,
        description: str,
        frames: FrameObserver,
        attribution: AttributionObserver,
        arm: bool = True,
    ) -> None:
        self.plan, self.options, self.description = plan, options, description
        self.frames, self.attribution, self.arm = frames, attribution, arm
        attribution.judge_each_trial()  # the recording shows every trial's verdict at that trial
        self.recorder: RecorderProcess | None = None
        self.started = False
        """Whether the recorder process has been started (a trial was sent)."""

    def _start(self, session: Session) -> RecorderProcess:
        from app.viz.recorder import RecorderProcess
        from app.viz.recording import scenario_events

        self.started = True
        return RecorderProcess(
            self.plan.stream,
            action_names=session.action_names,
            target_labels=session.target_labels,
            arm=session.arm_scene if self.arm else None,
            description=self.description,
            projection=self.options.projection,
            grid_size=self.options.grid_size,
            scenario_events=scenario_events(session.scenario),
        )

    def observe(self, step: Step) -> None:
        if self.recorder is None:
            self.recorder = self._start(step.session)
        if self.recorder.failure is not None:
            self.frames.enabled = False  # given up (said at the end); the session goes on, its table whole
            return
        frame = self.frames.frame
        self.recorder.log_trial(
            step.record,
            frame,
            motion_stride=1 if frame is not None or step.frame_due else LIGHT_MOTION_STRIDE,
            attribution=self.attribution.snapshot(with_separability=frame is not None),
        )

    def finish(self, ending: Ending) -> str | None:
        if self.recorder is not None and ending.session.trials:
            markdown = summary_markdown(ending.session, ending.attribution)
            self.recorder.log_summary(markdown, trial=ending.session.trials[-1].trial)
        failure = self.recorder.close() if self.recorder is not None else None
        self.recorder = None
        return commit_recording(self.plan, failure, started=self.started)

    def hurry(self) -> None:
        """The session is stopping: a recorder that takes nothing is given up sooner (``HURRY_STALL_SECS``)."""
        if self.recorder is not None:
            self.recorder.hurry()

    def abort(self) -> None:
        if self.recorder is not None:
            self.recorder.kill()
            self.recorder = None


class MetricsObserver(Observer):
    """Per trial: the record kept for the table; at the end, the table written once, whole, atomically."""

    def __init__(self, path: Path | None, action_names: tuple[str, ...], *, recorded: bool = False) -> None:
        self.path, self.action_names, self.recorded = path, action_names, recorded
        self.records: list[TrialRecord] = []

    def observe(self, step: Step) -> None:
        if self.path is not None:
            self.records.append(step.record)

    def finish(self, ending: Ending) -> str | None:
        if self.path is None:
            return None
        try:
            write_table(
                self.path, self.records, self.action_names, attribution=ending.attribution, recorded=self.recorded
            )
        except OutputError as error:
            return f"{error} (the old file, if any, is kept)"
        return None


class GrowingTableObserver(Observer):
    """A live session's table as it runs: one row per decided trial, flushed as it is written, so that a session
    of hours keeps what it decided even if the machine fails; at the end it is rewritten whole and atomically with
    the hindsight attribution. Unlike ``rlbmi run`` and ``replay``, whose tables are written once, a live table is
    there to be read (and kept) while the experiment goes on."""

    def __init__(self, path: Path, action_names: tuple[str, ...], attribution: AttributionObserver) -> None:
        self.path, self.action_names, self.attribution = path, action_names, attribution
        attribution.judge_each_trial()  # each row has its trial's causal verdict as it is written
        self.records: list[TrialRecord] = []
        self._file = open(path, "w", newline="", encoding="utf-8")  # noqa: SIM115 (closed in finish / abort)
        self._writer = csv.writer(self._file, lineterminator="\n")
        self._writer.writerow(metrics_columns(action_names))
        self._file.flush()

    def observe(self, step: Step) -> None:
        self.records.append(step.record)
        self._writer.writerow(metrics_row(step.record, self.action_names, attribution=(None, self.attribution.causal)))
        self._file.flush()

    def finish(self, ending: Ending) -> str | None:
        self._file.close()
        if not self.records:
            return None
        try:
            write_table(self.path, self.records, self.action_names, attribution=ending.attribution)
        except OutputError as error:
            return f"{error} (the table of the trials as decided is kept)"
        return None

    def abort(self) -> None:
        self._file.close()


PROGRESS_STEPS = 1000
"""The bar moves in at most this many steps: a tqdm update per trial is a microsecond or two of a long run's."""


LINE_DELAY_SECS = 5.0
"""Away from a terminal, progress lines start once a session has run this long (a short one writes none)."""


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # a closed or foreign stream: no terminal
        return False


class ProgressObserver(Observer):
    """Progress on stderr: where it is a terminal, a tqdm bar (shown on sessions longer than a couple of seconds),
    moved every ``every`` trials; elsewhere (a log file, a pipe) one line per 10% of the trials once the session
    has run ``LINE_DELAY_SECS``, never a carriage-return update; nothing when not ``enabled`` (``--quiet``)."""

    def __init__(self, n_trials: int, *, enabled: bool, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        terminal = enabled and _is_terminal(self.stream)
        self.lines = enabled and not terminal
        self.bar = tqdm(total=n_trials, unit="trial", delay=2.0, disable=not terminal, leave=False, file=self.stream)
        self.n_trials, self.done, self.tenths = n_trials, 0, 0
        self.every = max(1, n_trials // PROGRESS_STEPS)
        self.started = time.monotonic()
        self._pending = 0

    def observe(self, step: Step | None = None) -> None:
        self.done += 1
        if self.lines:
            self._line()
            return
        self._pending += 1
        if self._pending >= self.every:
            self.bar.update(self._pending)
            self._pending = 0

    def _line(self) -> None:
        tenths = 10 * self.done // max(1, self.n_trials)
        if tenths <= self.tenths:
            return
        self.tenths = tenths
        elapsed = time.monotonic() - self.started
        if elapsed >= LINE_DELAY_SECS:
            said = f"progress: {self.done} of {self.n_trials} trials ({10 * tenths}%, {elapsed:.0f} s)"
            print(said, file=self.stream, flush=True)

    def close(self) -> None:
        if self._pending:
            self.bar.update(self._pending)
            self._pending = 0
        self.bar.close()

    def finish(self, ending: Ending) -> str | None:
        self.close()
        return None

    def abort(self) -> None:
        self.close()
