"""The ``rlbmi`` command line's parser: every command's flags, their value types and one-line usage errors.

Building it imports nothing heavy (no numpy, gymnasium or torch: ``rlbmi --help`` answers at once). The decoder
flags come from the decoders' declarations (``app.cli.decoder_args``), the recording readers' flags from their
options (``app.cli.recording_args``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from app.cli.decoder_args import add_decoder_args
from app.cli.errors import EXIT_USAGE
from app.cli.recording_args import add_read_args
from app.cli.recover import add_recover_parser
from app.experiment.outputs import viewer_url
from app.runs.requests import MAX_GRID, MIN_GRID
from checks import MAX_TRIALS, parse_int, parse_real
from decoder.names import DECODER_NAMES

__all__ = ["PROTOCOL_NAMES", "build_parser"]

"""``--grid-size`` bounds: a Q image needs 2 nodes per axis; past 4096 one image is > 128 MiB (more is refused
earlier still when the free memory cannot hold a frame's images, see ``app.runs.plan``)."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``rlbmi run: error: ...``), not the usage block; and a flag is
    spelled whole (no abbreviations: ``--out`` on a command without it is refused as such, not read as a prefix of
    ``--outcome-column``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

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


def scenario_name(text: str) -> str:
    from app.experiment.scenarios import SCENARIOS  # the presets import sim: only when a scenario is named

    if text not in SCENARIOS:
        raise argparse.ArgumentTypeError(f"unknown scenario {text!r}; choose one of: {', '.join(SCENARIOS)}")
    return text


# ---------------------------------------------------------------- parsers
def build_parser() -> argparse.ArgumentParser:
    """The ``rlbmi`` parser: one sub-parser per command (building it imports nothing heavy)."""
    parser = _Parser(prog="rlbmi", description="A closed-loop RLBMI workbench (Q-KTD decoder, simulated subject).")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    commands.add_parser("scenarios", help="list the scenario presets, one line each")
    for add in (_run_parser, _replay_parser, _live_parser, _stream_parser, _report_parser, _compare_parser):
        add(commands)
    add_study_parser(commands)
    add_recover_parser(commands)
    return parser


def _run_parser(commands: argparse._SubParsersAction) -> None:
    """``rlbmi run``: a scenario in closed loop."""
    run = commands.add_parser("run", help="run a scenario in closed loop")
    run.add_argument("--scenario", type=scenario_name, default="paper-exp2", help="preset name (rlbmi scenarios)")
    run.add_argument("--seed", type=seed_int, default=0, help="seed of every random draw (default 0)")
    run.add_argument("--trials", type=trial_count, help="number of trials (default: the scenario's)")
    add_decoder_args(run)
    run.add_argument("--metrics", type=Path, help="write the per-trial table to this CSV file")
    add_quiet_arg(run)
    add_recording_args(run)


def _replay_parser(commands: argparse._SubParsersAction) -> None:
    """``rlbmi replay``: a recording through the decoder (one pass, or epochs and runs)."""
    replay = commands.add_parser("replay", help="replay a recorded session (NWB, NPZ, CSV or MAT) through the decoder")
    replay.add_argument("file", type=Path, metavar="FILE", help="the recording: .nwb, .npz, .csv or .mat")
    add_read_args(replay)
    replay.add_argument(
        "--seed", type=seed_int, default=0, help="seed of the runs' splits, orders and exploration (default 0)"
    )
    add_decoder_args(replay)
    replay.add_argument("--metrics", type=Path, help="write the per-trial table to this CSV file")
    add_epoch_args(replay)
    add_quiet_arg(replay)
    add_recording_args(replay)


def add_quiet_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--quiet", action="store_true", help="no progress (a bar on a terminal, else a line per 10%% of the trials)"
    )


def _live_parser(commands: argparse._SubParsersAction) -> None:
    """``rlbmi live``: a live stream over Lab Streaming Layer."""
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


def _stream_parser(commands: argparse._SubParsersAction) -> None:
    """``rlbmi stream``: a simulated rig (or a recording) on Lab Streaming Layer."""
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
    stream.add_argument("--reward-markers", action="store_true", help="go markers without target; reward markers")
    stream.add_argument("--wait-secs", type=positive_float, default=60.0, help="wait for a decoder (default 60 s)")
    add_read_args(stream)


def _report_parser(commands: argparse._SubParsersAction) -> None:
    """``rlbmi report``: the paper's Figs. 2 and 3 as PNG files."""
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
    add_read_args(report)
    report.add_argument("--trial", type=positive_int, help="the trial Fig. 3 shows (default: the last)")
    report.add_argument("--out", type=Path, default=Path("reports"), help="folder of the PNG files (default reports)")
    add_plane_args(report)
    report.add_argument(
        "--decoders", help="compare these decoders instead (e.g. qktd,mlp): Fig. 2 overlaid, Fig. 3 per decoder"
    )


def _compare_parser(commands: argparse._SubParsersAction) -> None:
    """``rlbmi compare``: decoders side by side on the same trials."""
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
    add_read_args(compare)
    compare.add_argument("--out", type=Path, help="also write the PNG figures and the summary CSV to this folder")
    add_recording_args(compare)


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
        choices=EPOCH_ATTRIBUTION,
        default="last-epoch",
        help="who failed, in a multi-epoch replay: on each run's last epoch (default: the decoder the runs end "
        "with; every epoch replays the same states, so only the decoder's failures change, at the cost of one "
        "attribution per epoch), on every epoch, or none (the opt-out)",
    )


EPOCH_ATTRIBUTION = ("none", "last-epoch", "every-epoch")
"""``--attribution``'s choices: ``app.experiment.epochs.ATTRIBUTION_CHOICES`` (not imported: it loads torch)."""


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


PREIMAGE_CHOICES = ("conditional", "plain")
"""``--preimage``: ``app.analysis.projection.PREIMAGES`` (written here so that ``--help`` loads no scikit-learn)."""


def add_plane_args(parser: Any) -> None:
    """The plane of Fig. 3, declared once for every command that draws it: projection, pre-image, grid."""
    parser.add_argument("--projection", choices=("pca", "kernel-pca", "lda"), default="pca", help="the plane of Fig. 3")
    parser.add_argument(
        "--preimage",
        choices=PREIMAGE_CHOICES,
        default="conditional",
        help="how Q is read off the plane: conditional (default: corrected by the off-plane part of the states "
        "drawn near each point, so each state sits in the region of the decoder's own action) or plain (the "
        "paper's pre-image mean + W y alone)",
    )
    parser.add_argument("--grid-size", type=grid_size_arg, default=128, help="Q image grid nodes per axis (128)")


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
    add_plane_args(group)
    group.add_argument(
        "--frame-every", type=positive_int, help="log the heavy frames (Q images) every K trials (default: 1)"
    )
