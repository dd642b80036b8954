"""The ``rlbmi`` command line: list scenarios, run one in closed loop and write its metrics table.

Usage errors (an unknown scenario, a value out of range, an unwritable output) exit with code 2 and one line
on stderr; nothing is written then.

Building the parser imports nothing heavy (no numpy, gymnasium or torch: ``rlbmi --help`` answers at once); each
command imports what it needs when it runs, the scenario presets (which import ``sim``) included.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from app.experiment.outputs import OutputError, PlanError, check_outputs, viewer_url
from app.runs.options import RunOptions
from app.runs.signals import StopNow, install_startup_handlers
from checks import MAX_TRIALS, STEP_SIZE_MAX, parse_int, parse_real
from decoder.names import (
    ACTIVATIONS,
    DECODER_NAMES,
    DEFAULT_DECODER,
    KERNEL_SIZE_RULES,
    NORMALIZATIONS,
    TIE_BREAKING,
)

if TYPE_CHECKING:
    from app.experiment.scenarios import Scenario

EXIT_USAGE = 2
EXIT_FAILED = 1
"""An output could not be written (full disk...) or no viewer answered: one line, the old files kept."""

MIN_GRID, MAX_GRID = 2, 4096
"""``--grid-size`` bounds: a Q image needs 2 nodes per axis; past 4096 one image is > 128 MiB (more is refused
earlier still when the free memory cannot hold a frame's images, see ``app.cli.driver.plan_outputs``)."""


class UsageError(Exception):
    """A problem with what the user asked for: reported in one line, exit code 2."""


class RunFailed(Exception):
    """The run could not go on (e.g. the decoder diverged): one line, exit code 1, old outputs kept."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``rlbmi run: error: ...``), not the usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ------------------------------------------------------------- value types
# The checks and their messages are the workbench's (``checks``); argparse names the flag in front of them.
def _typed(parse: Callable[..., Any], text: str, **bounds: Any) -> Any:
    try:
        return parse(text, **bounds)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def positive_int(text: str) -> int:
    return _typed(parse_int, text, low=0, low_open=True)


def trial_count(text: str) -> int:
    value = positive_int(text)
    if value > MAX_TRIALS:
        raise argparse.ArgumentTypeError(f"must be <= {MAX_TRIALS:,}, got {text}")
    return value


def grid_size_arg(text: str) -> int:
    return _typed(parse_int, text, low=MIN_GRID, high=MAX_GRID)


def connect_url(text: str) -> str:
    try:
        return viewer_url(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error).removeprefix(f"--connect {text!r} ")) from None


def seed_int(text: str) -> int:
    return _typed(parse_int, text, low=0)


def positive_float(text: str) -> float:
    return _typed(parse_real, text, low=0.0, low_open=True)


def nonnegative_float(text: str) -> float:
    return _typed(parse_real, text, low=0.0)


def unit_float(text: str) -> float:
    return _typed(parse_real, text, low=0.0, high=1.0)


KERNEL_SIZE_MIN = 1e-150
"""``--kernel-size`` at least this: below about 1e-154 its square underflows (the decoder's own bound)."""


def kernel_size_arg(text: str) -> float | str:
    if text == "adaptive":
        return text
    try:
        value = positive_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be a number > 0 or 'adaptive', got {text!r}") from None
    if value < KERNEL_SIZE_MIN:
        raise argparse.ArgumentTypeError(f"must be >= {KERNEL_SIZE_MIN:g} (its square underflows), got {text}")
    return value


def step_size_arg(text: str) -> float:
    value = positive_float(text)
    if value >= STEP_SIZE_MAX:
        raise argparse.ArgumentTypeError(
            f"must be in (0, {STEP_SIZE_MAX:g}): larger steps make Q grow without bound, got {text}"
        )
    return value


def layer_sizes(text: str) -> list[int]:
    try:
        sizes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected layer sizes like 16 or 32,16, got {text!r}") from None
    if not sizes or min(sizes) <= 0:
        raise argparse.ArgumentTypeError(f"expected positive layer sizes like 16 or 32,16, got {text!r}")
    return sizes


def nonnegative_int(text: str) -> int:
    return _typed(parse_int, text, low=0)


def window_ms_arg(text: str) -> tuple[int, int]:
    parts = text.split(":")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"expected START:END in whole ms, got {text!r}")
    start, end = int(parts[0]), int(parts[1])
    if end <= start:
        raise argparse.ArgumentTypeError(f"END must exceed START, got {text!r}")
    return start, end


def scenario_name(text: str) -> str:
    from app.experiment.scenarios import SCENARIOS  # the presets import sim: only when a scenario is named

    if text not in SCENARIOS:
        raise argparse.ArgumentTypeError(f"unknown scenario {text!r}; choose one of: {', '.join(SCENARIOS)}")
    return text


# ---------------------------------------------------------------- parsers
# Decoder flags -> the decoder parameter they set (``decoder_params`` says which decoder has which).
DECODER_FLAGS = {
    "step_size": "--step-size",
    "discount": "--discount",
    "trace_decay": "--trace-decay",
    "kernel_size": "--kernel-size",
    "quantization": "--quantization",
    "epsilon": "--epsilon",
    "hidden_sizes": "--hidden-sizes",
    "activation": "--activation",
    "replay_size": "--replay-size",
    "shrinkage": "--shrinkage",
    "kernel_size_rule": "--kernel-size-rule",
    "kernel_size_factor": "--kernel-size-factor",
    "tie_breaking": "--tie-breaking",
    "epsilon_decay": "--epsilon-decay",
    "epsilon_decay_every": "--epsilon-decay-every",
    "normalization": "--normalization",
}


def add_decoder_args(parser: argparse.ArgumentParser) -> None:
    """Decoder flags, named as the decoder's hyperparameters; unset ones take the scenario's values."""
    group = parser.add_argument_group("decoder; defaults are the scenario's (the paper's Q-KTD)")
    group.add_argument(
        "--decoder",
        choices=DECODER_NAMES,
        help="qktd (the paper's, default), linear, mlp, or supervised (told the true targets: NOT reinforcement "
        "learning, the data's bound)",
    )
    group.add_argument("--step-size", type=step_size_arg, help="eta in (0, 2) (paper: 0.5)")
    group.add_argument("--discount", type=unit_float, help="gamma in [0, 1] (paper: 1)")
    group.add_argument("--trace-decay", type=unit_float, help="lambda in [0, 1] (paper: 0)")
    group.add_argument("--kernel-size", type=kernel_size_arg, help="h > 0, or 'adaptive' (paper's rule; default)")
    group.add_argument("--quantization", type=nonnegative_float, help="QKLMS merge distance in Hz; 0 = off (paper)")
    group.add_argument("--epsilon", type=unit_float, help="exploration rate; 0 = greedy (paper)")
    group.add_argument("--hidden-sizes", type=layer_sizes, help="mlp: units per hidden layer, e.g. 16 or 32,16")
    group.add_argument("--activation", choices=ACTIVATIONS, help="mlp: hidden activation (default tanh)")
    group.add_argument("--replay-size", type=nonnegative_int, help="mlp: experience replay buffer (extension; 0 = off)")
    group.add_argument("--shrinkage", type=unit_float, help="supervised: LDA covariance shrinkage in [0, 1] (0.1)")
    group.add_argument(
        "--kernel-size-rule",
        choices=KERNEL_SIZE_RULES,
        help="adaptive kernel size: paper (default) or lab (factor x RMS distance from the state to the dictionary)",
    )
    group.add_argument("--kernel-size-factor", type=positive_float, help="factor of the lab rule (lab: 0.3)")
    group.add_argument("--tie-breaking", choices=TIE_BREAKING, help="greedy ties: lowest (default) or random")
    group.add_argument("--epsilon-decay", type=unit_float, help="factor applied to epsilon at each decay (1 = none)")
    group.add_argument("--epsilon-decay-every", type=positive_int, help="decay epsilon after every N trials learned")
    group.add_argument(
        "--normalization",
        choices=NORMALIZATIONS,
        help="input: none (the paper's Q-KTD), minmax (qktd: each trial's state to [-1, 1], the lab's code) or zscore "
        "(linear, mlp: running z-score, their default)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="rlbmi", description="A closed-loop RLBMI workbench (Q-KTD decoder, simulated subject).")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    commands.add_parser("scenarios", help="list the scenario presets, one line each")

    run = commands.add_parser("run", help="run a scenario in closed loop")
    run.add_argument("--scenario", type=scenario_name, default="paper-exp2", help="preset name (rlbmi scenarios)")
    run.add_argument("--seed", type=seed_int, default=0, help="seed of every random draw (default 0)")
    run.add_argument("--trials", type=trial_count, help="number of trials (default: the scenario's)")
    add_decoder_args(run)
    run.add_argument("--metrics", type=Path, help="write the per-trial table to this CSV file")
    add_recording_args(run)

    replay = commands.add_parser("replay", help="replay a recorded session (NWB, NPZ, CSV or MAT) through the decoder")
    replay.add_argument("file", type=Path, metavar="FILE", help="the recording: .nwb, .npz, .csv or .mat")
    replay.add_argument("--window-secs", type=positive_float, default=2.0, help="firing-rate window after the go cue")
    replay.add_argument("--go-cue-column", default="go_cue_time", help="NWB trials column of the go cue times")
    replay.add_argument("--target-column", default="target", help="trials column of the targets")
    replay.add_argument("--outcome-column", help="column of the recorded outcomes (default: outcome or success)")
    mat = replay.add_argument_group("MATLAB files (.mat, v5 or v7.3)")
    mat.add_argument("--states-variable", default="states", help="trials x units matrix (default states)")
    mat.add_argument("--targets-variable", default="targets", help="target vector (default targets)")
    mat.add_argument("--outcomes-variable", default="outcomes", help="outcome vector, used if present (outcomes)")
    mat.add_argument("--trials-variable", default="trial", help="struct array trial(n, k).spikes (default trial)")
    mat.add_argument(
        "--window-ms", type=window_ms_arg, default=(0, 300), metavar="START:END", help="struct layout window (0:300)"
    )
    replay.add_argument(
        "--seed", type=seed_int, default=0, help="seed of the runs' splits, orders and exploration (default 0)"
    )
    add_decoder_args(replay)
    replay.add_argument("--metrics", type=Path, help="write the per-trial table to this CSV file")
    add_epoch_args(replay)
    add_recording_args(replay)

    live = commands.add_parser("live", help="decode a live acquisition stream over Lab Streaming Layer")
    live.add_argument("--neural", required=True, metavar="NAME", help="LSL stream of binned spike counts")
    live.add_argument("--markers", required=True, metavar="NAME", help="LSL marker stream (go [target], reward, end)")
    live.add_argument("--actions-out", default="rlbmi-actions", metavar="NAME", help="marker outlet of the actions")
    live.add_argument("--window-secs", type=positive_float, default=2.0, help="state window after the go cue (2 s)")
    live.add_argument("--targets", default="A,B", help="the target labels, comma-separated (default A,B)")
    live.add_argument("--reward-timeout-secs", type=positive_float, default=5.0, help="wait for a reward marker")
    live.add_argument("--trials", type=positive_int, help="stop after this many decided trials")
    live.add_argument("--connect-secs", type=positive_float, help="give up if the streams are not found in this time")
    live.add_argument("--seed", type=seed_int, default=0, help="seed of the decoder's exploration (default 0)")
    add_decoder_args(live)
    live.add_argument("--metrics", type=Path, help="write the per-trial table to this CSV file")
    live.add_argument("--nwb", type=Path, metavar="PATH", help="write the session as NWB (replayable)")
    add_recording_args(live)

    stream = commands.add_parser("stream", help="publish a simulated subject (or a recording) on LSL")
    source = stream.add_mutually_exclusive_group(required=True)
    source.add_argument("--scenario", type=scenario_name, help="a two-target preset (rlbmi scenarios)")
    source.add_argument("--recording", type=Path, metavar="FILE", help="a recording: .nwb, .npz, .csv or .mat")
    stream.add_argument("--speed", type=positive_float, default=1.0, help="clock speed (1 = real time)")
    stream.add_argument("--seed", type=seed_int, default=0, help="seed of the subject and the bins (default 0)")
    stream.add_argument("--trials", type=positive_int, help="number of trials (default: the scenario's)")
    stream.add_argument("--neural", default="rlbmi-neural", metavar="NAME", help="name of the neural outlet")
    stream.add_argument("--markers", default="rlbmi-markers", metavar="NAME", help="name of the marker outlet")
    stream.add_argument("--actions", default="rlbmi-actions", metavar="NAME", help="the decoder's actions stream")
    stream.add_argument("--bin-secs", type=positive_float, default=0.05, help="bin width (default 0.05 s)")
    stream.add_argument("--window-secs", type=positive_float, default=2.0, help="window of a recording's rates")
    stream.add_argument("--reward-markers", action="store_true", help="go markers without target; reward markers")
    stream.add_argument("--wait-secs", type=positive_float, default=60.0, help="wait for a decoder (default 60 s)")

    report = commands.add_parser("report", help="the paper's Figs. 2 and 3 as PNG files, and who failed (a table)")
    report.add_argument("--scenario", type=scenario_name, help="preset to re-run (default paper-exp2)")
    report.add_argument("--seed", type=seed_int, help="seed of the session (default 0)")
    report.add_argument("--trials", type=trial_count, help="number of trials (default: the scenario's)")
    add_decoder_args(report)
    report.add_argument("--metrics", type=Path, help="draw Fig. 2 from this table of rlbmi run --metrics instead")
    report.add_argument(
        "--replay",
        type=Path,
        metavar="FILE",
        help="replay this recording (.nwb, .npz, .csv, .mat) and draw its Figs. 2, 3",
    )
    report.add_argument("--trial", type=positive_int, help="the trial Fig. 3 shows (default: the last)")
    report.add_argument("--out", type=Path, default=Path("reports"), help="folder of the PNG files (default reports)")
    report.add_argument("--projection", choices=("pca", "kernel-pca", "lda"), default="pca", help="the plane of Fig. 3")
    report.add_argument("--grid-size", type=grid_size_arg, default=128, help="Q image grid nodes per axis (128)")
    report.add_argument(
        "--decoders", help="compare these decoders instead (e.g. qktd,mlp): Fig. 2 overlaid, Fig. 3 per decoder"
    )

    compare = commands.add_parser(
        "compare", help="decoders side by side on the same trials: one recording, a summary table (and PNG with --out)"
    )
    compare.add_argument(
        "--decoders", required=True, help=f"comma-separated, from {','.join(DECODER_NAMES)} (supervised is not RL)"
    )
    source = compare.add_mutually_exclusive_group()
    source.add_argument("--scenario", type=scenario_name, help="preset: each decoder its own closed loop, same seed")
    source.add_argument("--recording", type=Path, metavar="FILE", help="a recording (.nwb, .npz, .csv, .mat) to replay")
    compare.add_argument("--seed", type=seed_int, default=0, help="seed of every random draw (default 0)")
    compare.add_argument("--trials", type=trial_count, help="number of trials of a scenario (default: its own)")
    compare.add_argument("--window-secs", type=positive_float, default=2.0, help="recording: firing-rate window")
    compare.add_argument("--out", type=Path, help="also write the PNG figures and the summary CSV to this folder")
    add_recording_args(compare)
    add_study_parser(commands)
    return parser


PROTOCOL_NAMES = ("paper", "lab2022")
"""``app.experiment.epochs.PROTOCOLS`` (named here so that building the parser imports nothing heavy)."""


def fraction_arg(text: str) -> float:
    return _typed(parse_real, text, low=0.0, high=1.0, high_open=True)


def add_epoch_args(parser: argparse.ArgumentParser) -> None:
    """Epochs, Monte Carlo runs and a held-out test set (app.experiment.epochs)."""
    group = parser.add_argument_group("epochs and runs (defaults: one pass in file order, as recorded)")
    group.add_argument("--epochs", type=positive_int, help="passes over the training trials per run (default 1)")
    group.add_argument("--runs", type=positive_int, help="independent Monte Carlo runs (default 1)")
    group.add_argument(
        "--test-fraction", type=fraction_arg, help="share of the trials held out per run, stratified (default 0)"
    )
    group.add_argument("--summary", type=Path, metavar="PATH", help="write the per-epoch success table (CSV)")
    group.add_argument(
        "--order", choices=("epoch", "run", "file"), help="trial order: new per epoch (default), one per run, file's"
    )
    group.add_argument(
        "--epsilon-decay-epochs", type=positive_int, help="decay epsilon (by --epsilon-decay) every N-th epoch"
    )
    group.add_argument(
        "--protocol",
        choices=PROTOCOL_NAMES,
        default="paper",
        help="paper (default) or lab2022: the Bae lab's Q-KTD protocol (100 epochs, 10 runs, ...); flags override",
    )
    group.add_argument(
        "--draw-runs", choices=("first", "all"), default="first", help="runs the recording draws trial by trial"
    )
    group.add_argument(
        "--attribution",
        choices=("none", "last-epoch"),
        default="none",
        help="who failed, in a multi-epoch replay: not computed (default) or on each run's last epoch",
    )


def add_study_parser(commands: argparse._SubParsersAction) -> None:
    """``rlbmi study run|show|query``: many sessions on Ray (app.study)."""
    study = commands.add_parser("study", help="run many sessions (scenarios x settings x seeds) on Ray")
    actions = study.add_subparsers(dest="action", metavar="ACTION", parser_class=_Parser, required=True)
    run = actions.add_parser("run", help="run a study (a TOML spec, or the shorthand flags) into --out")
    run.add_argument("spec", nargs="?", type=Path, metavar="SPEC.toml", help="the study spec")
    run.add_argument("--scenario", action="append", type=scenario_name, help="a scenario (repeatable)")
    run.add_argument("--recording", action="append", metavar="FILE", help="a recorded session (repeatable)")
    run.add_argument("--seeds", help="seeds: a range 0-99, or 0-9,20 (default 0)")
    run.add_argument("--grid", action="append", metavar="KEY=V1,V2", help="a grid key and its values (repeatable)")
    run.add_argument("--out", type=Path, required=True, help="the study's folder (the same folder resumes it)")
    run.add_argument("--address", help="join this Ray cluster (ray start --head) instead of a local Ray")
    run.add_argument("--workers", type=positive_int, help="runs at a time (default: the CPUs)")
    run.add_argument("--batch-size", type=positive_int, help="runs per Ray task (default: chosen from the study)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    show = actions.add_parser("show", help="print a study's summary table")
    show.add_argument("dir", type=Path, metavar="DIR")
    query = actions.add_parser("query", help="run DuckDB SQL over a study's tables (views runs and trials)")
    query.add_argument("dir", type=Path, metavar="DIR")
    query.add_argument("sql", metavar="SQL")


def add_recording_args(parser: argparse.ArgumentParser) -> None:
    """Rerun's standard flags, plus the analysis options of the recorded views."""
    group = parser.add_argument_group("recording (Rerun)")
    group.add_argument("--save", type=Path, metavar="PATH", help="save the recording to this .rrd file")
    group.add_argument(
        "--serve",
        nargs="?",
        const="127.0.0.1",
        metavar="ADDR",
        help="serve a web viewer; binds 127.0.0.1 unless another address is given",
    )
    group.add_argument(
        "--connect",
        nargs="?",
        const="",
        type=connect_url,
        metavar="URL",
        help="stream to a running viewer (rerun+http://HOST:PORT/proxy; default 127.0.0.1:9876); "
        "gives up when none answers within 10 s",
    )
    group.add_argument("--headless", action="store_true", help="open no viewer; record only with --save")
    group.add_argument("--projection", choices=("pca", "kernel-pca", "lda"), default="pca", help="the plane of Fig. 3")
    group.add_argument("--grid-size", type=grid_size_arg, default=128, help="Q image grid nodes per axis (128)")
    group.add_argument(
        "--frame-every", type=positive_int, help="log the heavy frames (Q images) every K trials (default: 1)"
    )


def _check_output_path(path: Path, what: str) -> None:
    """Fail before any work if ``path`` cannot be written, so a bad path costs no run and writes nothing."""
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise UsageError(f"{what} {path} is a folder, not a file")
    if not folder.is_dir():
        raise UsageError(f"{what} folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise UsageError(f"{what} folder {folder} is not writable")
    try:  # the real test (root passes os.access everywhere; some file systems refuse new files anyway)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        raise UsageError(f"{what} folder {folder} is not writable ({error.strerror})") from None


def _decoder_overrides(args: argparse.Namespace) -> dict[str, object]:
    """The decoder flags given (and ``--decoder``), checked against the decoder they apply to."""
    given = {name: getattr(args, name) for name in DECODER_FLAGS if getattr(args, name, None) is not None}
    from app.experiment.scenarios import DECODER_NAME
    from decoder import decoder_params, make_decoder  # the decoders import torch: only when a flag is checked

    name = getattr(args, "decoder", None)
    accepted = decoder_params(name or DEFAULT_DECODER)
    wrong = [DECODER_FLAGS[key] for key in given if key not in accepted]
    if wrong:
        raise UsageError(f"{', '.join(wrong)} does not apply to the {name or DEFAULT_DECODER} decoder")
    for key, value in given.items():  # a value the decoder refuses (e.g. --normalization minmax for linear)
        try:
            make_decoder(name or DEFAULT_DECODER, n_actions=2, **{key: value})
        except ValueError as error:
            raise UsageError(
                f"{DECODER_FLAGS[key]} {value}: {error} for the {name or DEFAULT_DECODER} decoder"
            ) from None
    return {DECODER_NAME: name, **given} if name is not None else given


def _check_inert_flags(
    given: Mapping[str, object], settings: Mapping[str, object], *, epsilon_decay_epochs: int | None = None
) -> None:
    """Refuse a decoder flag that the run's other settings make do nothing (it would be silently ignored); the lab
    rule with a fixed kernel size is refused by Q-KTD itself.

    ``given``: the flags given (``_decoder_overrides``); ``settings``: the decoder settings the run ends up with (the
    scenario's or protocol's, overridden by the flags); ``epsilon_decay_epochs``: ``--epsilon-decay-epochs``."""
    problems = []
    if "kernel_size_factor" in given and settings.get("kernel_size_rule", "paper") != "lab":
        problems.append("--kernel-size-factor scales the lab rule only: add --kernel-size-rule lab")
    decays = [DECODER_FLAGS[key] for key in ("epsilon_decay", "epsilon_decay_every") if key in given]
    if epsilon_decay_epochs:
        decays.append("--epsilon-decay-epochs")
    if decays and not settings.get("epsilon", 0.0):
        verb = "decays" if len(decays) == 1 else "decay"
        problems.append(f"{', '.join(decays)} {verb} epsilon, which is 0 here (greedy): add --epsilon")
    if problems:
        raise UsageError("; ".join(problems))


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


def _run_options(args: argparse.Namespace, *, inputs: Sequence[Path] = ()) -> RunOptions:
    given = (("--metrics", getattr(args, "metrics", None)), ("--save", args.save))
    outputs = {flag: path for flag, path in given if path is not None}
    try:
        check_outputs(outputs, inputs=inputs)
    except ValueError as error:
        raise UsageError(str(error)) from None
    for flag, path in outputs.items():
        _check_output_path(path, flag)
    return RunOptions(
        save=args.save,
        serve=args.serve,
        connect=args.connect,
        headless=args.headless,
        projection=args.projection.replace("-", "_"),
        grid_size=args.grid_size,
        frame_every=args.frame_every,
        metrics=getattr(args, "metrics", None),
    )


def cmd_replay(args: argparse.Namespace) -> int:
    with _collector_paused():
        from app.experiment.datasets import RecordingError, load_recording
        from app.experiment.replay import replay_summary_line
        from app.runs.pipeline import run_recorded
        from app.runs.sources import ReplaySource
        from app.viz.styles import check_action_count
        from decoder.qktd import DivergenceError

    options = _run_options(args, inputs=[args.file])
    try:
        recording = load_recording(
            args.file,
            window_secs=args.window_secs,
            go_cue_column=args.go_cue_column,
            target_column=args.target_column,
            outcome_column=args.outcome_column,
            states_variable=args.states_variable,
            targets_variable=args.targets_variable,
            outcomes_variable=args.outcomes_variable,
            trials_variable=args.trials_variable,
            window_ms=args.window_ms,
        )
    except RecordingError as error:
        raise UsageError(str(error)) from None
    try:  # refused before any work, not after the run (the policy view's class ids are uint16)
        check_action_count(len(recording.action_names))
    except ValueError as error:
        raise UsageError(f"{args.file}: {error}") from None
    plan, overrides = _epoch_plan(args, recording)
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
    """The plan and the decoder settings: the protocol's, overridden by explicit flags; checked here."""
    from app.experiment.epochs import PROTOCOLS, EpochPlan
    from app.experiment.scenarios import DECODER_NAME, PAPER_DECODER
    from decoder import QKTD, make_decoder

    protocol = PROTOCOLS[args.protocol]
    flags = _decoder_overrides(args)
    n_targets = len(recording.target_labels)
    name = flags.get(DECODER_NAME, DEFAULT_DECODER)
    if name != DEFAULT_DECODER:  # another decoder: epochs, runs and a held-out test as for Q-KTD; no lab protocol
        if args.protocol != "paper" or args.epsilon_decay_epochs:
            raise UsageError(
                f"--protocol and --epsilon-decay-epochs are Q-KTD's (the lab's code), not the {name} decoder's"
            )
        try:
            make_decoder(name, n_actions=n_targets, **{k: v for k, v in flags.items() if k != DECODER_NAME})
        except (TypeError, ValueError) as error:
            raise UsageError(str(error)) from None
        return (
            EpochPlan(
                epochs=args.epochs or 1,
                runs=args.runs or 1,
                test_fraction=args.test_fraction or 0.0,
                seed=args.seed,
                order=args.order or "auto",
                attribution=args.attribution,
            ),
            flags,
        )
    overrides = {**protocol.decoder, **flags}
    _check_inert_flags(flags, {**PAPER_DECODER, **overrides}, epsilon_decay_epochs=args.epsilon_decay_epochs)
    try:
        QKTD(n_actions=n_targets, **{**PAPER_DECODER, **overrides})  # a bad combination fails here, in one line
        plan = EpochPlan(
            epochs=args.epochs or protocol.epochs,
            runs=args.runs or protocol.runs,
            test_fraction=args.test_fraction or 0.0,
            seed=args.seed,
            order=args.order or protocol.order,
            epsilon_decay_epochs=(
                args.epsilon_decay_epochs if args.epsilon_decay_epochs is not None else protocol.epsilon_decay_epochs
            ),
            rewards=protocol.rewards(n_targets),
            attribution=args.attribution,
        )
    except ValueError as error:
        raise UsageError(str(error)) from None
    return plan, overrides


def _replay_epochs(
    args: argparse.Namespace, recording: object, plan: object, overrides: dict[str, object], options: RunOptions
) -> int:
    from app.experiment.datasets import RecordingError
    from app.runs.epochs import print_outcome, run_epochs

    if args.summary is not None:
        _check_output_path(args.summary, "--summary")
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
        f"{outcome.n_trials} trials learned; last decoder {outcome.n_centers} centres"
    )
    print_outcome(outcome, plan)
    if outcome.stop_signal is not None:
        return 128 + outcome.stop_signal
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from app.experiment.compare import parse_decoders
    from app.experiment.datasets import RecordingError, load_recording
    from app.experiment.scenarios import get_scenario
    from app.runs.compare import run_comparison
    from app.runs.plan import plan_outputs
    from app.viz.compare import write_figures

    try:
        names = parse_decoders(args.decoders)
    except ValueError as error:
        raise UsageError(str(error)) from None
    if args.recording is not None and args.trials is not None:
        raise UsageError("--trials applies to a scenario; a recording is replayed whole")
    options = _run_options(args, inputs=[args.recording] if args.recording is not None else [])
    scenario = recording = None
    if args.recording is not None:
        try:
            recording = load_recording(args.recording, window_secs=args.window_secs)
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
            grid_size=args.grid_size,
            frame_every=args.frame_every or 1,
        )
        print(comparison.table())
        print(f"how: {comparison.handling()}; one pass over the trials")
        if args.out is not None:
            for path in write_figures(comparison, args.out):
                print(f"figure: {path}" if path.suffix == ".png" else f"table: {path}")
        error = _record_comparison(comparison, plan)
    except BaseException:
        plan.discard()
        raise
    plan.serve_until_stopped(stopped=error is not None)
    if error is not None:
        raise RunFailed(error)
    return 0


def _record_comparison(comparison: Any, plan: Any) -> str | None:
    """Log the comparison to the planned stream and commit the saved file; an error line or None."""
    if not plan.recording:
        return None
    from app.runs.plan import commit_recording
    from app.viz.compare import build_compare_blueprint, record_comparison

    plan.stream.blueprint = build_compare_blueprint(comparison)
    error = commit_recording(plan, record_comparison(comparison, plan.stream), started=True)
    if error is None and plan.save is not None:
        print(f"recording: {plan.save}")
    return error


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
        grid_size=args.grid_size,
        frame_every=scenario.n_trials,  # only the last trial's frame is drawn
    )
    print(comparison.table())
    for path in write_figures(comparison, args.out):
        print(f"figure: {path}" if path.suffix == ".png" else f"table: {path}")
    return 0


def cmd_live(args: argparse.Namespace) -> int:
    from app.experiment.scenarios import PAPER_DECODER
    from app.live.session import LiveConfig, run_live

    options = _run_options(args)
    if args.nwb is not None:
        _check_output_path(args.nwb, "--nwb")
    given = _decoder_overrides(args)
    _check_inert_flags(given, {**PAPER_DECODER, **given})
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
    from app.experiment.datasets import RecordingError
    from app.experiment.scenarios import get_scenario
    from app.live.stream import StreamConfig, open_subject, run_stream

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
        subject = open_subject(
            scenario=scenario, recording=args.recording, seed=args.seed, window_secs=args.window_secs
        )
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
        from app.experiment.datasets import RecordingError, load_recording
        from app.experiment.replay import replay_scenario

        try:
            recording = load_recording(args.replay)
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


def main(argv: Sequence[str] | None = None) -> int:
    install_startup_handlers()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt as stopped:
        return _interrupted(stopped)
    try:
        if args.command == "scenarios":
            return cmd_scenarios()
        if args.command == "run":
            return cmd_run(args)
        if args.command == "replay":
            return cmd_replay(args)
        if args.command == "report":
            return cmd_report(args)
        if args.command == "compare":
            return cmd_compare(args)
        if args.command == "live":
            return cmd_live(args)
        if args.command == "stream":
            return cmd_stream(args)
        if args.command == "study":
            return cmd_study(args)
        return cmd_default()
    except UsageError as error:
        print(f"rlbmi {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except (OutputError, RunFailed) as error:
        print(f"rlbmi {args.command}: error: {error}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt as stopped:  # start-up, or a second signal: unwound, nothing half-written
        return _interrupted(stopped)


def console() -> int:
    """The ``rlbmi`` console script: ``main``, then signals ignored while the interpreter shuts down (a Ctrl-C
    in the atexit handlers of torch would print a traceback after the run has ended cleanly) and the heap frozen."""
    code = main()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    gc.freeze()  # the interpreter's last collection at exit would scan every object (~0.06 s) of a process ending
    return code


def _interrupted(stopped: KeyboardInterrupt) -> int:
    signum = stopped.signum if isinstance(stopped, StopNow) else signal.SIGINT
    print(f"{signal.Signals(signum).name}: stopped; no new output written (old files untouched)", file=sys.stderr)
    return 128 + signum


if __name__ == "__main__":
    sys.exit(console())
