"""One run end to end: the closed loop, the per-trial analysis, the Rerun recording and the metrics table.

A run is a plan of outputs made once (``plan_outputs``: the viewer, the frame rate, the sinks, the temporary
files) and small observers the loop calls per trial, each testable alone: ``LiveAttribution`` (who failed, as the
run goes; ``app.experiment.live_attribution``), ``RecorderObserver`` (the analysis frame and the trial to the
recorder process), ``MetricsObserver`` (the table, written once at the end, atomically) and ``ProgressObserver``
(the bar). The loop
(``app.experiment.loop``) knows nothing of Rerun. When nothing is recorded (``--headless`` without ``--save``, or
``RERUN=off``) no analysis frame is computed and no Rerun call is made.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import psutil
from tqdm import tqdm

from app.analysis.attribution import SessionAttribution
from app.cli.options import RunOptions
from app.cli.signals import Skipped, StopNow, StopOnSignal, hold_signals
from app.experiment.live_attribution import LiveAttribution, summary_markdown
from app.experiment.loop import derived_seed, trials
from app.experiment.metrics import write_table
from app.experiment.outputs import OutputError, PlanError, check_outputs, commit, discard, make_temp
from app.experiment.records import Session, TrialRecord
from app.experiment.scenarios import REPLAY_TASK, TWO_TARGET_TASK, Scenario, decoder_name
from app.viz.display import has_display, recording_disabled_by_env
from decoder import DECODERS, Decoder
from sim import center_out_targets

if TYPE_CHECKING:
    from app.analysis.projection import ProjectionTracker
    from app.recordings import RecordedSession
    from app.viz.recorder import RecorderProcess, Stream

AUTO_FRAMES = 500
"""Longer runs log their heavy frames (Q images, projections) on about this many trials unless told otherwise."""


HEAVY_FRAMES_BUDGET_BYTES = 64 << 20
"""...and on no more trials than keep their Q images and policy (float32 per action, one class image) within
this many bytes: 8 actions on a 128 grid make a frame of ~540 KB, so ~120 frames (a long 8-target replay stays
under 100 MB)."""


def auto_frame_every(n_trials: int, *, n_actions: int, grid_size: int) -> int:
    """The heavy-frame stride of a run of ``n_trials`` when ``--frame-every`` is not given (1: every trial)."""
    frame_bytes = (4 * n_actions + 1) * grid_size * grid_size
    frames = max(1, min(AUTO_FRAMES, HEAVY_FRAMES_BUDGET_BYTES // frame_bytes))
    return max(1, math.ceil(n_trials / frames))


LIGHT_MOTION_STRIDE = 6
"""Every k-th frame of the arm's motion on the trials of a long run that get no heavy frame."""

Q_IMAGE_COPIES = 8
"""Copies of one frame's Q images alive at once (torch, numpy, pickled, unpickled, Rerun's encoding...)."""


def decoder_description(settings: dict[str, object]) -> str:
    """What the recording's description says of the decoder: its kind and its settings."""
    name = decoder_name(settings)
    kind = {
        "qktd": "Q-learning via KTD(lambda) with a Gaussian kernel",
        "linear": "Q-learning with a linear value function per action",
        "mlp": "Q-learning with an MLP value function (DiGiovanna et al. 2009)",
        "supervised": "supervised LDA refit from the true targets, NOT a reinforcement learner (the data's bound)",
    }.get(name, DECODERS[name].label if name in DECODERS else name)
    values = ", ".join(f"{k} = {v}" for k, v in settings.items() if k != "decoder")
    return f"{kind}; {values}" if values else kind


def describe(scenario: Scenario, seed: int) -> str:
    settings = decoder_description(scenario.decoder)
    return f"""# RLBMI closed loop: `{scenario.name}`, seed {seed}

{scenario.purpose}

- **Task**: {scenario.task}, {scenario.n_trials} trials.
- **Decoder**: {settings}.
- **Subject**: simulated; lapses (distraction) are ground truth the decoder never sees.

"""


def describe_replay(recording: RecordedSession, scenario: Scenario) -> str:
    """The markdown description of a replayed recording."""
    settings = decoder_description(scenario.decoder)
    outcomes = "with its recorded outcomes beside the replayed ones" if recording.outcomes is not None else ""
    return f"""# Replay of `{recording.source.name}` ({recording.format.upper()})

{recording.n_trials} recorded trials of {recording.n_units} units, targets {", ".join(recording.target_labels)},
replayed through the decoder as if in closed loop (reward +1 when the decoded action is the recorded target)
{outcomes}. The state of a trial is each unit's firing rate over the window after its go cue.

- **Decoder**: {settings}.
- There is no ground-truth lapse for real data; no arm is simulated.
"""


@dataclass
class OutputPlan:
    """What a run writes and where, decided once before the first trial."""

    stream: Stream | None
    """The recording's sinks (a file sink writes ``save_temp``); None when nothing is recorded."""
    save: Path | None
    """The .rrd the recording is renamed to once complete; None: no file."""
    save_temp: Path | None
    """The unique temporary file the recorder writes, beside ``save``."""
    metrics: Path | None
    """The per-trial table, written once at the end."""
    frame_every: int
    """Heavy frames (Q images, projections) every this many trials."""
    notices: list[str] = field(default_factory=list)
    """Lines said on stderr before the first trial."""

    def discard(self) -> None:
        """Remove what was not committed (the temporary recording) and stop the web server."""
        discard(self.save_temp)
        if self.stream is not None:
            self.stream.close()

    @property
    def recording(self) -> bool:
        """Whether anything is recorded (a file, a viewer, a web viewer)."""
        return self.stream is not None and self.stream.enabled

    @property
    def served_at(self) -> str | None:
        """The web viewer's URL of ``--serve``, else None."""
        return None if self.stream is None else self.stream.served_at


def plan_outputs(scenario: Scenario, *, seed: int, options: RunOptions, names: tuple[str, ...]) -> OutputPlan:
    """Choose the viewer, the frame rate and the sinks; check the memory a frame takes; start a ``--serve`` server.

    Raises ``PlanError`` (exit 2) or ``ViewerError`` (no viewer at ``--connect``: exit 1), before any trial.
    """
    notices: list[str] = []
    save = options.save
    spawn = False
    wants_viewer = not options.headless and options.serve is None and options.connect is None
    if wants_viewer and save is None:
        if has_display():
            spawn = True
        else:
            save = Path("recordings") / f"{scenario.name}-seed{seed}.rrd"
            save.parent.mkdir(exist_ok=True)
            outputs = {"--save": save, **({"--metrics": options.metrics} if options.metrics else {})}
            try:
                check_outputs(outputs)
            except ValueError as error:
                raise PlanError(str(error)) from None
            notices.append(f"no display for the viewer here: saving the recording to {save} instead")
    recording = not recording_disabled_by_env() and bool(save or options.serve or options.connect or spawn)
    if recording_disabled_by_env() and (save or options.serve or options.connect or spawn):
        notices.append("RERUN=off: nothing is recorded")
        save = None
    frame_every = options.frame_every or 1
    if options.frame_every is None:
        frame_every = auto_frame_every(scenario.n_trials, n_actions=len(names), grid_size=options.grid_size)
        if recording and frame_every > 1:
            notices.append(
                f"{scenario.n_trials} trials: logging the Q images and projections every {frame_every} trials "
                f"(--frame-every to choose)"
            )
    if recording:
        _check_frame_memory(options.grid_size, len(names))
    if not recording:  # nothing to record: Rerun, the projection and the recorder are not even imported
        return OutputPlan(None, None, None, options.metrics, frame_every, notices)
    # Imported here so that a headless run starts without Rerun, scikit-learn and scikit-image (start-up time).
    from app.viz.recorder import open_stream
    from app.viz.recording import build_blueprint

    save_temp = stream = None
    try:
        with hold_signals():  # a Ctrl-C between creating the file and naming it would leave it behind
            save_temp = make_temp(save) if save is not None else None
        stream = open_stream(
            recording_id=f"{scenario.name}-seed{seed}-{derived_seed(seed, 99):08x}",
            blueprint=build_blueprint(
                names, arm=scenario.task != REPLAY_TASK, projection=options.projection, grid_size=options.grid_size
            ),
            save=None if save_temp is None else str(save_temp),
            serve=options.serve,
            connect=options.connect,
            spawn=spawn,
        )
        return OutputPlan(stream, save, save_temp, options.metrics, frame_every, notices)
    except BaseException:
        if stream is not None:
            stream.close()
        discard(save_temp)
        raise


def _check_frame_memory(grid_size: int, n_actions: int) -> None:
    needed = Q_IMAGE_COPIES * n_actions * grid_size * grid_size * 8
    available = psutil.virtual_memory().available
    if needed > available // 2:
        most = math.isqrt(available // 2 // (Q_IMAGE_COPIES * n_actions * 8))
        raise PlanError(
            f"--grid-size {grid_size}: {n_actions} Q images of {grid_size}x{grid_size} need about "
            f"{needed / 2**30:.1f} GiB, more than half the free memory ({available / 2**30:.1f} GiB); "
            f"at most {most} here"
        )


class RecorderObserver:
    """Per trial: the analysis frame (the projection of the states so far) and the trial, sent to the recorder.

    The recorder process starts at the first trial (it needs the session's names and arm). ``close`` commits the
    saved recording when it is whole and returns why not otherwise.
    """

    def __init__(self, plan: OutputPlan, *, options: RunOptions, n_trials: int, description: str) -> None:
        self.plan = plan
        self.n_trials = n_trials
        self.description = description
        self.enabled = plan.recording
        self.projection, self.grid_size = options.projection, options.grid_size
        self.tracker: ProjectionTracker | None = None
        if self.enabled:  # imported only when something is recorded (see ``plan_outputs``)
            from app.analysis.projection import ProjectionTracker

            self.tracker = ProjectionTracker(options.projection, grid_size=options.grid_size)
        self.recorder: RecorderProcess | None = None
        self.started = False
        """Whether the recorder process has been started (a trial was sent)."""

    def observe(self, record: TrialRecord, decoder: Decoder, session: Session, who: LiveAttribution) -> None:
        if not self.enabled or self.tracker is None:
            return
        if self.recorder is None:
            from app.viz.recorder import RecorderProcess
            from app.viz.recording import scenario_events

            self.recorder = RecorderProcess(
                self.plan.stream,
                action_names=session.action_names,
                target_labels=session.target_labels,
                arm=session.arm_scene,
                description=self.description,
                projection=self.projection,
                grid_size=self.grid_size,
                scenario_events=scenario_events(session.scenario),
            )
            self.started = True
        if self.recorder.failure is not None:
            return  # given up (said at the end); the run goes on and its table stays whole
        self.tracker.observe(record.state, target=record.target, success=record.success)
        heavy = record.trial % self.plan.frame_every == 0 or record.trial == self.n_trials
        frame = self.tracker.frame(decoder, trial=record.trial) if heavy else None
        # Light trials of a long run show the arm's motion at a few frames only.
        self.recorder.log_trial(
            record,
            frame,
            motion_stride=1 if heavy else LIGHT_MOTION_STRIDE,
            attribution=who.live(with_separability=heavy),
        )

    def summary(self, markdown: str, *, trial: int) -> None:
        if self.recorder is not None:
            self.recorder.log_summary(markdown, trial=trial)

    def close(self) -> str | None:
        """Close the recorder; rename the saved recording into place when whole. Returns an error line or None.

        A viewer that went away (a gRPC error) is said on stderr and does not fail the run; the file is still kept.
        """
        failure = self.recorder.close() if self.recorder is not None else None
        self.recorder = None
        if failure is not None and "grpc" in failure.lower() and "file" not in failure.lower():
            print(f"viewer: {failure}", file=sys.stderr)
            failure = None
        plan = self.plan
        if plan.save is None or plan.save_temp is None:
            return None if failure is None else f"the recording failed: {failure}"
        if failure is None and self.started:
            try:
                commit(plan.save_temp, plan.save)
                plan.save_temp = None
                return None
            except OSError as error:
                failure = error.strerror or str(error)
        discard(plan.save_temp)
        plan.save_temp = None
        if failure is None:
            return None  # no trial was recorded: nothing to save, the old file stays
        return f"could not write the recording {plan.save}: {_reason(failure)} (the old file, if any, is kept)"

    def hurry(self) -> None:
        """The run is stopping: a recorder that takes nothing is given up sooner (``HURRY_STALL_SECS``)."""
        if self.recorder is not None:
            self.recorder.hurry()

    def abort(self) -> None:
        """On an error or a hard stop: end the recorder child; nothing it wrote is kept."""
        if self.recorder is not None:
            self.recorder.kill()
            self.recorder = None


def _reason(failure: str) -> str:
    """A file sink's error, told as the OS tells it (``... (os error 28)`` -> "No space left on device")."""
    found = re.search(r"\(os error (\d+)\)", failure)
    return os.strerror(int(found.group(1))) if found else failure


class MetricsObserver:
    """Per trial: the record kept for the table; at the end, the table written once, whole, atomically."""

    def __init__(self, path: Path | None, action_names: tuple[str, ...], *, recorded: bool = False) -> None:
        self.path = path
        self.action_names = action_names
        self.recorded = recorded
        self.records: list[TrialRecord] = []

    def observe(self, record: TrialRecord) -> None:
        if self.path is not None:
            self.records.append(record)

    def write(self, attribution: SessionAttribution) -> str | None:
        """Write the table of the trials observed; returns an error line (the old file kept) or None."""
        if self.path is None:
            return None
        try:
            write_table(self.path, self.records, self.action_names, attribution=attribution, recorded=self.recorded)
        except OutputError as error:
            return f"{error} (the old file, if any, is kept)"
        return None


PROGRESS_STEPS = 1000
"""The bar moves in at most this many steps: a tqdm update per trial is a microsecond or two of a long run's."""


class ProgressObserver:
    """The progress bar (shown on runs longer than a couple of seconds), moved every ``every`` trials."""

    def __init__(self, n_trials: int, *, enabled: bool) -> None:
        self.bar = tqdm(total=n_trials, unit="trial", delay=2.0, disable=not enabled, leave=False)
        self.every = max(1, n_trials // PROGRESS_STEPS)
        self._pending = 0

    def observe(self) -> None:
        self._pending += 1
        if self._pending >= self.every:
            self.bar.update(self._pending)
            self._pending = 0

    def close(self) -> None:
        if self._pending:
            self.bar.update(self._pending)
            self._pending = 0
        self.bar.close()


def run_recorded(
    scenario: Scenario,
    *,
    seed: int,
    options: RunOptions,
    loop: Iterator[tuple[TrialRecord, Decoder, Session]] | None = None,
    action_names: tuple[str, ...] | None = None,
    description: str | None = None,
) -> Session:
    """Run ``scenario`` with ``seed``; record and write what ``options`` ask for.

    ``loop`` replaces the simulated closed loop (a replay of a recorded session yields the same triples).
    Outputs are written whole or not at all (``app.experiment.outputs``); the recording holds every trial of the
    table. Raises ``OutputError`` (exit 1) after the run when an output could not be written, ``StopNow`` on a
    hard stop (a second signal) or a signal before the first trial.
    """
    names = action_names or _action_names(scenario)
    recorder: RecorderObserver | None = None
    progress: ProgressObserver | None = None
    session: Session | None = None
    errors: list[str] = []
    finished = False
    plan = plan_outputs(scenario, seed=seed, options=options, names=names)
    try:  # from here on, every way out stops the children and removes what was not committed
        loop = loop if loop is not None else trials(scenario, seed)  # builds the subject, the arm, the decoder
        for notice in plan.notices:
            print(notice, file=sys.stderr)
        if plan.stream is not None:
            plan.stream.announce()
        who = LiveAttribution()
        recorder = RecorderObserver(
            plan, options=options, n_trials=scenario.n_trials, description=description or describe(scenario, seed)
        )
        metrics = MetricsObserver(options.metrics, names, recorded=options.recorded_outcomes)
        progress = ProgressObserver(scenario.n_trials, enabled=options.progress)
        with StopOnSignal(on_signal=recorder.hurry) as stop:
            for record, decoder, session in loop:
                who.observe(record)
                recorder.observe(record, decoder, session, who)  # the trial reaches the recorder before its row
                metrics.observe(record)
                progress.observe()
                if stop.signum is not None:
                    break  # the trial in progress has ended and is kept: stop here, write everything below
            loop.close()
            progress.close()
            if session is None:
                raise StopNow(stop.signum or signal.SIGINT)  # stopped before the first trial: nothing to write
            attribution = _final_attribution(who, session, stop)
            recorder.summary(summary_markdown(session, attribution), trial=session.trials[-1].trial)
            errors += [e for e in (recorder.close(), metrics.write(attribution)) if e is not None]
            if stop.signum is not None:  # during the trials, the hindsight attribution or the writing
                session.interrupted, session.stop_signal = True, stop.signum
            finished = True
    finally:
        if loop is not None:
            loop.close()
        if progress is not None:
            progress.close()
        if not finished and recorder is not None:
            recorder.abort()
        if not finished or plan.served_at is None:
            plan.discard()
    if options.metrics is not None and not any(str(options.metrics) in e for e in errors):
        print(f"metrics: {options.metrics} ({len(session.trials)} trials)")
    if plan.save is not None and not any("recording" in e for e in errors):
        print(f"recording: {plan.save}")
    if plan.served_at is not None:
        _serve_until_stopped(plan, stopped=session.stop_signal is not None or bool(errors))
    if errors:
        raise OutputError("; ".join(errors))
    return session


def _final_attribution(who: LiveAttribution, session: Session, stop: StopOnSignal) -> SessionAttribution:
    """Both forms of attribution; a signal during the hindsight form skips it (its column is left empty)."""
    if stop.signum is not None:
        print(
            f"the hindsight attribution of {len(session.trials)} trials comes first (again to skip it)",
            file=sys.stderr,
        )
    stop.stopping_message = "stopping once the outputs are written (again to stop at once, writing nothing)"
    try:
        with stop.skippable():
            return who.session_attribution(session)
    except Skipped as signal_name:
        print(
            f"{signal_name}: the hindsight attribution is skipped; the table is written whole with an empty "
            "attribution column (attribution_causal is complete)",
            file=sys.stderr,
        )
        return who.causal_only(session)


def _serve_until_stopped(plan: OutputPlan, *, stopped: bool) -> None:
    """Keep the ``--serve`` web viewer up until Ctrl-C / SIGTERM (at once when the run was stopped), then end it."""
    try:
        if not stopped:
            print("serving the recording (Ctrl-C to stop)", file=sys.stderr, flush=True)
            with StopOnSignal(quiet=True) as stop:
                while stop.signum is None and plan.stream.server.poll() is None:
                    time.sleep(0.2)
    finally:
        plan.discard()


def _action_names(scenario: Scenario) -> tuple[str, ...]:
    if scenario.task == TWO_TARGET_TASK:
        return ("left", "right")

    return tuple(spec.action_name for spec in center_out_targets(scenario.n_targets))


def open_in_viewer(path: Path) -> None:
    """Open a saved recording in the native viewer where a display exists; otherwise say how to open it."""
    if has_display():
        from app.viz.recorder import rerun_binary

        subprocess.Popen([rerun_binary(), str(path)], start_new_session=True, env=dict(os.environ))
        print(f"opened {path} in the Rerun viewer")
    else:
        print(f"no display here: open the recording with `rerun {path}` (or `rerun --web-viewer {path}`)")
