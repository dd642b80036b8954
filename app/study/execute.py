"""A study's runs on Ray: batches of runs as tasks, results written by the driver as each batch finishes.

Without an address, a local Ray is started for the study (its node at 127.0.0.1, no dashboard, workers' output
not forwarded to the driver) and stopped after it; with one, the study joins that cluster (``ray start --head``)
and leaves it running. At most ``workers`` batches are in flight at a time, each a task of one CPU; a task whose
worker process dies is retried by Ray (``MAX_RETRIES``), and one that still cannot finish has its runs recorded
as failed. Ctrl-C (SIGINT) or SIGTERM cancels the batches in flight and keeps every finished one.

This is the only module that imports Ray (``rlbmi run`` never loads it).
"""

from __future__ import annotations

import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import FrameType
from typing import Any

import ray

from app.study.progress import Progress
from app.study.results import StudyDir
from app.study.spec import RunTask, StudySpec
from app.study.watchdog import RayWatchdog
from app.study.worker import FAILED, RunResult, failed_run, one_line, run_batch
from decoder.names import plugin_decoders

MAX_RETRIES = 3
"""Times Ray re-runs a batch whose worker process died."""
MAX_BATCH_RUNS = 25
"""Most runs in one task (a batch lost to Ctrl-C or a dead worker costs at most this many runs)."""
BATCHES_PER_WORKER = 4
"""Batches per worker the runs are cut into, at least (so the last batches balance the workers)."""


@ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)
def _batch_task(tasks: Sequence[RunTask], plugins: Mapping[str, Any] | None = None) -> list[RunResult]:
    return run_batch(tasks, plugins=plugins)


def plugins_for_workers() -> dict[str, Any]:
    """The decoders registered in this process beyond the built-in ones (``decoder.names.plugin_decoders``), for
    the workers to register before their runs (they know only the built-in ones). A class defined in a script or a
    test module goes by value: the workers could not import its module."""
    plugins = plugin_decoders()
    for cls, _ in plugins.values():
        module = None if isinstance(cls, str) else sys.modules.get(cls.__module__)
        if module is not None and module.__name__ != "__main__":  # __main__'s classes go by value anyway
            ray.cloudpickle.register_pickle_by_value(module)
    return plugins


def batch_size_for(n_runs: int, workers: int) -> int:
    """Runs per task: enough to make Ray's per-task cost (about 1 ms) small, few enough to spread the work."""
    return max(1, min(MAX_BATCH_RUNS, math.ceil(n_runs / (workers * BATCHES_PER_WORKER))))


@dataclass(frozen=True)
class StudyOutcome:
    """What ``run_study`` did."""

    total: int
    """Runs in the study."""
    skipped: int
    """Runs already done in the folder (a resume)."""
    finished: int
    """Runs done by this call."""
    failed: int
    """Runs of this call that failed."""
    stop_signal: int | None = None
    """The signal that stopped the study early, if one did."""
    wall_secs: float = 0.0
    """Time from the start of this call to its end, Ray's start included."""
    ray_start_secs: float = 0.0


WAIT_SECS = 0.25
"""How often the driver looks for a stop request while it waits for batches."""


class _Signals:
    """SIGINT / SIGTERM ask the study to stop: the driver looks between waits (raising inside Ray's C++ wait
    is not safe), cancels the batches in flight and keeps the finished ones. Later signals are ignored."""

    def __init__(self) -> None:
        self._previous: dict[int, object] = {}
        self.signum: int | None = None
        self.in_flight: dict[ray.ObjectRef, list[RunTask]] = {}
        """The batches sent and not yet written."""

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is None:
            self.signum = signum

    def __enter__(self) -> _Signals:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def start_ray(*, address: str | None, workers: int | None) -> int:
    """Start a local Ray (or join ``address``); returns the CPUs the study may use."""
    logging.getLogger("ray").setLevel(logging.WARNING)
    common = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address is None:
        ray.init(num_cpus=workers or os.cpu_count() or 1, _node_ip_address="127.0.0.1", **common)
    else:
        ray.init(address=address, **common)
    return int(ray.cluster_resources().get("CPU", 1))


def run_study(
    spec: StudySpec,
    folder: StudyDir,
    *,
    address: str | None = None,
    workers: int | None = None,
    batch_size: int | None = None,
    progress: bool = True,
    on_batch: Callable[[list[RunResult]], None] | None = None,
) -> StudyOutcome:
    """Run every run of ``spec`` not yet done in ``folder``; write each batch as it finishes; merge at the end.

    Ray's start (or joining ``address``) runs under the command's start-up signal handlers: Ctrl-C or SIGTERM
    there unwinds at once (``KeyboardInterrupt``; Ray is left, the folder kept as it was). Once the batches are
    sent, a signal asks the study to stop (``_Signals``)."""
    start = time.perf_counter()
    folder.prepare(spec)
    done = folder.done()
    pending = [task for task in spec.tasks() if task.key not in done]
    skipped = spec.n_runs - len(pending)
    if not pending:
        folder.consolidate(spec)
        return StudyOutcome(spec.n_runs, skipped, 0, 0, wall_secs=time.perf_counter() - start)
    watchdog = RayWatchdog() if address is None else None  # a cluster's processes are not the study's to end
    try:
        ray_start = time.perf_counter()
        cpus = start_ray(address=address, workers=workers)
        ray_secs = time.perf_counter() - ray_start
        after_batch = _watching(watchdog, on_batch)
        after_batch(None)
        in_flight_limit = workers or cpus
        size = batch_size or batch_size_for(len(pending), in_flight_limit)
        batches = [pending[i : i + size] for i in range(0, len(pending), size)]
        bar = Progress(len(pending), enabled=progress)
        try:
            with _Signals() as stop:
                finished, failed = _send(spec, folder, batches, in_flight_limit, bar, stop, after_batch)
                if stop.signum is not None:
                    bar.write(f"{signal.Signals(stop.signum).name}: stopping; finished batches are kept")
                    if address is not None:  # a cluster's tasks would run on: cancel them
                        for ref in stop.in_flight:
                            ray.cancel(ref, force=True)
                    # A local Ray is stopped whole by ``_shutdown`` (its workers with it). Cancelling there raced the
                    # workers' own end on a terminal's Ctrl-C (the whole process group gets it) and crashed Ray's
                    # task manager now and then ("An unexpected system state has occurred"): exit 1, not 130.
        finally:
            bar.close()
    finally:
        _shutdown()
        if watchdog is not None:
            watchdog.close()
        folder.consolidate(spec)
    return StudyOutcome(
        spec.n_runs, skipped, finished, failed, stop.signum, time.perf_counter() - start, ray_start_secs=ray_secs
    )


def _watching(
    watchdog: RayWatchdog | None, on_batch: Callable[[list[RunResult]], None] | None
) -> Callable[[list[RunResult] | None], None]:
    """What runs after Ray's start (None) and after each batch: Ray's new processes to the watchdog, then
    ``on_batch``."""

    def after(results: list[RunResult] | None) -> None:
        if watchdog is not None:
            watchdog.watch()
        if results is not None and on_batch is not None:
            on_batch(results)

    return after


def _send(
    spec: StudySpec,
    folder: StudyDir,
    batches: list[list[RunTask]],
    in_flight_limit: int,
    bar: Progress,
    stop: _Signals,
    after_batch: Callable[[list[RunResult] | None], None],
) -> tuple[int, int]:
    """Keep ``in_flight_limit`` batches on Ray and write each as it finishes, until all are or a stop is asked;
    returns (runs finished, runs failed). The batches still in flight are left in ``stop.in_flight``."""
    finished = failed = 0
    queue = iter(batches)
    in_flight = stop.in_flight
    plugins = ray.put(plugins_for_workers())
    while stop.signum is None:
        while len(in_flight) < in_flight_limit and (batch := next(queue, None)) is not None:
            in_flight[_batch_task.remote(batch, plugins)] = batch
        if not in_flight:
            break
        ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=WAIT_SECS)
        if not ready or stop.signum is not None:
            continue  # a batch ending after a stop request may have been cut by the same Ctrl-C
        results = _results(ready[0], in_flight.pop(ready[0]))
        folder.write_batch(spec, results)
        after_batch(results)
        finished += len(results)
        failed += sum(r.run["status"] == FAILED for r in results)
        bar.update(len(results), failed=failed)
    return finished, failed


def _results(ref: ray.ObjectRef, batch: list[RunTask]) -> list[RunResult]:
    """A batch's results; a batch that could not finish (its worker died past the retries) is failed runs."""
    try:
        return ray.get(ref)
    except (ray.exceptions.RayError, OSError) as error:
        message = f"the batch could not finish: {one_line(error)}"[:500]
        return [RunResult(task.key, failed_run(message)) for task in batch]


def _shutdown() -> None:
    """Leave Ray (a local one is stopped with its processes); a signal now does not cut this short."""
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if ray.is_initialized():
            ray.shutdown()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
