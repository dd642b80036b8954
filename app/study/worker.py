"""The runs of a study, as a worker process does them (no Ray here: ``app.study.execute`` sends batches).

A run is what ``rlbmi run --scenario S --seed N --headless --metrics`` (or ``rlbmi replay FILE``) does, with the
condition's settings as its flags: the same session (``run_session`` / ``replay_session``), the same attribution
(``attribute_session``: hindsight and causal), the same per-trial table (``metrics_columns``), typed. A run that
raises is a row with status ``failed`` and its one-line error; the batch goes on.

One ``StudyWorker`` lives per worker process, across every batch the process is given (``process_worker``):
it keeps what can be reused between runs (loaded recordings; and, once ``app.experiment.loop`` has it, the
session cache that builds the PyBullet environment once per process).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from app.analysis.attribution import attribute_session, score_attributions
from app.experiment.loop import SessionCache, run_session
from app.experiment.records import NO_GROUND_TRUTH, Session, TrialRecord
from app.experiment.replay import replay_session
from app.recordings import NWBOptions, ReadOptions, RecordedSession, load_recording
from app.study.spec import RECORDING, RunKey, RunTask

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


def trial_row(record: TrialRecord, action_names: Sequence[str], cells: tuple[str, str]) -> dict[str, Any]:
    """The metrics table's row of a trial (``app.experiment.metrics.metrics_row``), typed: numbers as numbers,
    0/1 as booleans, empty cells as None."""
    known = record.lapse_kind != NO_GROUND_TRUTH
    row: dict[str, Any] = {
        "trial": int(record.trial),
        "target": action_names[record.target],
        "action": action_names[record.action],
        "reward": float(record.reward),
        "success": bool(record.success),
        "td_error": _cell(record.td_error),
    }
    for name, q in zip(action_names, record.q, strict=True):
        row[f"q_{name}"] = _cell(float(q))
    row.update(
        kernel_size=_cell(record.kernel_size),
        n_centers=_count(record.n_centers),
        lapse=bool(record.lapse) if known else None,
        lapse_kind=record.lapse_kind or None,
        steps=int(record.steps),
        attribution=cells[0] or None,
        attribution_causal=cells[1] or None,
    )
    recorded = getattr(record, "recorded_success", None)
    if recorded is not None:
        row["recorded_success"] = bool(recorded)
    return row


def session_rows(session: Session) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A finished session's measures (its row of ``runs.parquet``) and its per-trial rows."""
    attribution = attribute_session(session)
    trials = [trial_row(r, session.action_names, attribution.cells(r.trial)) for r in session.trials]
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

    def session(self, task: RunTask) -> Session:
        if task.source_kind == RECORDING:
            recording = self.recording(task.key.source, read_options(task))
            return replay_session(recording, seed=task.key.seed, decoder_settings=task.decoder_settings())
        # The session (and its decoder, the cache's) is read by ``session_rows`` before the next run resets it.
        return run_session(task.scenario(), seed=task.key.seed, cache=self._cache)

    def run(self, task: RunTask) -> RunResult:
        start = time.perf_counter()
        try:
            run, trials = session_rows(self.session(task))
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


def run_batch(tasks: Sequence[RunTask]) -> list[RunResult]:
    """Run ``tasks`` in order in this process (a Ray task's body)."""
    worker = process_worker()
    return [worker.run(task) for task in tasks]
