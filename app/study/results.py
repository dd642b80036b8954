"""A study's folder: the resolved spec, the tables (Parquet), batches as they finish, resume, DuckDB queries.

    DIR/study.toml        the resolved spec (running a spec into DIR again resumes when it is the same study)
    DIR/runs.parquet      one row per run: its key, the grid's values, its measures, wall time, status, error
    DIR/trials.parquet    one row per trial per run: the run's key and the metrics table's columns
                          (``app.experiment.table``, typed)
    DIR/parts/            the batches finished since the tables were last merged (merged at the end of a study)

Every file is written to a temporary name in its folder and renamed over its final name
(``app.experiment.outputs``), so a reader (or a killed study) only ever sees whole files. A batch writes its
trials first and its runs second: a batch is done when its runs part exists, and a trials part without one is a
batch that was cut off (ignored, then removed).
Tables are sorted by key (source, condition, seed[, trial]), so the same study gives the same tables whatever
the number of workers, the batch size or where it ran (only ``wall_secs`` differs).
"""

from __future__ import annotations

import itertools
import os
import time
import tomllib
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from app.experiment.outputs import TEMP_SUFFIX, OutputError, atomic_file, atomic_path
from app.experiment.table import actions_of, arrow_fields, column_names, has_optional
from app.runs.signals import hold_signals
from app.study.spec import RunKey, SpecError, StudySpec, format_value, spec_from_mapping
from app.study.worker import FAILED, OK, RunResult

SPEC_FILE, RUNS_FILE, TRIALS_FILE, PARTS_DIR = "study.toml", "runs.parquet", "trials.parquet", "parts"
KEY_COLUMNS = ("source", "condition", "seed")
KEY_FIELDS: tuple[tuple[str, pa.DataType], ...] = (
    ("source", pa.string()),
    ("condition", pa.string()),
    ("seed", pa.int64()),
)
"""The key of a run, first in both tables."""

RUN_COLUMNS: tuple[tuple[str, pa.DataType], ...] = (
    ("status", pa.string()),  # "ok" or "failed"
    ("error", pa.string()),  # a failed run's one-line error
    ("n_trials", pa.int64()),
    ("successes", pa.int64()),
    ("success_rate", pa.float64()),  # successes / n_trials, from the trials' success column
    ("failures", pa.int64()),
    ("lapses", pa.int64()),  # ground-truth lapses (null for recordings)
    ("lapse_failures", pa.int64()),  # failed trials that were lapses
    ("attribution_accuracy", pa.float64()),  # balanced accuracy of the hindsight attribution vs the lapses
    ("attribution_accuracy_causal", pa.float64()),  # the same for the causal attribution
    ("final_kernel_size", pa.float64()),  # the decoder's kernel size at the end
    ("final_n_centers", pa.int64()),  # its dictionary size at the end
    ("wall_secs", pa.float64()),  # the run's time in its worker
)
"""The measures of ``runs.parquet``, after the key, the source kind and the grid's columns."""


# ------------------------------------------------------------------ files
def write_atomic(path: Path, data: bytes | str, *, what: str) -> None:
    """Write ``data`` (text as UTF-8) whole or not at all (``app.experiment.outputs.atomic_file``)."""
    with atomic_file(path, what=what) as file:
        file.write(data.encode("utf-8") if isinstance(data, str) else data)


def write_table(path: Path, table: pa.Table) -> None:
    """A Parquet table, whole or not at all (``app.experiment.outputs.atomic_path``)."""
    with atomic_path(path, what="the study table") as temp:
        pq.write_table(table, temp)


# ------------------------------------------------------------------ tables
def _grid_type(values: Sequence[Any]) -> pa.DataType:
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return pa.int64()
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return pa.float64()
    return pa.string()  # mixed, e.g. kernel_size = [1.0, "adaptive"]: every value as text


def runs_schema(spec: StudySpec) -> pa.Schema:
    grid = [(key, _grid_type(values)) for key, values in spec.grid]
    return pa.schema([*KEY_FIELDS, ("source_kind", pa.string()), *grid, *RUN_COLUMNS])


def runs_table(spec: StudySpec, results: Iterable[RunResult]) -> pa.Table:
    schema = runs_schema(spec)
    text = {key for key, values in spec.grid if _grid_type(values) == pa.string()}
    kinds = dict(spec.sources())
    by_label = {c.label: c for c in spec.conditions}
    rows = []
    for result in results:
        key = result.key
        row = {"source": key.source, "condition": key.condition, "seed": key.seed, "source_kind": kinds[key.source]}
        for name, value in by_label[key.condition].values:
            row[name] = format_value(value) if name in text else value
        row.update(result.run)
        rows.append(row)
    return pa.Table.from_pylist(rows, schema=schema)


def trials_table(results: Iterable[RunResult]) -> pa.Table:
    """One row per trial per run: the run's key and its trials' typed rows (``app.experiment.table``), with the
    union of the runs' per-action columns and the optional columns when a run has them."""
    rows: list[dict[str, Any]] = []
    actions: list[str] = []
    recorded = False
    for result in results:
        key = {"source": result.key.source, "condition": result.key.condition, "seed": result.key.seed}
        for trial in result.trials:
            rows.append({**key, **trial})
            recorded = recorded or has_optional(trial)
            actions.extend(a for a in actions_of(trial).values() if a not in actions)
    fields = [*KEY_FIELDS, *arrow_fields(actions, recorded=recorded)]
    return pa.Table.from_pylist(rows, schema=pa.schema(fields))


def _sorted(table: pa.Table, keys: Sequence[str]) -> pa.Table:
    return table.sort_by([(k, "ascending") for k in keys]) if table.num_rows else table


def _canonical_trials(table: pa.Table) -> pa.Table:
    """Trials columns in the canonical order: key, metrics with the q columns by first appearance (sorted rows)."""
    table = _sorted(table, (*KEY_COLUMNS, "trial"))
    by_name = actions_of(table.column_names)
    first = {action: (_first_valid(table.column(name)), action) for name, action in by_name.items()}
    actions = sorted(first, key=first.__getitem__)
    return table.select([*KEY_COLUMNS, *column_names(actions, recorded=has_optional(table.column_names))])


def _first_valid(column: pa.ChunkedArray) -> int:
    valid = pc.indices_nonzero(pc.is_valid(column))
    return int(valid[0].as_py()) if len(valid) else column.length()


# ------------------------------------------------------------------ the folder
class StudyDir:
    """The files of one study (see the module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.parts = self.path / PARTS_DIR
        self._counter = itertools.count()

    @property
    def spec_path(self) -> Path:
        return self.path / SPEC_FILE

    @property
    def runs_path(self) -> Path:
        return self.path / RUNS_FILE

    @property
    def trials_path(self) -> Path:
        return self.path / TRIALS_FILE

    def exists(self) -> bool:
        return self.spec_path.is_file()

    def read_spec(self) -> StudySpec:
        try:
            data = tomllib.loads(self.spec_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SpecError(f"{self.path} holds no study ({SPEC_FILE} is missing)") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
            raise SpecError(f"{self.spec_path} cannot be read: {' '.join(str(error).split())}") from None
        return spec_from_mapping(data, base_dir=self.path)

    def prepare(self, spec: StudySpec) -> None:
        """Make the folder for ``spec``, or check that the study it holds is the same one (a resume)."""
        if self.path.exists() and not self.path.is_dir():
            raise SpecError(f"--out {self.path} is a file, not a folder")
        if self.exists():
            if self.read_spec().as_dict() != spec.as_dict():
                raise SpecError(f"--out {self.path} holds another study ({self.spec_path} differs); give a new folder")
            return
        if self.path.is_dir() and any(not _own_leftover(p.name) for p in self.path.iterdir()):
            raise SpecError(
                f"--out {self.path} is a folder that holds no study ({SPEC_FILE} is missing) and is not empty: "
                "give a new or empty folder"
            )
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            with hold_signals():  # a Ctrl-C now lands after the file is written or removed, never between
                write_atomic(self.spec_path, spec.to_toml(), what="the study spec")
        except OSError as error:
            raise SpecError(f"--out {self.path} cannot be written ({error.strerror})") from None
        except OutputError as error:
            raise SpecError(f"--out {self.path}: {error}") from None

    # -- batches
    def write_batch(self, spec: StudySpec, results: Sequence[RunResult]) -> None:
        """One finished batch: its trials part, then its runs part (the batch is done once that exists)."""
        self.parts.mkdir(exist_ok=True)
        name = f"{time.time_ns():020d}-{os.getpid()}-{next(self._counter):06d}"
        write_table(self.parts / f"trials-{name}.parquet", trials_table(results))
        write_table(self.parts / f"runs-{name}.parquet", runs_table(spec, results))

    def _part_names(self) -> list[str]:
        if not self.parts.is_dir():
            return []
        return sorted(p.name[len("runs-") : -len(".parquet")] for p in self.parts.glob("runs-*.parquet"))

    # -- reading and merging
    def merged(self) -> tuple[pa.Table, pa.Table]:
        """(runs, trials) of every finished run: the merged tables and the parts since, one row per run key
        (a finished run over a failed one, a part over the merged tables, a later part over an earlier one)."""
        runs, trials = [], []
        if self.runs_path.is_file():
            runs.append(_tagged(pq.read_table(self.runs_path), ""))
            if self.trials_path.is_file():
                trials.append(_tagged(pq.read_table(self.trials_path), ""))
        for name in self._part_names():
            runs.append(_tagged(pq.read_table(self.parts / f"runs-{name}.parquet"), name))
            trials_part = self.parts / f"trials-{name}.parquet"
            if trials_part.is_file():
                trials.append(_tagged(pq.read_table(trials_part), name))
        if not runs:
            return pa.table({}), pa.table({})
        all_runs = pa.concat_tables(runs, promote_options="permissive")
        if not all_runs.num_rows:  # stopped before its first batch: nothing to choose from
            return all_runs.drop_columns(["_part"]), pa.table({})
        chosen = _choose(all_runs)
        all_runs = all_runs.take(chosen)
        keep = {
            (r["source"], r["condition"], r["seed"], r["_part"])
            for r in all_runs.select([*KEY_COLUMNS, "_part"]).to_pylist()
        }
        out_runs = _sorted(all_runs.drop_columns(["_part"]), KEY_COLUMNS)
        if trials:
            all_trials = pa.concat_tables(trials, promote_options="permissive")
            tags = all_trials.select([*KEY_COLUMNS, "_part"]).to_pylist()
            mask = pa.array([(t["source"], t["condition"], t["seed"], t["_part"]) in keep for t in tags], pa.bool_())
            out_trials = _canonical_trials(all_trials.filter(mask).drop_columns(["_part"]))
        else:
            out_trials = pa.table({})
        return out_runs, out_trials

    def done(self) -> set[RunKey]:
        """Keys of the runs that finished (status ok); failed runs are run again on a resume."""
        runs, _ = self.merged()
        if not runs.num_rows:
            return set()
        rows = runs.select([*KEY_COLUMNS, "status"]).to_pylist()
        return {RunKey(r["source"], r["condition"], r["seed"]) for r in rows if r["status"] == OK}

    def consolidate(self, spec: StudySpec) -> tuple[pa.Table, pa.Table]:
        """Merge the parts into ``runs.parquet`` and ``trials.parquet`` (atomically), then remove the parts."""
        runs, trials = self.merged()
        if not runs.num_columns:
            runs = runs_table(spec, [])
        if not trials.num_columns:
            trials = trials_table([])
        if self._part_names() or not self.runs_path.is_file() or not self.trials_path.is_file():
            write_table(self.runs_path, runs)
            write_table(self.trials_path, trials)
        if self.parts.is_dir():
            for path in self.parts.iterdir():
                if path.name.endswith(".parquet") or path.name.endswith(TEMP_SUFFIX):
                    path.unlink()
        return runs, trials

    def failed(self) -> list[dict[str, Any]]:
        runs, _ = self.merged()
        if not runs.num_rows:
            return []
        return [r for r in runs.select([*KEY_COLUMNS, "status", "error"]).to_pylist() if r["status"] == FAILED]


def _own_leftover(name: str) -> bool:
    """A file a study's start-up may leave in its folder before ``study.toml`` exists: a temporary spec."""
    return name.startswith(f".{SPEC_FILE}.") and name.endswith(TEMP_SUFFIX)


def _tagged(table: pa.Table, part: str) -> pa.Table:
    return table.append_column("_part", pa.array([part] * table.num_rows, pa.string()))


def _choose(runs: pa.Table) -> list[int]:
    """Row index kept per run key: ok over failed, then the latest part (the merged tables are part "")."""
    rows = runs.select([*KEY_COLUMNS, "status", "_part"]).to_pylist()
    best: dict[tuple[str, str, int], int] = {}
    for index, row in enumerate(rows):
        key = (row["source"], row["condition"], row["seed"])
        rank = (row["status"] == OK, row["_part"])
        if key not in best or rank >= _rank(rows[best[key]]):
            best[key] = index
    return sorted(best.values())


def _rank(row: dict[str, Any]) -> tuple[bool, str]:
    return (row["status"] == OK, row["_part"])
