"""``rlbmi recover PATH``: the NWB of a live session that was killed, from its journal (``app.live.journal``).

``PATH`` is the journal (``<nwb>.journal``) or the ``--nwb`` path the session was given. The NWB holds every whole
trial the session decided, as it decided it (``rlbmi replay`` of it decides the same); once it is written, the
journal is removed. Imports nothing heavy until it runs (no pylsl at all).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.cli.errors import RunFailed, UsageError

__all__ = ["add_recover_parser", "cmd_recover"]


def add_recover_parser(commands: argparse._SubParsersAction) -> None:
    """``rlbmi recover``: its parser."""
    recover = commands.add_parser("recover", help="write the NWB of a killed live session from its journal")
    recover.add_argument("path", type=Path, metavar="PATH", help="the journal (<nwb>.journal) or the --nwb path")
    recover.add_argument("--nwb", type=Path, metavar="PATH", help="write the NWB here (default: beside the journal)")


def cmd_recover(args: argparse.Namespace) -> int:
    from app.live.journal import JournalError, journal_path, recover
    from app.recordings.nwb import LIVE_JOURNAL_SUFFIX as JOURNAL_SUFFIX
    from app.recordings.session import one_line

    path: Path = args.path
    if path.name.endswith(JOURNAL_SUFFIX) and len(path.name) > len(JOURNAL_SUFFIX):
        journal, nwb = path, path.with_name(path.name[: -len(JOURNAL_SUFFIX)])
    else:
        journal, nwb = journal_path(path), path
    nwb = args.nwb if args.nwb is not None else nwb
    if not journal.is_file():
        raise UsageError(f"{journal} is not a file: no journal of a killed rlbmi live --nwb session there")
    if nwb.resolve() == journal.resolve():
        raise UsageError(f"--nwb {nwb} is the journal itself")
    try:
        written, session = recover(journal, nwb)
    except JournalError as error:
        raise RunFailed(str(error)) from None
    except Exception as error:  # h5py / hdmf raise many types for a full disk; the journal is kept
        raise RunFailed(f"cannot write the NWB {nwb} ({one_line(error)}); the journal {journal} is kept") from None
    torn = " (its last line, cut by the kill, left out)" if session.torn else ""
    print(
        f"recovered {len(session.trials)} trials, {len(session.skipped)} skipped, {session.timestamps.size} bins "
        f"from {journal}{torn}: {written} (the journal is removed)"
    )
    if not session.trials:
        print("no trial was decided before the session ended: the NWB has nothing to replay")
    return 0
