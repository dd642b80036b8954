"""The ``rlbmi`` command line's entry point: parse (``app.cli.parser``), run the command (``app.cli.commands``),
turn its errors into exit codes.

Usage errors exit with code 2 and one line on stderr; an output that could not be written (a full disk), or a run
that could not go on, exits 1 with one line, the old files kept; a signal exits 128 + its number.
"""

from __future__ import annotations

import gc
import signal
import sys
from collections.abc import Sequence

from app.cli import commands, recover
from app.cli.errors import EXIT_FAILED, EXIT_USAGE, RunFailed, UsageError
from app.cli.parser import build_parser
from app.experiment.outputs import OutputError
from app.runs.signals import StopNow, exit_now_if_left_running, install_startup_handlers

__all__ = ["build_parser", "console", "main"]

COMMANDS = {
    "run": commands.cmd_run,
    "replay": commands.cmd_replay,
    "report": commands.cmd_report,
    "compare": commands.cmd_compare,
    "live": commands.cmd_live,
    "stream": commands.cmd_stream,
    "study": commands.cmd_study,
    "recover": recover.cmd_recover,
}
"""Command name -> its function (``scenarios`` and no command at all are below)."""


def main(argv: Sequence[str] | None = None) -> int:
    install_startup_handlers()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt as stopped:
        return _interrupted(stopped)
    try:
        if args.command == "scenarios":
            return commands.cmd_scenarios()
        if args.command in COMMANDS:
            commands.check_command_outputs(args)  # every output flag of every command, before any work
            return COMMANDS[args.command](args)
        return commands.cmd_default()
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
    in the atexit handlers of torch would print a traceback after the run has ended cleanly) and the heap frozen;
    the process ends at once when a native thread a signal could not stop still runs (``leave_running``)."""
    code = main()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    exit_now_if_left_running(code)  # a DuckDB thread a signal could not stop: no finalization under it
    gc.freeze()  # the interpreter's last collection at exit would scan every object (~0.06 s) of a process ending
    return code


def _interrupted(stopped: KeyboardInterrupt) -> int:
    signum = stopped.signum if isinstance(stopped, StopNow) else signal.SIGINT
    print(f"{signal.Signals(signum).name}: stopped; no new output written (old files untouched)", file=sys.stderr)
    return 128 + signum


if __name__ == "__main__":
    sys.exit(console())
