"""The session pipeline: a source, its decoder, a list of observers and an output plan, run the one way.

``run_recorded`` is what ``rlbmi run`` and ``rlbmi replay`` do (and, through the same observers, the report, a
comparison, a study's runs, the live observer process and the multi-epoch replay): plan the outputs, feed every
trial to the observers, compute both forms of the attribution at the end, let each observer write what it
writes, say where the files are. ``drive`` is the loop alone, for a caller that only needs the session and its
attribution (a comparison, the report, a study's worker).

Outputs are written whole or not at all (``app.experiment.outputs``). Signals (``app.runs.signals``): the first
SIGINT / SIGTERM stops at the end of the current trial and everything finished is written; during the hindsight
attribution it skips that; a second one stops at once, writing nothing new.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

from app.analysis.attribution import SessionAttribution
from app.experiment.outputs import OutputError
from app.experiment.records import Session
from app.runs.observers import (
    AttributionObserver,
    Ending,
    FrameObserver,
    MetricsObserver,
    Observer,
    ProgressObserver,
    RecorderObserver,
    Step,
)
from app.runs.options import RunOptions
from app.runs.plan import OutputPlan, plan_outputs
from app.runs.signals import Skipped, StopNow, StopOnSignal
from app.runs.sources import Source

__all__ = ["SessionResult", "drive", "final_attribution", "run_recorded", "standard_observers"]


@dataclass(frozen=True, eq=False)
class SessionResult:
    """A finished session and both forms of its attribution (what ``drive`` returns)."""

    session: Session
    attribution: SessionAttribution


def drive(
    steps: Iterator[Step], observers: Sequence[Observer] = (), *, attribution: AttributionObserver | None = None
) -> SessionResult:
    """Feed every step to ``attribution`` (made here when not given) and ``observers``; both forms at the end.

    For sessions without outputs of their own (a comparison's decoders, the report, a study's runs): each
    observer's ``finish`` is called with the ending, and an error it returns raises ``OutputError``."""
    who = attribution if attribution is not None else AttributionObserver()
    everyone = [who, *(o for o in observers if o is not who)]
    session = None
    try:
        for step in steps:
            session = step.session
            for observer in everyone:
                observer.observe(step)
    except BaseException:
        for observer in everyone:
            observer.abort()
        raise
    finally:
        steps.close()
    if session is None:
        raise ValueError("the source gave no trial")
    ending = Ending(session, who.final(session))
    errors = [e for e in (o.finish(ending) for o in everyone) if e is not None]
    if errors:
        raise OutputError("; ".join(errors))
    return SessionResult(session, ending.attribution)


def standard_observers(
    source: Source, plan: OutputPlan, options: RunOptions, *, description: str | None = None
) -> tuple[AttributionObserver, RecorderObserver | None, ProgressObserver, list[Observer]]:
    """The observers of a recorded session: attribution, frames and recorder (when recording), table, progress."""
    who = AttributionObserver()
    observers: list[Observer] = [who]
    recorder = None
    if plan.recording:
        frames = FrameObserver(options.projection, options.grid_size, preimage=options.preimage)
        recorder = RecorderObserver(
            plan,
            options=options,
            description=description or source.description(),
            frames=frames,
            attribution=who,
            arm=source.arm,
        )
        observers += [frames, recorder]
    if options.metrics is not None:
        observers.append(MetricsObserver(options.metrics, source.action_names, recorded=source.recorded))
    progress = ProgressObserver(source.n_trials, enabled=options.progress)
    observers.append(progress)
    return who, recorder, progress, observers


def run_recorded(source: Source, *, options: RunOptions, extra: Iterable[Observer] = ()) -> Session:
    """Run ``source``; record and write what ``options`` ask for (``extra``: more observers, after the others).

    Raises ``PlanError`` (exit 2) before any trial for outputs that cannot be made, ``OutputError`` (exit 1)
    after the session when an output could not be written, ``StopNow`` on a hard stop (a second signal) or a
    signal before the first trial.
    """
    plan = plan_outputs(
        name=source.name,
        seed=source.seed,
        options=options,
        n_trials=source.n_trials,
        n_actions=len(source.action_names),
        blueprint=lambda: _blueprint(source, options),
    )
    observers: list[Observer] = []
    steps: Iterator[Step] | None = None
    session: Session | None = None
    errors: list[str] = []
    finished = False
    try:  # from here on, every way out stops the children and removes what was not committed
        steps = source.steps(plan.frame_every)
        plan.say_notices()
        who, recorder, progress, observers = standard_observers(source, plan, options)
        observers += list(extra)
        with StopOnSignal(on_signal=recorder.hurry if recorder is not None else None) as stop:
            for step in steps:
                session = step.session
                for observer in observers:
                    observer.observe(step)  # the trial reaches the recorder before its row
                if stop.signum is not None:
                    break  # the trial in progress has ended and is kept: stop here, write everything below
            steps.close()
            progress.close()
            if session is None:
                raise StopNow(stop.signum or signal.SIGINT)  # stopped before the first trial: nothing to write
            ending = Ending(session, final_attribution(who, session, stop), stop.signum)
            errors = [e for e in (o.finish(ending) for o in observers) if e is not None]
            if stop.signum is not None:  # during the trials, the hindsight attribution or the writing
                session.interrupted, session.stop_signal = True, stop.signum
            finished = True
    finally:
        if steps is not None:
            steps.close()
        if not finished:
            for observer in observers:
                observer.abort()
        if not finished or plan.served_at is None:
            plan.discard()
    _say_outputs(plan, options, session, errors)
    if plan.served_at is not None:
        plan.serve_until_stopped(stopped=session.stop_signal is not None or bool(errors))
    if errors:
        raise OutputError("; ".join(errors))
    return session


def _blueprint(source: Source, options: RunOptions) -> object:
    return session_blueprint(source.action_names, arm=source.arm, options=options)


def session_blueprint(action_names: Sequence[str], *, arm: bool, options: RunOptions) -> object:
    """The recording's layout for a session with these actions, on the options' projection and grid (run, replay
    and live alike: a live session's planes are laid out for its own grid size)."""
    from app.viz.blueprint import build_blueprint  # Rerun: only when something is recorded

    return build_blueprint(action_names, arm=arm, projection=options.projection, grid_size=options.grid_size)


def _say_outputs(plan: OutputPlan, options: RunOptions, session: Session, errors: list[str]) -> None:
    if options.metrics is not None and not any(str(options.metrics) in e for e in errors):
        print(f"metrics: {options.metrics} ({len(session.trials)} trials)")
    if plan.save is not None and not any("recording" in e for e in errors):
        print(f"recording: {plan.save}")


def final_attribution(who: AttributionObserver, session: Session, stop: StopOnSignal) -> SessionAttribution:
    """Both forms of attribution; a signal during the hindsight form skips it (its column is left empty)."""
    if stop.signum is not None:
        print(
            f"the hindsight attribution of {len(session.trials)} trials comes first (again to skip it)",
            file=sys.stderr,
        )
    stop.stopping_message = "stopping once the outputs are written (again to stop at once, writing nothing)"
    try:
        with stop.skippable():
            return who.final(session)
    except Skipped as signal_name:
        print(
            f"{signal_name}: the hindsight attribution is skipped; the table is written whole with an empty "
            "attribution column (attribution_causal is complete)",
            file=sys.stderr,
        )
        return who.causal_only(session)
