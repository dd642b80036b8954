"""``rlbmi study run | show | query``: what the command line does (imported only when a study command runs).

``run`` checks the spec before anything starts (one line naming the key, exit 2), runs what is not yet done in
``--out`` on Ray, writes the tables, figures and recording, prints the summary and exits 0, or 1 when runs
failed (with the count), or 130 / 143 when stopped by SIGINT / SIGTERM (every finished batch kept). ``show``
prints the summary of a study folder (finished or not); ``query`` runs read-only DuckDB SQL over its tables
(``runs`` and ``trials``; ``app.study.query``: nothing else can be read, nothing written).
"""

from __future__ import annotations

import argparse
import math
import socket
import sys
import time
from pathlib import Path
from typing import Any

from app.study.outputs import write_outputs
from app.study.results import StudyDir, runs_table, trials_table
from app.study.spec import SpecError, StudySpec, load_spec, spec_from_args
from app.study.summary import format_summary, summarize

EXIT_FAILED_RUNS = 1


def _spec(args: argparse.Namespace) -> StudySpec:
    shorthand = bool(args.scenario or args.recording or args.seeds is not None or args.grid)
    if args.spec is not None and shorthand:
        raise SpecError("give a spec file or --scenario/--recording/--seeds/--grid, not both")
    if args.spec is not None:
        return load_spec(args.spec)
    if not (args.scenario or args.recording):
        raise SpecError("give a spec file (SPEC.toml) or --scenario / --recording")
    return spec_from_args(
        scenarios=args.scenario or [], recordings=args.recording or [], seeds=args.seeds, grid=args.grid or []
    )


HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
"""HTTP/2's client preface and an empty SETTINGS frame: a gRPC server (Ray's GCS) answers with a SETTINGS frame."""
HTTP2_SETTINGS = 4
"""The type of an HTTP/2 SETTINGS frame (byte 3 of its 9-byte header)."""


def check_address(address: str, *, timeout_secs: float = 5.0) -> None:
    """Refuse, in one line and within ``timeout_secs``, a ``HOST:PORT`` where nothing listens or where what
    listens does not speak gRPC (an HTTP server, a database): Ray would retry its GCS there for minutes. Only the
    HTTP/2 greeting is exchanged (no request is sent); a signal interrupts the wait (start-up handlers)."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isascii() or not port.isdigit() or "://" in address:
        raise SpecError(f"--address {address!r}: expected HOST:PORT of a Ray head (ray start --head --port=PORT)")
    deadline = time.monotonic() + timeout_secs
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_secs) as connection:
            connection.settimeout(max(0.01, deadline - time.monotonic()))  # one bound for the whole exchange
            connection.sendall(HTTP2_PREFACE)
            header = _read_exactly(connection, 9)
    except TimeoutError:
        raise SpecError(f"--address {address}: no answer within {timeout_secs:g} s; is it a Ray head?") from None
    except (OSError, ValueError, OverflowError) as error:
        reason = getattr(error, "strerror", None) or error
        raise SpecError(f"--address {address}: no Ray cluster answers there ({reason})") from None
    if len(header) < 9 or header[3] != HTTP2_SETTINGS:
        raise SpecError(
            f"--address {address}: something listens there but it is not a Ray head (it does not speak gRPC); "
            "give the port of ray start --head --port=PORT"
        )


def _read_exactly(connection: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = connection.recv(size - len(data))
        if not chunk:
            break
        data += chunk
    return data


def cmd_run(args: argparse.Namespace) -> int:
    spec = _spec(args)
    if args.address is not None:
        check_address(args.address)
    folder = StudyDir(args.out)
    folder.prepare(spec)  # refuses another study's folder before Ray starts
    from app.study.execute import run_study

    outcome = run_study(
        spec, folder, address=args.address, workers=args.workers, batch_size=args.batch_size, progress=not args.quiet
    )
    runs, _ = folder.merged()
    print(format_summary(spec, summarize(spec, runs)))
    if outcome.skipped:
        print(f"resumed: {outcome.skipped} runs were already done in {folder.path}")
    print(
        f"{outcome.finished} runs in {outcome.wall_secs:.1f} s ({outcome.ray_start_secs:.1f} s starting Ray); "
        f"tables: {folder.runs_path}, {folder.trials_path}"
    )
    if outcome.stop_signal is not None:
        print(f"stopped early: {outcome.finished} runs finished; run the same command to finish", file=sys.stderr)
        return 128 + outcome.stop_signal
    for path in write_outputs(spec, folder):
        print(f"figure: {path}" if path.suffix == ".png" else f"recording: {path}")
    failed = folder.failed()
    if failed:
        first = failed[0]
        print(
            f"{len(failed)} runs failed; first: {first['source']} {first['condition']} seed {first['seed']}: "
            f"{first['error']}",
            file=sys.stderr,
        )
        return EXIT_FAILED_RUNS
    return 0


def _existing(path: Path) -> tuple[StudySpec, StudyDir]:
    folder = StudyDir(path)
    if not path.is_dir():
        raise SpecError(f"{path} is not a folder")
    return folder.read_spec(), folder


def cmd_show(args: argparse.Namespace) -> int:
    spec, folder = _existing(args.dir)
    runs, _ = folder.merged()
    print(format_summary(spec, summarize(spec, runs)))
    return 0


def cmd_query(args: argparse.Namespace) -> int:
    from app.study.query import query_tables

    spec, folder = _existing(args.dir)
    runs, trials = folder.merged()
    runs = runs if runs.num_columns else runs_table(spec, [])  # a study stopped before its first batch
    trials = trials if trials.num_columns else trials_table([])
    result = query_tables({"runs": runs, "trials": trials}, args.sql)
    if result is not None:
        print(format_rows(*result))
    return 0


def format_rows(columns: list[str], rows: list[tuple[Any, ...]]) -> str:
    """An aligned text table (every row)."""

    def cell(value: Any) -> str:
        if value is None:
            return ""
        if isinstance(value, float):
            return "nan" if math.isnan(value) else f"{value:.6g}"
        return str(value)

    table = [list(columns)] + [[cell(v) for v in row] for row in rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(columns))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in table)


def main(args: argparse.Namespace) -> int:
    """Dispatch ``rlbmi study ACTION``; a ``SpecError`` is a usage error (the caller prints it, exit 2)."""
    if args.action == "run":
        return cmd_run(args)
    if args.action == "show":
        return cmd_show(args)
    return cmd_query(args)
