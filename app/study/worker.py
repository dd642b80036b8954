"""The runs of a study, as a worker process does them (no Ray here: ``app.study.execute`` sends batches).

A run is what ``rlbmi run --scenario S --seed N --headless --metrics`` (or ``rlbmi replay FILE``) does, with the
condition's settings as its flags: the same source and pipeline (``app.runs``: the session and both forms of its
attribution), the same per-trial table (``metrics_columns``), typed. A run that
raises is a row with status ``failed`` and its one-line error; the batch goes on.

One ``StudyWorker`` lives per worker process, across every batch the process is given (``process_worker``):
it keeps what can be reused between runs (loaded recordings; and, once ``app.experiment.loop`` has it, the
session cache that builds the PyBullet environment once per process).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from app.analysis.attribution import SessionAttribution, attribute_session
from app.experiment.loop import SessionCache
from app.experiment.records import NO_GROUND_TRUTH, Session, TrialRecord
from app.experiment.scoring import score_attributions
from app.experiment.table import Attributions, typed_row
from app.experiment.verdicts import form_pair
from app.recordings import NWBOptions, ReadOptions, RecordedSession, load_recording
from app.runs.pipeline import drive
from app.runs.sources import ReplaySource, ScenarioSource, Source
from app.study.spec import RECORDING, RunKey, RunTask
from decoder.names import install_plugins

OK, FAILED = "ok", "failed"
"""A run's ``status``."""


@dataclass
class RunResult:
    """One run's row of ``runs.parquet`` (without the grid's columns) and its rows of ``trials.parquet``."""

    key: RunKey
    run: dict[str, Any]
    """The run's measures (see ``app.study.results.RUN_COLUMNS``)."""
    trials: list[dict[str, Any]] = field(default_factory=list)
    """One row per trial: the metrics table's columns, typed (empty cells are None)."""


def _cell(value: float | None) -> float | None:
    return None if value is None or math.isnan(value) else float(value)


def _count(value: int | None) -> int | None:
    """A count a decoder may not have (``n_centers`` of a decoder without centres): None then."""
    return None if value is None else int(value)


def trial_row(
    record: TrialRecord, action_names: Sequence[str], cells: Attributions, *, recorded: bool = False
) -> dict[str, Any]:
    """The metrics table's row of a trial (``app.experiment.table.typed_row``): numbers as numbers, 0/1 as
    booleans, empty cells as None; ``cells``: its (hindsight, causal) attribution; ``recorded`` adds
    ``recorded_success``."""
    return typed_row(record, action_names, recorded=recorded, attribution=cells)


def session_rows(
    session: Session, attribution: SessionAttribution | None = None
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A finished session's measures (its row of ``runs.parquet``) and its per-trial rows (``attribution``: the
    pipeline's, computed here when not given)."""
    attribution = attribute_session(session) if attribution is None else attribution
    recorded = any(r.recorded_success is not None for r in session.trials)
    trials = [
        trial_row(r, session.action_names, form_pair(attribution, r.trial), recorded=recorded) for r in session.trials
    ]
    n = len(trials)
    successes = sum(row["success"] for row in trials)
    known = all(r.lapse_kind != NO_GROUND_TRUTH for r in session.trials)
    accuracy: dict[str, float | None] = {"hindsight": None, "causal": None}
    if known:
        lapse = {r.trial: bool(r.lapse) for r in session.trials}
        for form in accuracy:
            score = score_attributions(attribution.of(form).values(), lapse, form=form)
            accuracy[form] = _cell(score.balanced_accuracy)
    run = {
        "n_trials": n,
        "successes": successes,
        "success_rate": successes / n,
        "failures": n - successes,
        "lapses": sum(row["lapse"] for row in trials) if known else None,
        "lapse_failures": sum(row["lapse"] and not row["success"] for row in trials) if known else None,
        "attribution_accuracy": accuracy["hindsight"],
        "attribution_accuracy_causal": accuracy["causal"],
        "final_kernel_size": _cell(session.decoder.kernel_size_),
        "final_n_centers": _count(session.decoder.n_centers),
    }
    return run, trials


def one_line(error: BaseException) -> str:
    """``ValueError: the message`` on one line."""
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def read_options(task: RunTask) -> ReadOptions:
    """How a RECORDING run reads its file: the grid's ``window_secs`` when it sets one, else as ``rlbmi replay``
    does (the file's own window, else 2 s)."""
    window = task.run_settings().get("window_secs")
    return ReadOptions(nwb=NWBOptions(window_secs=None if window is None else float(window)))


class StudyWorker:
    """What a worker process keeps between runs; ``run`` does one run, never raising for the run's own errors."""

    def __init__(self) -> None:
        self._recordings: dict[tuple[str, ReadOptions], RecordedSession] = {}
        self._cache = SessionCache()  # arms, environments and decoders built once per worker process

    def recording(self, path: str, options: ReadOptions) -> RecordedSession:
        """A recorded session, read once per process and options."""
        key = (path, options)
        if key not in self._recordings:
            self._recordings[key] = load_recording(path, options)
        return self._recordings[key]

    def source(self, task: RunTask) -> Source:
        """The run's source, as ``rlbmi run`` / ``rlbmi replay`` build theirs."""
        if task.source_kind == RECORDING:
            recording = self.recording(task.key.source, read_options(task))
            return ReplaySource(recording, seed=task.key.seed, decoder=task.decoder_settings())
        # The session (and its decoder, the cache's) is read by ``session_rows`` before the next run resets it.
        return ScenarioSource(task.scenario(), task.key.seed, cache=self._cache)

    def run(self, task: RunTask) -> RunResult:
        start = time.perf_counter()
        try:
            result = drive(self.source(task).steps())
            run, trials = session_rows(result.session, result.attribution)
        except Exception as error:  # a run's own failure is its row; the study goes on
            return RunResult(task.key, failed_run(one_line(error), wall_secs=time.perf_counter() - start))
        run.update(status=OK, error=None, wall_secs=time.perf_counter() - start)
        return RunResult(task.key, run, trials)


def failed_run(error: str, *, wall_secs: float | None = None) -> dict[str, Any]:
    """The row of a run that did not finish."""
    return {"status": FAILED, "error": error, "wall_secs": wall_secs}


_PROCESS_WORKER: StudyWorker | None = None


def process_worker() -> StudyWorker:
    """This process's ``StudyWorker`` (made on the first batch, kept for the process's life)."""
    global _PROCESS_WORKER
    if _PROCESS_WORKER is None:
        _limit_threads()
        _PROCESS_WORKER = StudyWorker()
    return _PROCESS_WORKER


def _limit_threads() -> None:
    # One run per CPU a worker was given: intra-op threads would only contend with the other workers.
    torch.set_num_threads(1)


def run_batch(tasks: Sequence[RunTask], *, plugins: Mapping[str, Any] | None = None) -> list[RunResult]:
    """Run ``tasks`` in order in this process (a Ray task's body); ``plugins``: the decoders the study's process
    registered beyond the built-in ones (``app.study.execute.plugins_for_workers``), registered here first."""
    install_plugins(plugins)
    worker = process_worker()
    return [worker.run(task) for task in tasks]
