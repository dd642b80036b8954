"""The ``rlbmi`` commands: each builds its session through the pipeline (``app.runs``) from the parsed flags.

Usage errors (an unknown scenario, a value out of range, an unwritable output) raise ``UsageError`` (exit 2, one
line on stderr, nothing written); each command imports what it needs when it runs. Every output flag of every
command is in one table (``COMMAND_OUTPUTS``), checked by ``check_command_outputs`` before the command starts.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.cli.decoder_args import check_inert_flags as _check_inert_flags
from app.cli.decoder_args import decoder_overrides as _decoder_overrides
from app.cli.decoder_args import flag_spelling
from app.cli.errors import EXIT_FAILED, RunFailed, UsageError
from app.cli.recording_args import check_read_flags, read_options
from app.experiment.outputs import PlanError, check_outputs
from app.runs.options import RunOptions

if TYPE_CHECKING:
    from app.experiment.scenarios import Scenario


FILE, FOLDER = "file", "folder"
OUTPUT_FLAGS: dict[str, str] = {"--save": FILE, "--metrics": FILE, "--summary": FILE, "--nwb": FILE, "--out": FOLDER}
"""Every output flag of every command (but ``study``'s, checked by the study itself) and the kind it writes."""
COMMAND_OUTPUTS: dict[str, tuple[str, ...]] = {
    "run": ("--save", "--metrics"),
    "replay": ("--save", "--metrics", "--summary"),
    "compare": ("--save", "--out"),
    "report": ("--out",),
    "live": ("--save", "--metrics", "--nwb"),
    "recover": ("--nwb",),
}
"""Command -> its output flags: ``check_command_outputs`` checks each, before any work."""
COMMAND_INPUTS: dict[str, tuple[str, ...]] = {
    "replay": ("file",),
    "compare": ("recording",),
    "report": ("replay", "metrics"),
    "recover": ("path",),
}
"""Command -> the attributes of ``args`` naming the files it reads (an output may be none of them)."""


def check_command_outputs(args: argparse.Namespace) -> None:
    """The one output check (``app.experiment.outputs.check_outputs``) of every output flag ``COMMAND_OUTPUTS``
    gives ``args.command``, against each other and the command's inputs: a ``UsageError`` before any work."""
    flags = COMMAND_OUTPUTS.get(getattr(args, "command", None), ())
    given = ((flag, getattr(args, flag.removeprefix("--"), None)) for flag in flags)
    outputs = {flag: Path(path) for flag, path in given if path is not None}
    names = COMMAND_INPUTS.get(args.command, ())
    inputs = [Path(path) for path in (getattr(args, name, None) for name in names) if path is not None]
    folders = [flag for flag in outputs if OUTPUT_FLAGS[flag] == FOLDER]
    try:
        check_outputs(outputs, inputs=inputs, folders=folders)
    except ValueError as error:
        raise UsageError(str(error)) from None


def _check_read_flags(args: argparse.Namespace, source: Path | None) -> None:
    try:
        check_read_flags(args, source)
    except ValueError as error:
        raise UsageError(str(error)) from None


def _load(args: argparse.Namespace, source: Path) -> Any:
    """The recording at ``source``, read with the format flags that apply to it (any other given: refused)."""
    from app.recordings import load_recording

    _check_read_flags(args, source)
    return load_recording(source, read_options(args))


def cmd_scenarios() -> int:
    from app.experiment.scenarios import SCENARIOS

    width = max(len(name) for name in SCENARIOS)
    for scenario in SCENARIOS.values():
        print(f"{scenario.name:<{width}}  {scenario.summary}")
    return 0


@contextlib.contextmanager
def _frozen_heap() -> Iterator[None]:
    """Keep what exists so far (mostly the imported modules' objects: torch alone has ~10^5) out of the cyclic
    garbage collector's full passes during a run: a long run makes a few, each of which would scan all of it
    (~0.1 s apiece). Results are unaffected; the objects are handed back to the collector afterwards."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


@contextlib.contextmanager
def _collector_paused() -> Iterator[None]:
    """The cyclic garbage collector off while a command's heavy modules import: they make ~10^5 long-lived objects
    and almost no garbage, and the full passes over them it would make meanwhile cost ~0.1 s."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def cmd_run(args: argparse.Namespace) -> int:
    with _collector_paused():
        from app.experiment.scenarios import get_scenario
        from app.runs.pipeline import run_recorded
        from app.runs.sources import ScenarioSource
        from decoder.qktd import DivergenceError

    scenario: Scenario = get_scenario(args.scenario)
    options = _run_options(args)
    try:
        given = _decoder_overrides(args)
        scenario = scenario.with_overrides(n_trials=args.trials, decoder=given)
    except ValueError as error:
        raise UsageError(str(error)) from None
    _check_inert_flags(given, scenario.decoder)
    try:
        with _frozen_heap():
            session = run_recorded(ScenarioSource(scenario, args.seed), options=options)
    except PlanError as error:
        raise UsageError(str(error)) from None
    except DivergenceError as error:
        raise RunFailed(str(error)) from None
    print(session.summary_line())
    if session.stop_signal is not None:
        print(f"stopped early after {len(session.trials)} of {scenario.n_trials} trials", file=sys.stderr)
        return 128 + session.stop_signal  # the shell's convention: 130 for SIGINT, 143 for SIGTERM
    return 0


def _run_options(args: argparse.Namespace) -> RunOptions:
    return RunOptions(
        save=args.save,
        serve=args.serve,
        connect=args.connect,
        headless=args.headless,
        projection=args.projection.replace("-", "_"),
        preimage=args.preimage,
        grid_size=args.grid_size,
        frame_every=args.frame_every,
        metrics=getattr(args, "metrics", None),
        progress=not getattr(args, "quiet", False),
    )


def cmd_replay(args: argparse.Namespace) -> int:
    with _collector_paused():
        from app.experiment.replay import replay_summary_line
        from app.recordings import RecordingError
        from app.runs.pipeline import run_recorded
        from app.runs.sources import ReplaySource
        from app.viz.styles import check_action_count
        from decoder.qktd import DivergenceError

    options = _run_options(args)
    try:
        recording = _load(args, args.file)
    except RecordingError as error:
        raise UsageError(str(error)) from None
    try:  # refused before any work, not after the run (the policy view's class ids are uint16)
        check_action_count(len(recording.action_names))
    except ValueError as error:
        raise UsageError(f"{args.file}: {error}") from None
    plan, overrides = _epoch_plan(args, recording)
    _check_epoch_work(plan, recording.n_trials)
    if not plan.single_pass or args.summary is not None:
        return _replay_epochs(args, recording, plan, overrides, options)
    try:
        with _frozen_heap():
            session = run_recorded(ReplaySource(recording, seed=args.seed, decoder=overrides), options=options)
    except PlanError as error:
        raise UsageError(str(error)) from None
    except DivergenceError as error:
        raise RunFailed(str(error)) from None
    print(replay_summary_line(session))
    if session.stop_signal is not None:
        return 128 + session.stop_signal
    return 0


def _epoch_plan(args: argparse.Namespace, recording: object) -> tuple[object, dict[str, object]]:
    """The plan and the decoder settings: the protocol's, overridden by explicit flags; checked here
    (``app.runs.requests.epoch_plan``, as the Python API's ``replay``)."""
    from app.runs.requests import epoch_plan

    try:
        return epoch_plan(
            recording,
            _decoder_overrides(args),
            seed=args.seed,
            protocol=args.protocol,
            epochs=args.epochs,
            runs=args.runs,
            test_fraction=args.test_fraction,
            order=args.order,
            attribution=args.attribution,
            epsilon_decay_epochs=args.epsilon_decay_epochs,
            spell=flag_spelling,
        )
    except ValueError as error:
        raise UsageError(str(error)) from None


def _check_epoch_work(plan: Any, n_trials: int) -> None:
    """Refuse, before any work, a replay that would learn more trials than ``--trials`` may ask of a run."""
    from app.runs.requests import check_epoch_work

    try:
        check_epoch_work(plan, n_trials, spell=flag_spelling)
    except ValueError as error:
        raise UsageError(str(error)) from None


def _replay_epochs(
    args: argparse.Namespace, recording: object, plan: object, overrides: dict[str, object], options: RunOptions
) -> int:
    from app.recordings import RecordingError
    from app.runs.epochs import print_outcome, run_epochs

    try:
        outcome = run_epochs(
            recording,
            plan,
            decoder_settings=overrides,
            options=options,
            summary_path=args.summary,
            draw_runs=args.draw_runs,
            name=f"replay-{recording.source.stem}",
        )
    except PlanError as error:
        raise UsageError(str(error)) from None
    except RecordingError as error:
        raise UsageError(str(error)) from None
    print(
        f"replay-{recording.source.stem}: {plan.runs} run(s) x {plan.epochs} epoch(s), "
        f"{outcome.n_trials} trials learned{outcome.decoder_line(plan)}"
    )
    print_outcome(outcome, plan)
    if outcome.stop_signal is not None:
        return 128 + outcome.stop_signal
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from app.experiment.compare import parse_decoders
    from app.experiment.scenarios import get_scenario
    from app.recordings import RecordingError
    from app.runs.compare import record_to_plan, run_comparison
    from app.runs.plan import plan_outputs
    from app.viz.compare import write_figures

    try:
        names = parse_decoders(args.decoders)
    except ValueError as error:
        raise UsageError(str(error)) from None
    if args.recording is not None and args.trials is not None:
        raise UsageError("--trials applies to a scenario; a recording is replayed whole")
    options = _run_options(args)
    _check_read_flags(args, args.recording)
    scenario = recording = None
    if args.recording is not None:
        try:
            recording = _load(args, args.recording)
        except RecordingError as error:
            raise UsageError(str(error)) from None
        source, n_trials, n_actions = recording.source.stem, recording.n_trials, len(recording.target_labels)
    else:
        try:
            scenario = get_scenario(args.scenario or "paper-exp2").with_overrides(n_trials=args.trials)
        except ValueError as error:
            raise UsageError(str(error)) from None
        source, n_trials, n_actions = scenario.name, scenario.n_trials, scenario.n_targets
    # The layout needs the comparison (one row of maps per decoder): set on the stream once it is run.
    plan = plan_outputs(
        name=f"compare-{source}",
        seed=args.seed,
        options=options,
        n_trials=n_trials,
        n_actions=n_actions,
        blueprint=lambda: None,
    )
    try:
        plan.say_notices()
        comparison = run_comparison(
            names,
            scenario=scenario,
            recording=recording,
            seed=args.seed,
            frames=plan.recording or args.out is not None,
            projection=args.projection.replace("-", "_"),
            preimage=args.preimage,
            grid_size=args.grid_size,
            frame_every=args.frame_every or 1,
        )
        print(comparison.table())
        print(f"how: {comparison.handling()}; one pass over the trials")
        if args.out is not None:
            for path in write_figures(comparison, args.out):
                print(f"figure: {path}" if path.suffix == ".png" else f"table: {path}")
        error = record_to_plan(comparison, plan)
    except BaseException:
        plan.discard()
        raise
    plan.serve_until_stopped(stopped=error is not None)
    if error is not None:
        raise RunFailed(error)
    return 0


def _report_comparison(args: argparse.Namespace) -> int:
    """``rlbmi report --decoders``: the comparison's figures (Fig. 2 overlaid, Fig. 3 per decoder) as PNG."""
    from app.experiment.compare import parse_decoders
    from app.experiment.scenarios import get_scenario
    from app.runs.compare import run_comparison
    from app.viz.compare import write_figures

    if args.metrics is not None or args.trial is not None or _decoder_overrides(args):
        raise UsageError(
            "--decoders re-runs the decoders with their own settings: no --metrics, --trial or decoder flags"
        )
    if args.replay is not None:  # it was ignored: the comparison ran on the scenario instead of the recording
        raise UsageError("--decoders compares on a scenario, not --replay: rlbmi compare --recording FILE --out DIR")
    try:
        names = parse_decoders(args.decoders)
        scenario = get_scenario(args.scenario or "paper-exp2").with_overrides(n_trials=args.trials)
    except ValueError as error:
        raise UsageError(str(error)) from None
    comparison = run_comparison(
        names,
        scenario=scenario,
        seed=0 if args.seed is None else args.seed,
        projection=args.projection.replace("-", "_"),
        preimage=args.preimage,
        grid_size=args.grid_size,
        frame_every=scenario.n_trials,  # only the last trial's frame is drawn
    )
    print(comparison.table())
    for path in write_figures(comparison, args.out):
        print(f"figure: {path}" if path.suffix == ".png" else f"table: {path}")
    return 0


def _check_journal_name(nwb: Path) -> None:
    """The session's journal (``<nwb>.journal``, ``app.live.journal``) must be a name the file system takes."""
    from app.live.journal import journal_path

    journal = journal_path(nwb)
    try:
        limit = os.pathconf(journal.parent if str(journal.parent) else ".", "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    if len(os.fsencode(journal.name)) > limit:
        raise UsageError(f"--nwb {nwb}: its journal {journal.name!r} would be longer than the file system allows")


def cmd_live(args: argparse.Namespace) -> int:
    from app.experiment.scenarios import PAPER_DECODER, merge_decoder_settings
    from app.live.session import LiveConfig, run_live

    options = _run_options(args)  # --nwb, like every output, is checked by check_command_outputs (main)
    if args.nwb is not None:
        _check_journal_name(args.nwb)
    given = _decoder_overrides(args)
    _check_inert_flags(given, merge_decoder_settings(PAPER_DECODER, given))
    try:
        config = LiveConfig(
            neural=args.neural,
            markers=args.markers,
            actions_out=args.actions_out,
            window_secs=args.window_secs,
            target_labels=tuple(label.strip() for label in args.targets.split(",")),
            reward_timeout_secs=args.reward_timeout_secs,
            trials=args.trials,
            seed=args.seed,
            decoder=given,
            nwb=args.nwb,
            connect_secs=args.connect_secs,
        )
    except ValueError as error:
        raise UsageError(str(error)) from None
    live = run_live(config, options)
    print(f"{live.session.scenario.name}: {len(live.session.trials)} trials decided, {len(live.skipped)} skipped")
    if live.session.trials:
        print(live.session.summary_line())
    if options.metrics is not None:
        print(f"metrics: {options.metrics} ({len(live.session.trials)} trials)")
    if live.plan.save is not None and live.plan.recording:
        print(f"recording: {live.plan.save}")
    # A session that failed or was stopped by a signal is not served.
    live.plan.serve_until_stopped(stopped=live.failure is not None or live.session.stop_signal is not None)
    if live.failure is not None:
        print(f"rlbmi live: error: {live.failure}", file=sys.stderr)
        return EXIT_FAILED
    if live.session.stop_signal is not None:
        return 128 + live.session.stop_signal
    return 0


def cmd_stream(args: argparse.Namespace) -> int:
    from app.experiment.scenarios import get_scenario
    from app.live.stream import StreamConfig, open_subject, run_stream
    from app.recordings import RecordingError

    try:
        config = StreamConfig(
            neural=args.neural,
            markers=args.markers,
            actions=args.actions,
            speed=args.speed,
            bin_secs=args.bin_secs,
            reward_markers=args.reward_markers,
            trials=args.trials,
            seed=args.seed,
            wait_secs=args.wait_secs,
        )
        scenario = None
        if args.scenario is not None:  # --trials as for run: the same trials as `rlbmi run --trials N`
            scenario = get_scenario(args.scenario).with_overrides(n_trials=args.trials)
        check_read_flags(args, args.recording)  # (a ValueError: the usage error below)
        subject = open_subject(scenario=scenario, recording=args.recording, seed=args.seed, options=read_options(args))
    except (ValueError, RecordingError) as error:
        raise UsageError(str(error)) from None
    stop, signals = _stop_on_signal()
    try:
        run_stream(subject, config, stop=stop)
    except ValueError as error:
        raise UsageError(str(error)) from None
    return 128 + signals[0] if signals else 0


def _stop_on_signal() -> tuple[threading.Event, list[int]]:
    """An event set by SIGINT / SIGTERM (the stream ends its trial, sends ``end`` and closes), and the signal."""
    stop, received = threading.Event(), []

    def handle(signum: int, _frame: object) -> None:
        received.append(signum)
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, handle)
    return stop, received


def cmd_report(args: argparse.Namespace) -> int:
    from app.experiment.scenarios import get_scenario
    from app.runs.report import write_report

    _check_read_flags(args, args.replay)
    if args.decoders is not None:
        return _report_comparison(args)

    given = _decoder_overrides(args)  # checked once, for every branch below
    rerun = [args.scenario, args.seed, args.trials, args.trial, *given.values()]
    if args.metrics is not None and any(value is not None for value in rerun):
        raise UsageError(
            "--metrics draws Fig. 2 from a table; --scenario, --seed, --trials, --trial and the decoder flags "
            "re-run a session: give one or the other"
        )
    if args.replay is not None and (args.metrics is not None or args.scenario is not None or args.trials is not None):
        raise UsageError("--replay draws a recorded session: --metrics, --scenario and --trials do not apply to it")
    scenario = None
    recording = None
    if args.replay is not None:
        from app.experiment.replay import replay_scenario
        from app.recordings import RecordingError

        try:
            recording = _load(args, args.replay)
        except RecordingError as error:
            raise UsageError(str(error)) from None
        scenario = replay_scenario(recording, decoder=given)
        _check_inert_flags(given, scenario.decoder)
    elif args.metrics is None:
        try:
            scenario = get_scenario(args.scenario or "paper-exp2").with_overrides(n_trials=args.trials, decoder=given)
        except ValueError as error:
            raise UsageError(str(error)) from None
        _check_inert_flags(given, scenario.decoder)
    try:
        report = write_report(
            out_dir=args.out,
            scenario=scenario,
            seed=0 if args.seed is None else args.seed,
            metrics=args.metrics,
            replay=recording,
            trial=args.trial,
            projection=args.projection.replace("-", "_"),
            preimage=args.preimage,
            grid_size=args.grid_size,
        )
    except ValueError as error:
        raise UsageError(str(error)) from None
    print(report.summary)
    for path in report.paths:
        print(f"figure: {path}")
    for message in report.messages:
        print(message)
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    from app.cli.study import main as study_main
    from app.study.spec import SpecError

    try:
        return study_main(args)
    except SpecError as error:
        raise UsageError(str(error)) from None


def cmd_default() -> int:
    """``rlbmi`` alone: record paper-exp2 to recordings/ and open it in the viewer where a display exists."""
    from app.experiment.scenarios import get_scenario
    from app.runs.pipeline import run_recorded
    from app.runs.plan import open_in_viewer
    from app.runs.sources import ScenarioSource

    path = Path("recordings") / "paper-exp2.rrd"
    path.parent.mkdir(exist_ok=True)
    session = run_recorded(ScenarioSource(get_scenario("paper-exp2"), 0), options=RunOptions(save=path, headless=True))
    print(session.summary_line())
    open_in_viewer(path)
    return 0
