"""``rlbmi report``: a session run through the pipeline (or a metrics table read back), drawn as the paper's
Figures 2 and 3 (``app.viz.report``) and summarized in a table of who failed.

Sources: a scenario and seed (the session is re-run, deterministically, to get the states and the decoder as it
was after trial t), a recorded session replayed through the decoder, or a metrics table written by ``rlbmi run
--metrics``, which holds no states and no decoder: from it only Figure 2 and the table are made.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.analysis.projection import PREIMAGES, PROJECTIONS
from app.analysis.separability import session_performance
from app.experiment.scenarios import Scenario
from app.runs.observers import FrameObserver
from app.runs.pipeline import drive
from app.runs.sources import ReplaySource, ScenarioSource, Source
from app.viz.report import (
    FIGURE3_NEEDS_SESSION,
    figure2,
    figure3,
    read_metrics,
    save_figure,
    series_from_session,
    summary_table,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from app.recordings import RecordedSession

__all__ = ["Report", "write_report"]


@dataclass(frozen=True, eq=False)
class Report:
    """What ``write_report`` made."""

    summary: str
    """The summary table, as printed."""
    paths: tuple[Path, ...]
    """The PNG files written."""
    figures: dict[str, Figure] = field(repr=False)
    """"figure2" and, from a session, "figure3"."""
    messages: tuple[str, ...] = ()
    """Notes for the user (e.g. why Figure 3 was not drawn)."""


def _check_request(
    out: Path, *, sources: int, projection: str, preimage: str, grid_size: Any, seed: Any, session: bool
) -> None:
    """Bad input (no source or two, a bad projection, grid or seed, an unwritable folder): a ValueError first."""
    if sources != 1:
        raise ValueError("give one source: a scenario (with a seed), a recording to replay, or a metrics table")
    if projection not in PROJECTIONS:
        raise ValueError(f"projection must be one of {PROJECTIONS}, got {projection!r}")
    if preimage not in PREIMAGES:
        raise ValueError(f"preimage must be one of {PREIMAGES}, got {preimage!r}")
    if not isinstance(grid_size, int) or grid_size < 8:
        raise ValueError(f"grid_size must be an integer >= 8, got {grid_size!r}")
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {out} is a file")
    existing = next(p for p in (out, *out.resolve().parents) if p.exists())
    if not os.access(existing, os.W_OK):
        raise ValueError(f"output folder {out} cannot be written ({existing} is not writable)")
    if session and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")


def _session_figures(
    source: Source, *, trial: int | None, projection: str, preimage: str, grid_size: int, block_trials: int
) -> tuple[Any, str, dict[str, Figure], int]:
    """Run ``source``; Figure 3 of ``trial`` (default the last) with the decoder as it was right after it."""
    n_trials = source.n_trials
    trial = n_trials if trial is None else trial
    if isinstance(trial, bool) or not isinstance(trial, int) or not 3 <= trial <= n_trials:
        raise ValueError(
            f"trial must be a trial number in [3, {n_trials}] (Figure 3 projects at least 3 states), got {trial!r}"
        )
    frames = FrameObserver(
        projection, grid_size, preimage=preimage, keep=True, due=lambda s: s.record.trial == trial, last_trial=trial
    )
    result = drive(source.steps(), [frames])
    session, attribution = result.session, result.attribution
    series = series_from_session(session, attribution)
    summary = summary_table(
        series,
        performance=session_performance(session, attribution=attribution),
        attribution=attribution,
        block_trials=block_trials,
    )
    figure = figure3(
        frames.frames[trial],
        action_names=session.action_names,
        target_labels=session.target_labels,
        attribution=attribution.hindsight,
        first_trial=int(series.trial[0]),
    )
    return series, summary, {"figure3": figure}, trial


def write_report(
    *,
    out_dir: str | Path,
    scenario: Scenario | None = None,
    seed: int = 0,
    metrics: str | Path | None = None,
    replay: RecordedSession | None = None,
    trial: int | None = None,
    projection: str = "pca",
    preimage: str = "conditional",
    grid_size: int = 128,
    block_trials: int = 10,
) -> Report:
    """Write Figure 2 (and from a session Figure 3 at ``trial``, default the last) as PNGs into ``out_dir``.

    Give one source: ``scenario`` (re-run with ``seed``), ``replay`` (a recorded session replayed through the
    decoder, its exploration seeded with ``seed``; ``scenario`` may then carry its decoder settings) or
    ``metrics`` (a table of ``rlbmi run --metrics``). Bad input (no source or two, a trial out of range, a bad
    table) is a ValueError before anything is written; ``out_dir`` is created when missing.
    """
    out = Path(out_dir)
    sources = (scenario is not None and replay is None) + (metrics is not None) + (replay is not None)
    _check_request(
        out,
        sources=sources,
        projection=projection,
        preimage=preimage,
        grid_size=grid_size,
        seed=seed,
        session=metrics is None,
    )
    figures: dict[str, Figure] = {}
    messages: list[str] = []
    if metrics is not None:
        if trial is not None:
            raise ValueError("a trial for Figure 3 needs a scenario and seed: " + FIGURE3_NEEDS_SESSION)
        series = read_metrics(metrics)
        stem = Path(metrics).stem
        summary = summary_table(series, block_trials=block_trials)
        messages.append(FIGURE3_NEEDS_SESSION)
    else:
        if replay is not None:
            settings = {} if scenario is None else dict(scenario.decoder)
            source: Source = ReplaySource(replay, seed=seed, decoder=settings)
            stem = f"replay-{replay.source.stem}-seed{seed}"
        else:
            source = ScenarioSource(scenario, seed)
            stem = f"{scenario.name}-seed{seed}"
        series, summary, figures, trial = _session_figures(
            source,
            trial=trial,
            projection=projection,
            preimage=preimage,
            grid_size=grid_size,
            block_trials=block_trials,
        )
    figures["figure2"] = figure2(series)
    out.mkdir(parents=True, exist_ok=True)
    paths = [save_figure(figures["figure2"], out / f"{stem}-fig2.png")]
    if "figure3" in figures:
        paths.append(save_figure(figures["figure3"], out / f"{stem}-fig3-trial{trial}.png"))
    return Report(summary=summary, paths=tuple(paths), figures=figures, messages=tuple(messages))
