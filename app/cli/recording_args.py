"""The recording-format flags of every command that reads a recording, and the ``ReadOptions`` they make.

``add_read_args`` adds one group of flags (the NWB window and columns, the CSV columns, the MAT variables) to a
parser; ``read_options`` turns the parsed flags into the typed options ``app.recordings.load_recording`` takes.
``rlbmi replay``, ``compare``, ``report`` and ``stream`` all read recordings through these two, so each accepts the
same flags with the same meaning, checked by ``app.runs.requests`` (the Python API's checks too). Importing this module
imports nothing beyond the standard library, ``checks`` and the torch-free ``app.runs.requests`` (``rlbmi --help``
stays light); ``read_options`` imports ``app.recordings`` (numpy) when a command runs.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import TYPE_CHECKING

from app.runs.requests import FORMAT_OPTIONS, check_read_settings, read_settings
from checks import parse_real

if TYPE_CHECKING:
    from app.recordings import ReadOptions

__all__ = ["FLAG_FORMATS", "add_read_args", "check_read_flags", "read_options", "window_ms_arg"]

FLAG_FORMATS: dict[str, tuple[str, ...]] = {
    "--" + name.replace("_", "-"): formats for name, formats in FORMAT_OPTIONS.items()
}
"""Each format flag and the formats it applies to (``app.runs.requests.FORMAT_OPTIONS``, the Python API's too)."""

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


def _given(args: argparse.Namespace) -> dict[str, object]:
    return {name: getattr(args, name, None) for name in FORMAT_OPTIONS}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def check_read_flags(args: argparse.Namespace, source: Path | None) -> None:
    """Refuse (``ValueError``, one line naming the flag) a format flag given with a file it does not apply to
    (``FLAG_FORMATS``), or with no recording at all (``source`` None): ``app.runs.requests.check_read_settings``."""
    check_read_settings(_given(args), source, spell=_flag)


def read_options(args: argparse.Namespace) -> ReadOptions:
    """The ``ReadOptions`` of the flags ``add_read_args`` added (each format gets the flags that apply to it; a flag
    not given keeps the option's default)."""
    return read_settings(_given(args))
