"""Decoders side by side (``rlbmi compare``): one Rerun recording on one ``trial`` timeline, and PNG figures.

Entity paths of the recording:

- ``decoders/<decoder>/...``: the decoder's Fig. 3 planes, every layer of the session recording's table
  (``app.viz.layers.PLANE_LAYERS``: ``q/<action>/image``, ``policy``, ``states/...``, ``failures/...``,
  ``attribution/...`` (its hindsight verdicts), ``axes/...``, ``colorbar/...``, ``current``) under the decoder's
  root, laid out by the same ``app.viz.blueprint.plane_views``; ``decoders/<decoder>/agreement`` (the plane's
  agreement with the decoder's own greedy actions). On a replay every decoder's frame is on the same projection of
  the same states; on a simulated scenario on the projection of its own states (module ``app.experiment.compare``);
- ``series/success/<decoder>`` (+1 / -1), ``series/running_success/<decoder>`` (the criterion's running rate,
  ``app.experiment.compare.CRITERION``, from its window's last trial on), ``series/td_error/<decoder>`` (none for the
  supervised reference), ``series/q/<action>/<decoder>``: Fig. 2, overlaid per decoder; one legend, on the running
  success view (every series view uses the same decoder colours);
- ``summary``: the table (success, failures attributed to the user / the decoder, trials to criterion), static: the
  whole session's table at every trial; ``description``: how the decoders were put on the same trials, the
  criterion and how to read the views.

Decoder and action names are escaped as entity path parts (``app.viz.paths.part``). The supervised reference is
labelled "(not RL)" in every view, series name and table row.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from app.analysis.projection import AnalysisFrame
from app.experiment.compare import CRITERION, Comparison, DecoderRun, SummaryRow
from app.experiment.outputs import atomic_text
from app.experiment.verdicts import UNDETERMINED_RULE, verdict_words
from app.viz import styles
from app.viz.blueprint import plane_views
from app.viz.layers import LegendContext, Plane, PlaneMarks, Verdicts, log_colorbar, log_plane, plane_agreement, q_range
from app.viz.paths import TRIAL, part
from app.viz.recorder import Stream
from app.viz.report import figure3, save_figure

__all__ = ["build_compare_blueprint", "log_comparison", "record_comparison", "write_figures"]


def _color(name: str) -> tuple[int, int, int]:
    return styles.DECODER_COLORS.get(name, styles.DECODER_COLORS["other"])


def build_compare_blueprint(comparison: Comparison) -> rrb.Blueprint:
    """Each decoder's Q views and policy (two decoders a row beyond two, so that each view is about square: four
    decoders one above the other made 12 views of 1920 x 150 px, maps of 90 px whose axis names and ticks overlapped),
    the overlaid Fig. 2 series and the summary below."""
    ctx = _context(comparison)
    grid = int(next((f.policy.shape[1] for run in comparison.runs for f in run.frames.values() if f.ready), 128))
    columns = [
        plane_views(f"decoders/{part(run.name)}", ctx, grid_size=grid, title=f"{run.label}: ")
        for run in comparison.runs
    ]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Grid(*columns, grid_columns=2) if len(columns) > 2 else rrb.Vertical(*columns),
            rrb.Horizontal(
                _series_blueprint(comparison),
                rrb.Tabs(
                    rrb.TextDocumentView(name="Summary", origin="summary"),
                    rrb.TextDocumentView(name="About", origin="description"),
                ),
                column_shares=[3, 2],
            ),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TRIAL, expanded=False),
        rrb.BlueprintPanel(expanded=False),
        rrb.SelectionPanel(expanded=False),
        collapse_panels=False,
    )


def _series_blueprint(comparison: Comparison) -> rrb.Horizontal:
    """Fig. 2 overlaid: running success (y in [0, 1], the criterion's level drawn), success, TD error, Q per action.

    One legend: the other views use the same decoder colours, and four legends of four entries covered about 40% of
    the small series views. It sits on the running success view (in the corner rising curves leave free), or on the
    success view when the sessions are shorter than the criterion's window (no running success to draw)."""
    hidden = rrb.PlotLegend(visible=False)
    shown = rrb.PlotLegend(corner=rrb.Corner2D.LeftTop, visible=True)
    short = max(len(run.session.trials) for run in comparison.runs) < CRITERION.window
    views = [
        rrb.TimeSeriesView(
            name=f"Running success (last {CRITERION.window} trials; grey: criterion {CRITERION.level:g})",
            origin="series/running_success",
            axis_y=rrb.ScalarAxis(range=(0.0, 1.05), zoom_lock=True),
            plot_legend=hidden if short else shown,
        ),
        rrb.TimeSeriesView(
            name="Success (+1 / -1)",
            origin="series/success",
            axis_y=rrb.ScalarAxis(range=(-1.2, 1.6), zoom_lock=True),  # room above +1 for the legend
            plot_legend=shown if short else hidden,
        ),
        rrb.TimeSeriesView(name="TD error", origin="series/td_error", plot_legend=hidden),
        *(
            rrb.TimeSeriesView(name=f"Q {action}", origin=f"series/q/{part(action)}", plot_legend=hidden)
            for action in comparison.action_names
        ),
    ]
    # The running success view (the criterion's) as large as the other four together: its legend takes about a
    # tenth of it, where a 3-column grid of equal views left it under half the height the legend needs.
    return rrb.Horizontal(views[0], rrb.Grid(*views[1:], grid_columns=2), column_shares=[2, 3])


def _reach(row: SummaryRow) -> str:
    return "not reached" if row.trials_to_criterion is None else str(row.trials_to_criterion)


def summary_markdown(comparison: Comparison) -> str:
    """The summary table: one row per decoder, its columns short enough to read in a narrow view."""
    rows = [
        f"| {row.label} | {'yes' if row.reinforcement else '**no**'} | {row.successes}/{row.n_trials} "
        f"({row.success_rate:.0%}) | {row.user_failures} | {row.decoder_failures} | "
        f"{row.undetermined_failures} | {_reach(row)} |"
        for row in comparison.rows()
    ]
    return "\n".join(
        [
            f"# {comparison.source}, seed {comparison.seed}",
            "",
            "| decoder | RL | success | user failed | decoder failed | undetermined | to criterion |",
            "|---|---|---|---|---|---|---|",
            *rows,
            "",
            f"To criterion: the first trial where {CRITERION.describe()}. RL **no**: told the true targets.",
        ]
    )


def description_markdown(comparison: Comparison) -> str:
    """How the decoders were put on the same trials and how to read the views (the About tab)."""
    return "\n".join(
        [
            f"# Decoders compared on `{comparison.source}`, seed {comparison.seed}",
            "",
            f"How: {comparison.handling()}.",
            "",
            f"Running success: {CRITERION.describe()}, drawn from trial {CRITERION.window} on (a whole window); "
            "its first crossing is the summary's trials to criterion.",
            "",
            f"Failures are attributed in hindsight (app.analysis.attribution); {UNDETERMINED_RULE}. One pass over the "
            "trials.",
        ]
    )


def log_comparison(rec: rr.RecordingStream, comparison: Comparison) -> None:
    """Log every decoder's frames and series, trial by trial, and the summary, to ``rec``."""
    markdown = rr.MediaType.MARKDOWN
    rec.log("description", rr.TextDocument(description_markdown(comparison), media_type=markdown), static=True)
    rec.log("summary", rr.TextDocument(summary_markdown(comparison), media_type=markdown), static=True)
    colors = styles.target_colors(comparison.action_names)
    infos = [rr.AnnotationInfo(id=k + 1, label=name, color=colors[k]) for k, name in enumerate(comparison.action_names)]
    for run in comparison.runs:
        rec.log(f"decoders/{part(run.name)}", rr.AnnotationContext(infos), static=True)
        color = _color(run.name)
        for series in ("success", "running_success", *(("td_error",) if run.reinforcement else ())):
            rec.log(f"series/{series}/{part(run.name)}", rr.SeriesLines(colors=[color], names=[run.label]), static=True)
        for action in comparison.action_names:
            rec.log(
                f"series/q/{part(action)}/{part(run.name)}",
                rr.SeriesLines(colors=[color], names=[run.label]),
                static=True,
            )
    rec.log(
        "series/running_success/criterion",
        rr.SeriesLines(colors=[styles.MEAN_COLOR], names=["criterion"], widths=[1.0]),
        static=True,
    )
    ctx = _context(comparison)
    drawn: set[str] = set()
    n_trials = max(len(run.session.trials) for run in comparison.runs)
    rates = {run.name: run.running_success() for run in comparison.runs}
    for t in range(1, n_trials + 1):
        rec.set_time(TRIAL, sequence=t)
        rec.log("series/running_success/criterion", rr.Scalars(CRITERION.level))
        for run in comparison.runs:
            if t > len(run.session.trials):
                continue
            _log_series(rec, run, t, comparison.action_names, rate=float(rates[run.name][t - 1]))
            frame = run.frames.get(t)
            if frame is not None and frame.ready:
                if run.name not in drawn:  # the colour bar's gradient, once: it carries forward
                    log_colorbar(rec, f"decoders/{part(run.name)}", Plane.of(frame))
                    drawn.add(run.name)
                _log_frame(rec, run, frame, ctx)


def _log_series(rec: rr.RecordingStream, run: DecoderRun, t: int, action_names: Sequence[str], *, rate: float) -> None:
    record = run.session.trials[t - 1]
    rec.log(f"series/success/{part(run.name)}", rr.Scalars(1.0 if record.success else -1.0))
    if np.isfinite(rate):  # the criterion's running rate: from the window's last trial on
        rec.log(f"series/running_success/{part(run.name)}", rr.Scalars(rate))
    if np.isfinite(record.td_error):  # the supervised reference has no TD error
        rec.log(f"series/td_error/{part(run.name)}", rr.Scalars(float(record.td_error)))
    for k, action in enumerate(action_names):
        rec.log(f"series/q/{part(action)}/{part(run.name)}", rr.Scalars(float(record.q[k])))


def _verdicts(run: DecoderRun, n_states: int) -> Verdicts:
    """The hindsight verdict of each drawn state's trial (states are in trial order, trial 1 first)."""
    return Verdicts(np.array(verdict_words(run.attribution.hindsight, range(1, n_states + 1)), dtype=str))


def _context(comparison: Comparison) -> LegendContext:
    names = tuple(comparison.action_names)
    frames = (frame for run in comparison.runs for frame in run.frames.values() if frame.ready)
    projection = next((frame.projection for frame in frames), "pca")
    return LegendContext(tuple(comparison.target_labels), names, styles.target_colors(names), projection)


def _log_frame(rec: rr.RecordingStream, run: DecoderRun, frame: AnalysisFrame, ctx: LegendContext) -> None:
    """One decoder's Fig. 3 planes at a trial: every row of the layer table, under ``decoders/<decoder>``."""
    root = f"decoders/{part(run.name)}"
    plane = Plane.of(frame)
    lo, hi = q_range(frame.q_images)
    pixels = plane.to_pixels(frame.projected_states)
    verdicts = _verdicts(run, len(pixels))
    marks = PlaneMarks(frame, plane, pixels, ctx.colors, lo, hi, trial=frame.trial, verdicts=verdicts)
    log_plane(rec, root, marks, ctx)
    agreement = plane_agreement(frame)
    if agreement is not None:
        rec.log(f"{root}/agreement", rr.Scalars(agreement))


def record_comparison(comparison: Comparison, stream: Stream) -> str | None:
    """Log ``comparison`` to a planned stream (``app.runs.plan``: its sinks and layout); returns why the recording
    failed (one line) or None. The caller commits the saved file."""
    if not stream.enabled:
        return None
    rec = stream.open()
    try:
        log_comparison(rec, comparison)
    except Exception as error:  # said in one line; the summary table and figures are still written
        return str(error)
    finally:
        rec.flush()
        rec.disconnect()  # closes the file sink: writes the .rrd footer
    return None


# ------------------------------------------------------------------ PNG
def figure2_overlay(comparison: Comparison) -> Figure:
    """Fig. 2 overlaid per decoder: running success (the criterion's rate, each decoder's crossing marked), success
    index, TD error."""
    fig = Figure(figsize=(9.0, 7.5), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax_rate, ax_success, ax_td = fig.subplots(3, 1, sharex=True)
    for offset, run in enumerate(comparison.runs):
        records = run.session.trials
        trials = np.array([r.trial for r in records])
        success = np.array([r.success for r in records], dtype=np.float64)
        color = styles.hex_color(_color(run.name))
        reached = run.summary().trials_to_criterion
        label = f"{run.label}: {'not reached' if reached is None else f'trial {reached}'}"
        ax_rate.plot(trials, run.running_success(), color=color, label=label)
        if reached is not None:
            ax_rate.axvline(reached, color=color, linewidth=0.8, linestyle="--")
        jitter = 0.06 * (offset - (len(comparison.runs) - 1) / 2)
        ax_success.plot(trials, 2 * success - 1 + jitter, "o", markersize=3, color=color, label=run.label)
        td = np.array([r.td_error for r in records])
        if np.isfinite(td).any():
            ax_td.plot(trials, td, color=color, label=run.label)
    ax_rate.axhline(CRITERION.level, color="black", linewidth=0.6, linestyle=":")
    ax_rate.set_ylim(0.0, 1.02)
    ax_rate.set_ylabel(f"running success\n(last {CRITERION.window})")
    ax_rate.set_title(f"criterion: {CRITERION.describe()}; dashed: the trial each decoder meets it", fontsize=9)
    ax_success.set_ylabel("success index")
    ax_success.set_yticks([-1, 1])
    ax_td.set_ylabel("TD error")
    ax_td.set_xlabel("trial")
    # Beside the axes, not over them: the curves fill every corner of a long session.
    ax_rate.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), title="to criterion", title_fontsize=8)
    fig.suptitle(f"Decoders on {comparison.source}, seed {comparison.seed}: Fig. 2 overlaid", fontsize=10)
    return fig


def write_figures(comparison: Comparison, out_dir: Path) -> list[Path]:
    """Fig. 2 overlaid, Fig. 3 of every decoder at its last frame, and the summary as CSV, each file whole or not at
    all (``app.experiment.outputs``); the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"compare-{comparison.source.replace('.', '_')}-seed{comparison.seed}"
    paths = [save_figure(figure2_overlay(comparison), out_dir / f"{stem}-fig2.png")]
    for run in comparison.runs:
        ready = [t for t, frame in sorted(run.frames.items()) if frame.ready]
        if not ready:
            continue
        frame = run.frames[ready[-1]]
        where = "same states for all" if comparison.replay else "its own closed loop's states"
        title = f"{run.label} at trial {frame.trial} ({where})"
        fig = figure3(
            frame,
            action_names=comparison.action_names,
            target_labels=comparison.target_labels,
            attribution=run.attribution.hindsight,
            title=title,
        )
        paths.append(save_figure(fig, out_dir / f"{stem}-fig3-{run.name}.png"))
    table = out_dir / f"{stem}-summary.csv"
    with atomic_text(table, what="the comparison's summary") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(
            [
                "decoder",
                "label",
                "reinforcement",
                "trials",
                "successes",
                "user_failures",
                "decoder_failures",
                "undetermined_failures",
                "trials_to_criterion",
            ]
        )
        for row in comparison.rows():
            writer.writerow(
                [
                    row.decoder,
                    row.label,
                    int(row.reinforcement),
                    row.n_trials,
                    row.successes,
                    row.user_failures,
                    row.decoder_failures,
                    row.undetermined_failures,
                    "" if row.trials_to_criterion is None else row.trials_to_criterion,
                ]
            )
    paths.append(table)
    return paths
