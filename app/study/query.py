"""``rlbmi study query``: DuckDB SQL over a study's tables, read-only and with no way out of them.

The tables (``runs``, ``trials``: the study's runs as ``StudyDir.merged`` reads them) are copied into tables of
an in-memory database; only then is the connection closed to the outside: ``enable_external_access = false`` (no
file, folder or URL can be read or written: ``read_csv``, ``COPY ... TO``, ``ATTACH``, ``EXPORT``, ``INSTALL``
and ``LOAD`` fail), no Python replacement scans (a query cannot read the process's variables), no spilling to a
temporary folder, no extension loaded on demand, and the configuration locked so SQL cannot undo any of it. On
top of that only ``SELECT`` (and ``EXPLAIN``) statements are run, so nothing, not even the in-memory copy, is
changed: a query is refused in one line before it runs otherwise. The study's files are read by pyarrow before
DuckDB starts, and DuckDB never sees their paths.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any

import duckdb
import pyarrow as pa

from app.runs.signals import leave_running
from app.study.spec import SpecError

READ_ONLY_STATEMENTS = frozenset({duckdb.StatementType.SELECT, duckdb.StatementType.EXPLAIN})
"""The statements a study query may hold."""

_SANDBOX = (
    "SET python_enable_replacements = false",
    "SET autoinstall_known_extensions = false",
    "SET autoload_known_extensions = false",
    "SET temp_directory = ''",
    "SET enable_external_access = false",
    "SET lock_configuration = true",  # last: SQL cannot change any of the above
)


def sandbox(tables: dict[str, pa.Table]) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB holding ``tables`` (name -> table), closed to everything else (the module docstring)."""
    con = duckdb.connect(":memory:")
    try:
        for name, table in tables.items():
            con.register(f"_{name}_arrow", table)
            con.execute(f'CREATE TABLE "{name}" AS SELECT * FROM "_{name}_arrow"')
            con.unregister(f"_{name}_arrow")
        for statement in _SANDBOX:
            con.execute(statement)
    except BaseException:
        con.close()
        raise
    return con


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split())


def check_read_only(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    """Refuse (``SpecError``, one line) SQL that does not parse or holds a statement other than a SELECT."""
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as error:
        raise SpecError(f"query: {_one_line(error)}") from None
    if not statements:
        raise SpecError("query: no SQL statement given")
    for statement in statements:
        if statement.type not in READ_ONLY_STATEMENTS:
            kind = statement.type.name
            raise SpecError(
                f"query: {kind} statements are refused: a study query only reads the study's tables (SELECT)"
            )


def _execute(tables: dict[str, pa.Table], sql: str, state: dict[str, Any]) -> None:
    """The query thread's work: the sandbox, the check, the query; its result or error left in ``state``."""
    try:
        con = state["con"] = sandbox(tables)
        try:
            check_read_only(con, sql)
            cursor = state["cursor"] = con.cursor()  # the query's own handle: the main thread may interrupt it
            if not state.get("stopping"):
                result = cursor.sql(sql)
                state["rows"] = None if result is None else (list(result.columns), result.fetchall())
        finally:
            con.close()
    except Exception as error:  # handed to the main thread
        state["error"] = error


def query_tables(tables: dict[str, pa.Table], sql: str) -> tuple[list[str], list[tuple[Any, ...]]] | None:
    """Columns and rows of the last statement of ``sql`` over ``tables`` in their ``sandbox`` (None when it gives
    none). A query refused or that fails is a ``SpecError`` (one line). Everything DuckDB does runs in a thread so
    that a signal reaches the main thread at once whatever DuckDB is doing: Ctrl-C or SIGTERM interrupts the query
    and is raised again here (``KeyboardInterrupt`` / ``app.runs.signals.StopNow``: one line, exit 130 / 143)."""
    state: dict[str, Any] = {}
    done = threading.Event()  # not Thread.join: a join cut by a signal marks the thread ended while it runs on

    def work() -> None:
        try:
            _execute(tables, sql, state)
        finally:
            done.set()

    thread = threading.Thread(target=work, name="study-query", daemon=True)
    thread.start()
    try:
        while not done.wait(JOIN_SECS):
            pass
    except KeyboardInterrupt:  # StopNow (SIGTERM) is one too
        state["stopping"] = True
        for handle in (state.get("cursor"), state.get("con")):  # the query, or the tables' loading
            if handle is not None:
                with contextlib.suppress(duckdb.Error):
                    handle.interrupt()
        if not done.wait(INTERRUPT_SECS):  # the query stops within milliseconds; a load may not (a loaded machine)
            leave_running(thread)  # the command exits without finalizing the interpreter under it
        raise
    error = state.get("error")
    if isinstance(error, duckdb.Error):
        raise SpecError(f"query: {_one_line(error)}") from None
    if error is not None:
        raise error
    return state.get("rows")


JOIN_SECS = 0.1
"""How often the main thread looks up from waiting for a query (a signal is handled between looks)."""
INTERRUPT_SECS = 1.0
"""How long an interrupted query is given to stop before the command exits anyway."""
