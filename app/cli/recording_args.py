"""The recording-format flags of every command that reads a recording, and the ``ReadOptions`` they make.

``add_read_args`` adds one group of flags (the NWB window and columns, the CSV columns, the MAT variables) to a
parser; ``read_options`` turns the parsed flags into the typed options ``app.recordings.load_recording`` takes.
``rlbmi replay``, ``compare``, ``report`` and ``stream`` all read recordings through these two, so each accepts the
same flags with the same meaning. Importing this module imports nothing beyond the standard library and ``checks``
(``rlbmi --help`` stays light); ``read_options`` imports ``app.recordings`` (numpy) when a command runs.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from checks import parse_real

if TYPE_CHECKING:
    from app.recordings import ReadOptions

__all__ = ["add_read_args", "read_options", "window_ms_arg"]


def positive_secs(text: str) -> float:
    try:
        return parse_real(text, low=0.0, low_open=True)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def window_ms_arg(text: str) -> tuple[int, int]:
    parts = text.split(":")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"expected START:END in whole ms, got {text!r}")
    start, end = int(parts[0]), int(parts[1])
    if end <= start:
        raise argparse.ArgumentTypeError(f"END must exceed START, got {text!r}")
    return start, end


def add_read_args(parser: argparse.ArgumentParser) -> None:
    """The format flags (``app.recordings``: ``NWBOptions``, ``TableOptions``, ``MATOptions``)."""
    group = parser.add_argument_group("recording files (.nwb, .csv)")
    group.add_argument(
        "--window-secs",
        type=positive_secs,
        help="firing-rate window after the go cue, s (NWB; default: the file's own, else 2)",
    )
    group.add_argument("--go-cue-column", default="go_cue_time", help="NWB trials column of the go cue times")
    group.add_argument("--target-column", default="target", help="trials column of the targets")
    group.add_argument("--outcome-column", help="column of the recorded outcomes (default: outcome or success)")
    mat = parser.add_argument_group("MATLAB files (.mat, v5 or v7.3)")
    mat.add_argument("--states-variable", default="states", help="trials x units matrix (default states)")
    mat.add_argument("--targets-variable", default="targets", help="target vector (default targets)")
    mat.add_argument("--outcomes-variable", default="outcomes", help="outcome vector, used if present (outcomes)")
    mat.add_argument("--trials-variable", default="trial", help="struct array trial(n, k).spikes (default trial)")
    mat.add_argument(
        "--window-ms", type=window_ms_arg, default=(0, 300), metavar="START:END", help="struct layout window (0:300)"
    )


def read_options(args: argparse.Namespace) -> ReadOptions:
    """The ``ReadOptions`` of the flags ``add_read_args`` added (each format gets the flags that apply to it)."""
    from app.recordings import MATOptions, NWBOptions, ReadOptions, TableOptions

    return ReadOptions(
        nwb=NWBOptions(
            window_secs=args.window_secs,
            go_cue_column=args.go_cue_column,
            target_column=args.target_column,
            outcome_column=args.outcome_column,
        ),
        table=TableOptions(target_column=args.target_column, outcome_column=args.outcome_column),
        mat=MATOptions(
            states_variable=args.states_variable,
            targets_variable=args.targets_variable,
            outcomes_variable=args.outcomes_variable,
            trials_variable=args.trials_variable,
            window_ms=args.window_ms,
        ),
    )
