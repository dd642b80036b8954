"""The recording-format flags of every command that reads a recording, and the ``ReadOptions`` they make.

``add_read_args`` adds one group of flags (the NWB window and columns, the CSV columns, the MAT variables) to a
parser; ``read_options`` turns the parsed flags into the typed options ``app.recordings.load_recording`` takes.
``rlbmi replay``, ``compare``, ``report`` and ``stream`` all read recordings through these two, so each accepts the
same flags with the same meaning. Importing this module imports nothing beyond the standard library and ``checks``
(``rlbmi --help`` stays light); ``read_options`` imports ``app.recordings`` (numpy) when a command runs.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import TYPE_CHECKING

from checks import parse_real

if TYPE_CHECKING:
    from app.recordings import ReadOptions

__all__ = ["FLAG_FORMATS", "add_read_args", "check_read_flags", "read_options", "window_ms_arg"]

FLAG_FORMATS: dict[str, tuple[str, ...]] = {
    "--window-secs": ("nwb",),
    "--go-cue-column": ("nwb",),
    "--target-column": ("nwb", "csv"),
    "--outcome-column": ("nwb", "csv"),
    "--states-variable": ("mat",),
    "--targets-variable": ("mat",),
    "--outcomes-variable": ("mat",),
    "--trials-variable": ("mat",),
    "--window-ms": ("mat",),
}
"""Each format flag and the formats it applies to: given with a file of another format, it is refused (a flag
silently ignored would look like a setting that was used). Their defaults are the options' own (None here)."""

_WHOLE_MS = re.compile(r"[0-9]+")


def positive_secs(text: str) -> float:
    try:
        return parse_real(text, low=0.0, low_open=True)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def window_ms_arg(text: str) -> tuple[int, int]:
    parts = [part.strip() for part in text.split(":")]
    if len(parts) != 2 or not all(_WHOLE_MS.fullmatch(part) for part in parts):  # ASCII digits only
        raise argparse.ArgumentTypeError(f"expected START:END in whole ms (digits 0-9), got {text!r}")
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
    group.add_argument("--go-cue-column", help="NWB trials column of the go cue times (default go_cue_time)")
    group.add_argument("--target-column", help="trials column of the targets (NWB, CSV; default target)")
    group.add_argument("--outcome-column", help="column of the recorded outcomes (default: outcome or success)")
    mat = parser.add_argument_group("MATLAB files (.mat, v5 or v7.3)")
    mat.add_argument("--states-variable", help="trials x units matrix (default states)")
    mat.add_argument("--targets-variable", help="target vector (default targets)")
    mat.add_argument("--outcomes-variable", help="outcome vector, used if present (outcomes)")
    mat.add_argument("--trials-variable", help="struct array trial(n, k).spikes (default trial)")
    mat.add_argument("--window-ms", type=window_ms_arg, metavar="START:END", help="struct layout window (0:300)")


def check_read_flags(args: argparse.Namespace, source: Path | None) -> None:
    """Refuse (``ValueError``, one line naming the flag) a format flag given with a file it does not apply to
    (``FLAG_FORMATS``), or with no recording at all (``source`` None)."""
    from app.recordings import FORMATS

    kind = None if source is None else FORMATS.get(Path(source).suffix.lower())
    if source is not None and kind is None:
        return  # an unknown extension: the reader refuses the file itself
    for flag, formats in FLAG_FORMATS.items():
        if getattr(args, flag.removeprefix("--").replace("-", "_"), None) is None or kind in formats:
            continue
        if kind is None:
            raise ValueError(f"{flag} reads a recording file; none is given")
        raise ValueError(f"{flag} applies to {' and '.join(f.upper() for f in formats)} files, not {source} ({kind})")


def read_options(args: argparse.Namespace) -> ReadOptions:
    """The ``ReadOptions`` of the flags ``add_read_args`` added (each format gets the flags that apply to it; a flag
    not given keeps the option's default)."""
    from app.recordings import MATOptions, NWBOptions, ReadOptions, TableOptions

    def given(**values: object) -> dict[str, object]:
        return {name: value for name, value in values.items() if value is not None}

    return ReadOptions(
        nwb=NWBOptions(
            **given(
                window_secs=args.window_secs,
                go_cue_column=args.go_cue_column,
                target_column=args.target_column,
                outcome_column=args.outcome_column,
            )
        ),
        table=TableOptions(**given(target_column=args.target_column, outcome_column=args.outcome_column)),
        mat=MATOptions(
            **given(
                states_variable=args.states_variable,
                targets_variable=args.targets_variable,
                outcomes_variable=args.outcomes_variable,
                trials_variable=args.trials_variable,
                window_ms=args.window_ms,
            )
        ),
    )
