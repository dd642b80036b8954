"""A study's figures (PNG) and its Rerun recording of the learning curves.

- ``success.png``: success per condition, mean over seeds with its 95% bootstrap interval, a panel per source.
- ``learning_curves.png``: success per trial (share of seeds), mean and interval, a line per condition.
- ``heatmap.png``: mean success over the two grid keys, a panel per source (only where the grid has two keys).
- ``study.rrd``: the curves on the ``trial`` timeline, one entity per condition (``curves/<source>/<condition>``,
  three series named after the condition: its mean, and its interval's low and high as thin lines) and the
  summary table as a document (every column of ``rlbmi study show``).

Condition k of a source has ``app.viz.styles.line_color(k)`` in every figure and in the recording, so the
recording's legend reads like the PNGs'.

Every file is written under a temporary name and renamed (``app.experiment.outputs``), so a reader never sees
half a figure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from app.experiment.outputs import atomic_path
from app.study.spec import StudySpec, format_value
from app.study.summary import ConditionSummary, LearningCurve
from app.viz import styles

TRIAL_TIMELINE = "trial"
FIGURES_DIR = "figures"
RECORDING_FILE = "study.rrd"


def _source_name(source: str) -> str:
    return Path(source).name if "/" in source else source


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    with atomic_path(path, what="the study figure") as temp:
        fig.savefig(temp, format="png")
    return path


def _sources(summaries: Sequence[ConditionSummary | LearningCurve]) -> list[str]:
    return list(dict.fromkeys(s.source for s in summaries))


def condition_colors(spec: StudySpec) -> dict[str, tuple[int, int, int]]:
    """Condition label -> its colour: condition k of the spec gets ``line_color(k)`` (the PNGs and the recording)."""
    return {condition.label: styles.line_color(k) for k, condition in enumerate(spec.conditions)}


def _color_of(colors: dict[str, tuple[int, int, int]], condition: str) -> tuple[int, int, int]:
    return colors.get(condition, styles.line_color(len(colors)))


def success_figure(summaries: Sequence[ConditionSummary], colors: dict[str, tuple[int, int, int]]) -> Figure:
    sources = _sources(summaries)
    fig = Figure(figsize=(max(6.0, 0.6 * len(summaries) + 3), 3.2 * len(sources)), layout="constrained")
    for row, source in enumerate(sources):
        ax = fig.add_subplot(len(sources), 1, row + 1)
        mine = [s for s in summaries if s.source == source]
        x = np.arange(len(mine))
        mean = np.array([s.success_rate for s in mine])
        err = np.array(
            [[s.success_rate - s.success_low for s in mine], [s.success_high - s.success_rate for s in mine]]
        )
        for k, summary in enumerate(mine):  # each condition in its own colour, as in the curves and the recording
            color = styles.hex_color(_color_of(colors, summary.condition))
            ax.errorbar(x[k], mean[k], yerr=np.nan_to_num(err[:, k : k + 1]), fmt="o", capsize=4, color=color)
        ax.set_xticks(x, [s.condition for s in mine], rotation=30, ha="right", fontsize=8)
        ax.set_ylim(0, 1.02)
        ax.set_ylabel("success rate")
        runs = ", ".join(sorted({str(s.runs) for s in mine}))
        ax.set_title(f"{_source_name(source)}: mean over seeds ({runs} per condition)\n95% bootstrap interval")
        ax.grid(axis="y", alpha=0.3)
    return fig


def curves_figure(curves: Sequence[LearningCurve], colors: dict[str, tuple[int, int, int]]) -> Figure:
    sources = _sources(curves)
    fig = Figure(figsize=(9.0, 3.4 * len(sources)), layout="constrained")
    for row, source in enumerate(sources):
        ax = fig.add_subplot(len(sources), 1, row + 1)
        for curve in (c for c in curves if c.source == source):
            color = styles.hex_color(_color_of(colors, curve.condition))
            ax.plot(curve.trials, curve.mean, label=curve.condition, linewidth=1.5, color=color)
            ax.fill_between(curve.trials, curve.low, curve.high, color=color, alpha=0.15, linewidth=0)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("trial")
        ax.set_ylabel("success (share of seeds)")
        ax.set_title(f"{_source_name(source)}: learning curves\nmean and 95% bootstrap interval over seeds")
        ax.legend(fontsize=7, ncol=2, loc="lower right")
        ax.grid(alpha=0.3)
    return fig


def heatmap_figure(spec: StudySpec, summaries: Sequence[ConditionSummary]) -> Figure:
    (key_y, values_y), (key_x, values_x) = spec.grid
    sources = _sources(summaries)
    fig = Figure(figsize=(4.2 * len(sources) + 1, 3.6), layout="constrained")
    image = None
    for col, source in enumerate(sources):
        ax = fig.add_subplot(1, len(sources), col + 1)
        grid = np.full((len(values_y), len(values_x)), np.nan)
        for s in summaries:
            if s.source == source:
                grid[values_y.index(s.settings[key_y]), values_x.index(s.settings[key_x])] = s.success_rate
        image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis", origin="lower", aspect="auto")
        for (i, j), value in np.ndenumerate(grid):
            if not math.isnan(value):
                ax.text(j, i, f"{value:.0%}", ha="center", va="center", color="w" if value < 0.6 else "k", fontsize=9)
        ax.set_xticks(range(len(values_x)), [format_value(v) for v in values_x])
        ax.set_yticks(range(len(values_y)), [format_value(v) for v in values_y])
        ax.set_xlabel(key_x)
        ax.set_ylabel(key_y)
        ax.set_title(f"{_source_name(source)}: mean success")
    if image is not None:
        fig.colorbar(image, ax=fig.axes, label="success rate", shrink=0.9)
    return fig


def write_figures(
    spec: StudySpec, folder: Path, summaries: Sequence[ConditionSummary], curves: Sequence[LearningCurve]
) -> list[Path]:
    """The study's PNG figures in ``folder/figures``; returns their paths."""
    out = folder / FIGURES_DIR
    out.mkdir(exist_ok=True)
    paths = []
    colors = condition_colors(spec)
    if summaries:
        paths.append(_save(success_figure(summaries, colors), out / "success.png"))
    if curves:
        paths.append(_save(curves_figure(curves, colors), out / "learning_curves.png"))
    if len(spec.grid) == 2 and summaries:
        paths.append(_save(heatmap_figure(spec, summaries), out / "heatmap.png"))
    return paths


def curve_entity(source: str, condition: str) -> str:
    """The entity of one condition's curve: ``curves/<source>/<condition>``, each part escaped."""
    return f"curves/{rr.escape_entity_path_part(_source_name(source))}/{rr.escape_entity_path_part(condition)}"


def write_recording(
    path: Path,
    curves: Sequence[LearningCurve],
    *,
    summary_markdown: str,
    colors: dict[str, tuple[int, int, int]] | None = None,
) -> Path | None:
    """The learning curves on the ``trial`` timeline, one entity per condition, and the summary document
    (None, nothing written, where ``RERUN=off`` disables recording). ``colors``: ``condition_colors`` of the spec
    (the PNGs' colours); by default condition k of the curves gets ``styles.line_color(k)``."""
    sources = _sources(curves)
    colors = colors or {c: styles.line_color(k) for k, c in enumerate(dict.fromkeys(c.condition for c in curves))}
    curve_views = [
        rrb.TimeSeriesView(
            origin=f"curves/{rr.escape_entity_path_part(_source_name(s))}",
            name=f"{_source_name(s)}: success per trial, share of seeds (thick: mean; thin: 95% bootstrap interval)",
            axis_y=rrb.ScalarAxis(range=(0.0, 1.05), zoom_lock=True),
            plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightBottom, visible=True),
        )
        for s in sources
    ]
    blueprint = rrb.Blueprint(
        rrb.Vertical(
            rrb.Vertical(*curve_views),
            rrb.TextDocumentView(origin="summary", name="Summary"),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TRIAL_TIMELINE, expanded=False),
        rrb.BlueprintPanel(expanded=False),
        rrb.SelectionPanel(expanded=False),
        collapse_panels=False,
    )
    rec = rr.RecordingStream("rlbmi-study", recording_id=f"study-{path.parent.name}")
    if not rec.is_enabled():
        return None
    with atomic_path(path, what="the study recording") as temp:
        rec.save(str(temp), default_blueprint=blueprint)
        _log_curves(rec, curves, summary_markdown=summary_markdown, colors=colors)
        rec.flush()
        rec.disconnect()  # closes the file sink before the file is renamed
    return path


def _log_curves(
    rec: rr.RecordingStream,
    curves: Sequence[LearningCurve],
    *,
    summary_markdown: str,
    colors: dict[str, tuple[int, int, int]],
) -> None:
    """The summary document and each condition's curve (mean, low and high of the interval) on ``trial``.

    The three series carry the condition's name: the viewer's legend has one entry per condition (series of one
    name share it), in the condition's colour."""
    rec.log("summary", rr.TextDocument(summary_markdown, media_type=rr.MediaType.MARKDOWN), static=True)
    for curve in curves:
        entity = curve_entity(curve.source, curve.condition)
        color = _color_of(colors, curve.condition)
        rec.log(
            entity,
            rr.SeriesLines(colors=[color] * 3, names=[curve.condition] * 3, widths=[2.5, 0.8, 0.8]),
            static=True,
        )
        values = np.stack([curve.mean, curve.low, curve.high], axis=1)
        rec.send_columns(
            entity,
            indexes=[rr.TimeColumn(TRIAL_TIMELINE, sequence=curve.trials)],
            columns=rr.Scalars.columns(scalars=values),
        )


def summary_markdown(spec: StudySpec, summaries: Sequence[ConditionSummary]) -> str:
    """The summary table as markdown (the recording's document)."""
    lines = [
        f"# Study: {', '.join(_source_name(s) for s, _ in spec.sources())}, {len(spec.seeds)} seeds",
        "",
        "| source | condition | runs | failed | success | 95% interval | lapse failures | attribution accuracy | "
        "kernel size (end) | centres (end) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        interval = "" if math.isnan(s.success_low) else f"[{s.success_low:.1%}, {s.success_high:.1%}]"
        lines.append(
            f"| {_source_name(s.source)} | {s.condition} | {s.runs} | {s.failed} | {_number(s.success_rate, '{:.1%}')} "
            f"| {interval} | {_number(s.lapse_failures, '{:.2f}')} | {_number(s.attribution_accuracy, '{:.3f}')} "
            f"| {_number(s.final_kernel_size, '{:.3g}')} | {_number(s.final_n_centers, '{:.1f}')} |"
        )
    total, failed = sum(s.runs for s in summaries), sum(s.failed for s in summaries)
    lines += ["", f"{total} runs finished, {failed} failed, of {spec.n_runs} in the study. Colours: as in the PNGs."]
    return "\n".join(lines)


def _number(value: float, form: str) -> str:
    """A table cell: the value formatted, or "n/a" for NaN (no ground truth, no run)."""
    return "n/a" if math.isnan(value) else form.format(value)
