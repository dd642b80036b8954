"""The workbench's public Python API: the ``rlbmi`` commands as functions, for notebooks and scripts.

This module is the only public one; everything else in ``app``, ``sim`` and ``decoder`` is internal and may change.
Each function builds its session exactly as its command does, through the same pipeline (``app.runs``) and the
same checks (``app.runs.requests``, ``checks``), so a result is the command's, bit for bit, with the same
settings:

- ``run(scenario, seed=...)`` is ``rlbmi run``; ``replay(path, ...)`` is ``rlbmi replay`` (epochs, runs and a
  held-out test included); ``compare(decoders, ...)`` is ``rlbmi compare``; ``study(spec, out=...)`` is
  ``rlbmi study run`` and ``read_study(folder)`` reads a study folder back; ``attribute(result)`` is the report's
  "who failed": each failed trial's attribution (user or decoder), and its agreement with the simulator's ground
  truth where there is one.
- Decoder settings are keyword arguments named as the decoders declare them (``step_size=0.3``,
  ``kernel_size="adaptive"``; the flags ``--step-size``, ``--kernel-size``): a setting the decoder does not have,
  or a value it does not take, is a ``ValueError`` naming it, from the checks the command line uses.
- Results are frozen dataclasses: ``.trials`` (a pandas DataFrame of the per-trial table, ``app.experiment.table``'s
  columns, typed: nullable integers, floats, booleans and strings; an empty cell is missing), ``.summary`` (a dict
  or DataFrame), ``.show()`` (the recording inline in a notebook through ``rerun-notebook``, else in the viewer)
  and ``.save(path)`` (the ``.rrd``, written whole or not at all).

The table is the one the command writes (``--metrics``), read back with the schema's own parsers: the command and
the API cannot differ. The recording is made to a temporary folder that lives as long as the result.
Importing this module is light (no torch, Rerun, pandas or Ray); each function imports what it needs when called.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import shutil
import sys
import tempfile
import weakref
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.runs.requests import MAX_GRID, MIN_GRID
from checks import MAX_TRIALS, check_choice, check_int, check_real

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "AttributionResult",
    "ComparisonResult",
    "Result",
    "StudyResult",
    "attribute",
    "compare",
    "read_study",
    "replay",
    "run",
    "study",
]

PROJECTIONS = ("pca", "kernel-pca", "lda")
"""The planes of Fig. 3, spelled as ``--projection`` takes them (``kernel_pca`` is taken too)."""
RECORDING = "recording.rrd"
TABLE = "trials.csv"
CURVES = "curves.csv"
EPOCH_COLUMNS = {"run": "Int64", "epoch": "Int64", "split": "string", "file_trial": "Int64"}
"""The columns a multi-epoch replay's table has before the per-trial table's (``app.runs.epochs``)."""
CURVE_COLUMNS = {"run": "Int64", "epoch": "Int64", "split": "string", "success": "float64", "n": "Int64"}
"""The per-epoch summary's columns (``rlbmi replay --summary``)."""
_DTYPES = {"int64": "Int64", "float64": "float64", "bool_": "boolean", "string": "string"}
"""A column's Arrow type (``app.experiment.table.Kind.arrow``) -> its pandas dtype (nullable)."""


# ------------------------------------------------------------------------------------------------ the results
def _in_notebook() -> bool:
    """Whether this runs in a Jupyter kernel (the viewer can then be shown inline)."""
    shell = sys.modules.get("IPython")
    get = getattr(shell, "get_ipython", None) if shell is not None else None
    kernel = get() if get is not None else None
    return kernel is not None and getattr(kernel, "kernel", None) is not None


@dataclass(frozen=True, eq=False)
class _Recorded:
    """What every result shares: the recording it made (None: nothing recorded, ``record=False`` or RERUN=off)."""

    recording: Path | None

    def _recording(self) -> Path:
        if self.recording is None or not self.recording.exists():
            raise ValueError("this result has no recording (record=False, or RERUN=off when it was made)")
        return self.recording

    def save(self, path: str | PathLike[str]) -> Path:
        """Write the recording to ``path`` (``.rrd``), whole or not at all (a temporary file renamed over it)."""
        from app.experiment.outputs import check_outputs, commit, make_temp

        source, target = self._recording(), Path(path)
        if target.suffix != ".rrd":
            raise ValueError(f"path {target}: a recording is saved as a .rrd file")
        check_outputs({"path": target}, inputs=[source])
        temp = make_temp(target)
        try:
            shutil.copyfile(source, temp)
            commit(temp, target)
        finally:
            temp.unlink(missing_ok=True)
        return target

    def show(self, *, width: int | str = "auto", height: int = 720) -> None:
        """Show the recording: inline in a Jupyter notebook (``rerun-notebook``'s widget, fed the ``.rrd``), else
        in the native viewer where a display exists (else say how to open it).

        In a notebook the viewer's code comes from the installed ``rerun-notebook``, inlined in the page
        (``RERUN_NOTEBOOK_ASSET=inline``, about 20 MB once per kernel) so that it works offline; set
        ``RERUN_NOTEBOOK_ASSET`` before the first ``show()`` to choose otherwise (its hosted URL is lighter)."""
        path = self._recording()
        if not _in_notebook():
            from app.runs.plan import open_in_viewer
            from app.viz.display import has_display

            if has_display():
                open_in_viewer(path)
            else:  # the temporary file goes with the result: say how to keep it
                print("no display here: result.save('NAME.rrd'), then `rerun NAME.rrd` (or `rerun --web-viewer`)")
            return
        from IPython.display import display

        # The viewer's code and wasm from the installed rerun-notebook, inlined in the page, unless the user chose
        # otherwise: its default fetches them from app.rerun.io, which an offline lab (or a firewalled one) lacks.
        # Read by rerun_notebook when it is first imported.
        os.environ.setdefault("RERUN_NOTEBOOK_ASSET", "inline")
        from rerun_notebook import Viewer

        viewer = Viewer(width=width, height=height)
        display(viewer)  # shown here, not returned: a returned widget would be shown twice as a cell's value
        viewer.send_rrd(path.read_bytes())  # queued until the page's viewer says it is ready


@dataclass(frozen=True, eq=False)
class Result(_Recorded):
    """A session of ``run`` or ``replay``: the per-trial table, its summary and the recording.

    A multi-epoch replay's table has ``run, epoch, split, file_trial`` before the per-trial columns (one row per
    training trial as learned and one per held-out trial per epoch), and ``curves`` its per-epoch success."""

    name: str
    """The session's name (``paper-exp2``, ``replay-<file>``): the default recording's stem."""
    trials: pd.DataFrame
    """One row per trial: the columns of ``rlbmi run --metrics`` (``app.experiment.table``)."""
    summary: dict[str, Any]
    """Trials, successes, success rate, failures per cause (hindsight), trials to criterion (``CRITERION``), the
    command's line."""
    curves: pd.DataFrame | None = None
    """A multi-epoch replay's ``run, epoch, split, success, n`` (``--summary``); None for a single pass."""
    stop_signal: int | None = None
    """The signal that stopped the session early (Ctrl-C in a notebook: SIGINT), if one did."""


@dataclass(frozen=True, eq=False)
class ComparisonResult(_Recorded):
    """``compare``: every decoder on the same source."""

    trials: pd.DataFrame
    """Every decoder's per-trial table, a ``decoder`` column first."""
    summary: pd.DataFrame
    """One row per decoder: the command's summary table (success, failures per cause, trials to criterion)."""
    handling: str
    """How the decoders were put on the same trials (one sentence)."""


@dataclass(frozen=True, eq=False)
class StudyResult(_Recorded):
    """A study folder's tables (``runs.parquet``, ``trials.parquet``) and summary; ``query`` runs DuckDB SQL."""

    folder: Path
    runs: pd.DataFrame
    """One row per run: its source, condition, seed and scores."""
    trials: pd.DataFrame
    """One row per trial of every run: the per-trial table's columns after the run's keys."""
    summary: pd.DataFrame
    """One row per source x condition (``rlbmi study show``)."""
    _tables: dict[str, Any] = field(repr=False, default_factory=dict)

    def query(self, sql: str) -> pd.DataFrame:
        """Read-only DuckDB SQL over the views ``runs`` and ``trials`` (``rlbmi study query``)."""
        import pandas as pd

        from app.study.query import query_tables

        answer = query_tables(self._tables, sql)
        if answer is None:
            return pd.DataFrame()
        columns, rows = answer
        return pd.DataFrame(rows, columns=columns)


@dataclass(frozen=True, eq=False)
class AttributionResult:
    """``attribute``: who failed on each failed trial, and how often that matches the ground truth."""

    trials: pd.DataFrame
    """One row per failed trial: trial, target, action, lapse, lapse_kind, attribution, attribution_causal."""
    summary: dict[str, Any]
    """Failures, per cause and form; with ground truth (a simulated subject), each form's agreement with it."""


# ------------------------------------------------------------------------------------------------ the table
def _read_table(path: Path, leading: Mapping[str, str] | None = None) -> pd.DataFrame:
    """A table the commands write (``--metrics``), typed by its schema: each cell parsed by its column's parser
    (``app.experiment.table.Column.parse``), an empty cell missing. ``leading``: columns before the schema's."""
    import pandas as pd

    from app.experiment.table import COLUMN, actions_of

    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    per_action = actions_of(header)
    leading = leading or {}
    data: dict[str, Any] = {}
    for index, name in enumerate(header):
        cells = [row[index] for row in body]
        if name in leading:
            kind = leading[name]
            parse = {"Int64": int, "float64": float, "string": str}[kind]
            data[name] = pd.array([None if c == "" else parse(c) for c in cells], dtype=kind)
            continue
        column = COLUMN["q_{action}"] if name in per_action else COLUMN[name]
        data[name] = pd.array([column.kind.value(column.parse(c)) for c in cells], dtype=_DTYPES[column.kind.arrow])
    return pd.DataFrame(data, columns=header)


def _table_summary(trials: pd.DataFrame) -> dict[str, Any]:
    """The summary of a per-trial table: the comparison's numbers (``app.experiment.compare.SummaryRow``)."""
    from app.experiment.compare import CRITERION

    success = [bool(v) for v in trials["success"]]
    n = len(success)
    who = trials["attribution"]
    return {
        "trials": n,
        "successes": sum(success),
        "success_rate": sum(success) / n if n else float("nan"),
        "user_failures": int((who == "user").sum()),
        "decoder_failures": int((who == "decoder").sum()),
        "undetermined_failures": int((who == "undetermined").sum()),
        "trials_to_criterion": CRITERION.first_trial(success),
    }


# ------------------------------------------------------------------------------------------------ the checks
def _projection(projection: str) -> str:
    check_choice("projection", projection.replace("_", "-"), PROJECTIONS)
    return projection.replace("-", "_")


def _check_common(seed: int, grid_size: int, frame_every: int | None, trials: int | None = None) -> None:
    """The checks of the flags every session command has (``app.cli.parser``'s types, ``checks``' bounds)."""
    check_int("seed", seed, low=0)
    check_int("grid_size", grid_size, low=MIN_GRID, high=MAX_GRID)
    if frame_every is not None:
        check_int("frame_every", frame_every, low=0, low_open=True)
    if trials is not None:
        check_int("trials", trials, low=0, low_open=True, high=MAX_TRIALS)


class _Workspace:
    """A temporary folder for a result's recording and tables, removed when the result is collected."""

    def __init__(self) -> None:
        self.path = Path(tempfile.mkdtemp(prefix="rlbmi-api-"))

    def keep_with(self, owner: object) -> None:
        weakref.finalize(owner, shutil.rmtree, self.path, ignore_errors=True)

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


@contextlib.contextmanager
def _quiet(work: _Workspace) -> Iterator[None]:
    """Print what the command prints, but the lines naming the temporary files (``recording: /tmp/...``)."""
    buffer = io.StringIO()
    try:
        with contextlib.redirect_stdout(buffer):
            yield
    finally:
        for line in buffer.getvalue().splitlines():
            if str(work.path) not in line:
                print(line)


def _options(work: _Workspace, *, record: bool, projection: str, grid_size: int, frame_every: int | None) -> Any:
    from app.runs.options import RunOptions

    return RunOptions(
        save=work.path / RECORDING if record else None,
        headless=True,
        projection=_projection(projection),
        grid_size=grid_size,
        frame_every=frame_every,
        metrics=work.path / TABLE,
        progress=False,
    )


def _recording(work: _Workspace) -> Path | None:
    path = work.path / RECORDING
    return path if path.exists() else None


# ------------------------------------------------------------------------------------------------ the commands
def run(
    scenario: str = "paper-exp2",
    *,
    seed: int = 0,
    decoder: str | None = None,
    trials: int | None = None,
    projection: str = "pca",
    grid_size: int = 128,
    frame_every: int | None = None,
    record: bool = True,
    **settings: Any,
) -> Result:
    """Run ``scenario`` in closed loop (``rlbmi run --scenario S --seed N``): the same session, table and recording.

    ``decoder``: ``qktd`` (the paper's, the default), ``linear``, ``mlp`` or ``supervised``; ``settings``: its
    hyperparameters (``step_size``, ``discount``, ``trace_decay``, ``kernel_size``, ...), defaulting to the
    scenario's. ``trials``: the session's length (default the scenario's). ``projection``: ``pca``,
    ``kernel-pca`` or ``lda``, the plane of Fig. 3; ``grid_size``: Q image nodes per axis; ``frame_every``: heavy
    frames every K trials (None: chosen as the command chooses it). ``record`` False: no recording (faster)."""
    from app.experiment.scenarios import get_scenario
    from app.runs.pipeline import run_recorded
    from app.runs.requests import check_inert_settings, decoder_settings
    from app.runs.sources import ScenarioSource

    _check_common(seed, grid_size, frame_every, trials)
    chosen = get_scenario(scenario)
    given = decoder_settings(settings, decoder=decoder)
    chosen = chosen.with_overrides(n_trials=trials, decoder=given)
    check_inert_settings(given, chosen.decoder)
    work = _Workspace()
    try:
        options = _options(work, record=record, projection=projection, grid_size=grid_size, frame_every=frame_every)
        with _quiet(work):
            session = run_recorded(ScenarioSource(chosen, seed), options=options)
        table = _read_table(work.path / TABLE)
    except BaseException:
        work.discard()
        raise
    summary = {**_table_summary(table), "line": session.summary_line()}
    result = Result(_recording(work), chosen.name, table, summary, stop_signal=session.stop_signal)
    work.keep_with(result)
    return result


def replay(
    path: str | PathLike[str],
    *,
    seed: int = 0,
    decoder: str | None = None,
    epochs: int | None = None,
    runs: int | None = None,
    test_fraction: float | None = None,
    order: str | None = None,
    protocol: str = "paper",
    epsilon_decay_epochs: int | None = None,
    attribution: str = "none",
    draw_runs: str = "first",
    projection: str = "pca",
    grid_size: int = 128,
    frame_every: int | None = None,
    record: bool = True,
    read: Mapping[str, Any] | None = None,
    **settings: Any,
) -> Result:
    """Replay a recorded session (NWB, NPZ, CSV or MAT) through the decoder (``rlbmi replay FILE``).

    ``epochs``, ``runs``, ``test_fraction`` (held out per run, stratified), ``order`` (``epoch``, ``run``,
    ``file``), ``protocol`` (``paper`` or ``lab2022``), ``epsilon_decay_epochs``, ``attribution`` (``none`` or
    ``last-epoch``) and ``draw_runs`` (``first`` or ``all``) are the command's epoch flags; with the defaults the
    replay is one pass in file order. ``read``: the format options (``window_secs``, ``go_cue_column``,
    ``target_column``, ``outcome_column``, ``states_variable``, ``targets_variable``, ``outcomes_variable``,
    ``trials_variable``, ``window_ms=(start, end)``), each refused with a file it does not apply to. The rest as
    ``run``."""
    from app.recordings import load_recording
    from app.runs.requests import FORMAT_OPTIONS, check_epoch_work, check_read_settings, epoch_plan, read_settings
    from app.viz.styles import check_action_count

    _check_common(seed, grid_size, frame_every)
    for name, value, choices in (
        ("order", order, ("epoch", "run", "file", None)),
        ("protocol", protocol, _protocols()),
        ("attribution", attribution, ("none", "last-epoch")),
        ("draw_runs", draw_runs, ("first", "all")),
    ):
        check_choice(name, value, choices)
    for name, value in (("epochs", epochs), ("runs", runs), ("epsilon_decay_epochs", epsilon_decay_epochs)):
        if value is not None:
            check_int(name, value, low=0, low_open=True)
    if test_fraction is not None:
        check_real("test_fraction", test_fraction, low=0.0, high=1.0, high_open=True)
    source, read = Path(path), dict(read or {})
    unknown = sorted(set(read) - set(FORMAT_OPTIONS))
    if unknown:
        raise ValueError(f"read: unknown format option {unknown[0]!r}; choose from {', '.join(FORMAT_OPTIONS)}")
    check_read_settings(read, source)
    recording = load_recording(source, read_settings(read))
    check_action_count(len(recording.action_names))
    plan, overrides = epoch_plan(
        recording,
        _given(settings, decoder),
        seed=seed,
        protocol=protocol,
        epochs=epochs,
        runs=runs,
        test_fraction=test_fraction,
        order=order,
        attribution=attribution,
        epsilon_decay_epochs=epsilon_decay_epochs,
    )
    check_epoch_work(plan, recording.n_trials)
    work = _Workspace()
    try:
        options = _options(work, record=record, projection=projection, grid_size=grid_size, frame_every=frame_every)
        with _quiet(work):
            result = _replay_session(recording, plan, overrides, options, work, seed=seed, draw_runs=draw_runs)
    except BaseException:
        work.discard()
        raise
    work.keep_with(result)
    return result


def _protocols() -> tuple[str, ...]:
    from app.experiment.epochs import PROTOCOLS

    return tuple(PROTOCOLS)


def _given(settings: Mapping[str, Any], decoder: str | None) -> dict[str, Any]:
    from app.runs.requests import decoder_settings

    return decoder_settings(settings, decoder=decoder)


def _replay_session(
    recording: Any, plan: Any, overrides: dict[str, Any], options: Any, work: _Workspace, *, seed: int, draw_runs: str
) -> Result:
    """The replay as ``rlbmi replay`` runs it: one pass (``run_recorded``) or epochs and runs (``run_epochs``)."""
    from app.experiment.replay import replay_summary_line
    from app.runs.epochs import run_epochs
    from app.runs.pipeline import run_recorded
    from app.runs.sources import ReplaySource

    name = f"replay-{recording.source.stem}"
    if plan.single_pass:
        session = run_recorded(ReplaySource(recording, seed=seed, decoder=overrides), options=options)
        table = _read_table(work.path / TABLE)
        summary = {**_table_summary(table), "line": replay_summary_line(session)}
        return Result(_recording(work), name, table, summary, stop_signal=session.stop_signal)
    curves_path = work.path / CURVES
    outcome = run_epochs(
        recording,
        plan,
        decoder_settings=overrides,
        options=options,
        summary_path=curves_path,
        draw_runs=draw_runs,
        name=name,
    )
    table = _read_table(work.path / TABLE, leading=EPOCH_COLUMNS)
    curves = _read_table(curves_path, leading=CURVE_COLUMNS)
    summary = {
        "runs": plan.runs,
        "epochs": plan.epochs,
        "trials_learned": outcome.n_trials,
        "line": f"{name}: {plan.runs} run(s) x {plan.epochs} epoch(s), {outcome.n_trials} trials learned"
        + outcome.decoder_line(plan),
    }
    return Result(_recording(work), name, table, summary, curves=curves, stop_signal=outcome.stop_signal)


def compare(
    decoders: Sequence[str] | str = ("qktd", "mlp", "linear", "supervised"),
    *,
    scenario: str | None = None,
    recording: str | PathLike[str] | None = None,
    seed: int = 0,
    trials: int | None = None,
    projection: str = "pca",
    grid_size: int = 128,
    frame_every: int = 1,
    record: bool = True,
    read: Mapping[str, Any] | None = None,
) -> ComparisonResult:
    """Run several decoders on one scenario (each its own closed loop, same seed) or one recording
    (``rlbmi compare --decoders a,b --scenario S`` / ``--recording FILE``): one recording, one summary."""
    import pandas as pd

    from app.experiment.compare import parse_decoders
    from app.experiment.scenarios import get_scenario
    from app.recordings import load_recording
    from app.runs.compare import record_to_plan, run_comparison
    from app.runs.options import RunOptions
    from app.runs.plan import plan_outputs
    from app.runs.requests import check_read_settings, read_settings

    names = parse_decoders(decoders if isinstance(decoders, str) else ",".join(decoders))
    _check_common(seed, grid_size, frame_every, trials)
    if recording is not None and trials is not None:
        raise ValueError("trials applies to a scenario; a recording is replayed whole")
    check_read_settings(dict(read or {}), None if recording is None else Path(recording))
    chosen = loaded = None
    if recording is not None:
        loaded = load_recording(Path(recording), read_settings(dict(read or {})))
        source, n_trials, n_actions = loaded.source.stem, loaded.n_trials, len(loaded.target_labels)
    else:
        chosen = get_scenario(scenario or "paper-exp2").with_overrides(n_trials=trials)
        source, n_trials, n_actions = chosen.name, chosen.n_trials, chosen.n_targets
    work = _Workspace()
    try:
        options = RunOptions(
            save=work.path / RECORDING if record else None,
            headless=True,
            projection=_projection(projection),
            grid_size=grid_size,
            frame_every=frame_every,
        )
        plan = plan_outputs(
            name=f"compare-{source}", seed=seed, options=options, n_trials=n_trials, n_actions=n_actions,
            blueprint=lambda: None,
        )  # fmt: skip
        try:
            with _quiet(work):
                comparison = run_comparison(
                    names,
                    scenario=chosen,
                    recording=loaded,
                    seed=seed,
                    frames=plan.recording,
                    projection=options.projection,
                    grid_size=grid_size,
                    frame_every=frame_every,
                )
                error = record_to_plan(comparison, plan)
        except BaseException:
            plan.discard()
            raise
        if error is not None:
            raise OSError(error)
        trials_table = _comparison_table(comparison, work)
    except BaseException:
        work.discard()
        raise
    summary = pd.DataFrame([vars(row) for row in comparison.rows()])
    result = ComparisonResult(_recording(work), trials_table, summary, comparison.handling())
    work.keep_with(result)
    return result


def _comparison_table(comparison: Any, work: _Workspace) -> pd.DataFrame:
    """Every decoder's per-trial table (written as ``--metrics`` writes one, read back), a ``decoder`` column first."""
    import pandas as pd

    from app.experiment.metrics import write_table

    tables = []
    for decoder_run in comparison.runs:
        path, session = work.path / f"{decoder_run.name}.csv", decoder_run.session
        recorded = any(t.recorded_success is not None for t in session.trials)
        write_table(path, session.trials, session.action_names, attribution=decoder_run.attribution, recorded=recorded)
        tables.append(_read_table(path).assign(decoder=decoder_run.name))
    table = pd.concat(tables, ignore_index=True)
    return table[["decoder", *[c for c in table.columns if c != "decoder"]]]


def study(
    spec: str | PathLike[str] | Mapping[str, Any],
    *,
    out: str | PathLike[str],
    workers: int | None = None,
    address: str | None = None,
    batch_size: int | None = None,
) -> StudyResult:
    """Run a study (``rlbmi study run SPEC --out DIR``) on a local Ray (``workers`` CPUs) or the cluster at
    ``address``; what is already done in ``out`` is kept (a resume). ``spec``: a TOML file, or its content as a
    mapping (``{"scenarios": ["paper-exp2"], "seeds": "0-3", "grid": {"step_size": [0.1, 0.5]}}``)."""
    from app.study.execute import run_study
    from app.study.outputs import write_outputs
    from app.study.results import StudyDir
    from app.study.spec import load_spec, spec_from_mapping

    if workers is not None:
        check_int("workers", workers, low=0, low_open=True)
    if batch_size is not None:
        check_int("batch_size", batch_size, low=0, low_open=True)
    chosen = spec_from_mapping(spec, base_dir=Path.cwd()) if isinstance(spec, Mapping) else load_spec(Path(spec))
    folder = StudyDir(Path(out))
    folder.prepare(chosen)  # refuses another study's folder before Ray starts
    run_study(chosen, folder, address=address, workers=workers, batch_size=batch_size, progress=False)
    write_outputs(chosen, folder)
    return read_study(out)


def read_study(folder: str | PathLike[str]) -> StudyResult:
    """A study folder's tables, summary and recording (``rlbmi study show`` / ``query``), finished or not."""
    import pandas as pd
    import pyarrow as pa

    from app.study.outputs import RECORDING_FILE
    from app.study.results import StudyDir, runs_table, trials_table
    from app.study.spec import SpecError
    from app.study.summary import summarize

    path = Path(folder)
    if not path.is_dir():
        raise SpecError(f"{path} is not a folder")
    study_dir = StudyDir(path)
    spec = study_dir.read_spec()
    runs, trials = study_dir.merged()
    runs = runs if runs.num_columns else runs_table(spec, [])
    trials = trials if trials.num_columns else trials_table([])
    mapper = {pa.int64(): pd.Int64Dtype(), pa.bool_(): pd.BooleanDtype(), pa.string(): pd.StringDtype()}.get
    summary = pd.DataFrame([vars(row) for row in summarize(spec, runs)])
    recording = path / RECORDING_FILE
    return StudyResult(
        recording if recording.exists() else None,
        path,
        runs.to_pandas(types_mapper=mapper),
        trials.to_pandas(types_mapper=mapper),
        summary,
        {"runs": runs, "trials": trials},
    )


def attribute(result: Result | ComparisonResult | pd.DataFrame) -> AttributionResult:
    """Who failed, the user or the decoder, on each failed trial of a session (``rlbmi report``'s table): both
    forms (``attribution``: in hindsight, ``attribution_causal``: as known at the trial; docs/attribution.md).

    Where the simulator's ground truth is known (``lapse``), each form is scored against it: a failure on a lapsed
    trial is the user's, any other the decoder's."""
    table = result if not isinstance(result, Result | ComparisonResult) else result.trials
    needed = {"trial", "success", "attribution", "attribution_causal", "lapse"}
    missing = sorted(needed - set(table.columns))
    if missing:
        raise ValueError(f"result: a per-trial table is needed; it lacks {', '.join(missing)}")
    failed = table[~table["success"].astype(bool)]
    keep = [c for c in ("decoder", "run", "epoch", "split") if c in table.columns]
    keep += ["trial", "target", "action", "lapse", "lapse_kind", "attribution", "attribution_causal"]
    failed = failed[[c for c in keep if c in table.columns]].reset_index(drop=True)
    summary: dict[str, Any] = {"failures": len(failed)}
    known = failed[failed["lapse"].notna()]
    for form, column in (("hindsight", "attribution"), ("causal", "attribution_causal")):
        summary[f"user_{form}"] = int((failed[column] == "user").sum())
        summary[f"decoder_{form}"] = int((failed[column] == "decoder").sum())
        if len(known):
            truth = known["lapse"].map({True: "user", False: "decoder"})
            decided = known[column].notna()
            summary[f"agreement_{form}"] = float((known[column][decided] == truth[decided]).mean())
    summary["ground_truth"] = bool(len(known))
    return AttributionResult(failed, summary)
