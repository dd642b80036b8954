"""The figures of ``rlbmi report``: the paper's Figures 2 and 3 as PNG files, and a summary table of who failed
(the command itself, which runs the session, is ``app.runs.report``).

Figure 2 of the paper ([Bae2013] in docs/references.md, Section IV) is three stacked panels sharing
the trial axis: "the success (+1) and failure (-1) index of each trial (top), the change of TD error (middle),
and the change of Q values (down)". Figure 3 is, for the decoder after trial t and the states seen up to t
projected on their first two principal components (Section III), "the estimated Q values (a, b ...) and
resulting policy (c ...)", with "the failed trials ... marked as red stars (missed A trials) and green dots
(missed B trials)". Here Figure 3 has one Q panel per action (contours filled, lines drawn) and the policy
partition, each with the states; it can be drawn for any trial t (the paper draws t = T) from the frame of
``app.analysis.ProjectionTracker``. Failed trials are also labelled with their hindsight attribution
(``app.analysis.attribution``): U = the user's, D = the decoder's.

Sources: a scenario and seed (the session is re-run, deterministically, to get the states and the decoder as
it was after trial t), a recorded session replayed through the decoder (``app.experiment.replay``: Figures 2
and 3 as for a simulated run, without ground-truth lapses), or a metrics table written by ``rlbmi run
--metrics``, which holds no states and no decoder: from it only Figure 2 and the table are made.

Colours and marker shapes come from ``app.viz.styles``, as in the recording.

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas (no pyplot, no global backend state).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from app.analysis.attribution import FORMS, SessionAttribution, TrialAttribution, attribute_session
from app.analysis.projection import TARGET_A, TARGET_B, AnalysisFrame
from app.analysis.separability import PerformanceSeries, separability
from app.experiment.outputs import atomic_path
from app.experiment.records import NO_GROUND_TRUTH
from app.experiment.scoring import score_attributions
from app.experiment.table import ACTION, COLUMN, CellError, actions_of
from app.experiment.verdicts import GLYPHS, UNDETERMINED_RULE, Verdict, verdict_of, verdict_words
from app.viz import styles

__all__ = [
    "FIGURE3_NEEDS_SESSION",
    "TrialSeries",
    "figure2",
    "figure3",
    "read_metrics",
    "save_figure",
    "series_from_session",
    "summary_table",
]

_VERDICT_COLORS = {word: styles.hex_color(styles.verdict_color(word)) for word in GLYPHS}
_FAILED = tuple(GLYPHS)  # the verdicts of a failure: user, decoder, undetermined
_OUTLINE = [patheffects.withStroke(linewidth=2.0, foreground="white")]  # labels stay legible on any Q colour
_DARK_OUTLINE = [patheffects.withStroke(linewidth=2.0, foreground="0.15")]


def _glyph_outline(word: str) -> list[Any]:
    """A glyph's stroke: white under a dark or middle colour, dark under a light one (the undetermined grey, light
    so that it reads on the viewer's dark theme, vanished on white with a white stroke)."""
    return _DARK_OUTLINE if min(styles.verdict_color(word)) >= 200 else _OUTLINE


_PROJECTION_NAMES = {"pca": "PCA", "kernel_pca": "kernel PCA", "lda": "LDA"}
FIGURE3_NEEDS_SESSION = (
    "Figure 3 not drawn: a metrics table holds no states and no decoder; "
    "re-run the session instead (rlbmi report --scenario NAME --seed N) to draw it."
)


def _colors(action_names: Sequence[str]) -> list[str]:
    """The target colours of ``app.viz.styles``, as matplotlib hex strings."""
    return [styles.hex_color(c) for c in styles.target_colors(action_names)]


# --------------------------------------------------------------------------- what Figure 2 draws
@dataclass(frozen=True, eq=False)
class TrialSeries:
    """Per trial, what Figure 2 and the summary table need (from a session or a metrics table)."""

    source: str
    """Where it came from ("lapses seed 0", or the table's path)."""
    action_names: tuple[str, ...]
    """Action names; target k is reached by action k."""
    trial: np.ndarray
    """(n,) trial numbers."""
    target: np.ndarray
    """(n,) assigned target index."""
    success: np.ndarray
    """(n,) bool."""
    td_error: np.ndarray
    """(n,) TD error of the trial (its last step)."""
    q: np.ndarray
    """(n, n_actions) Q values of the decoded state before the update."""
    lapse: np.ndarray | None = None
    """(n,) ground-truth lapse, when known."""
    attribution: tuple[str, ...] | None = None
    """Per trial hindsight verdict ("user", "decoder", "undetermined", "" on success: ``app.experiment.verdicts``),
    when known."""
    attribution_causal: tuple[str, ...] | None = None
    """Per trial causal verdict, when known."""

    @property
    def n_trials(self) -> int:
        return int(self.trial.size)


def series_from_session(session: Any, attribution: SessionAttribution | None = None) -> TrialSeries:
    """The Figure 2 series of an ``app.experiment.records.Session`` (and its attribution, computed when not given)."""
    if not session.trials:
        raise ValueError("the session has no trials")
    attribution = attribute_session(session) if attribution is None else attribution
    records = session.trials
    return TrialSeries(
        source=f"{session.scenario.name} seed {session.seed}",
        action_names=tuple(session.action_names),
        trial=np.array([r.trial for r in records], dtype=np.int64),
        target=np.array([r.target for r in records], dtype=np.int64),
        success=np.array([r.success for r in records], dtype=bool),
        td_error=np.array([r.td_error for r in records], dtype=np.float64),
        q=np.stack([np.asarray(r.q, dtype=np.float64) for r in records]),
        # NO_GROUND_TRUTH marks a replayed recording, whose lapses are unknown.
        lapse=None
        if any(r.lapse_kind == NO_GROUND_TRUTH for r in records)
        else np.array([r.lapse for r in records], dtype=bool),
        attribution=verdict_words(attribution.hindsight, (r.trial for r in records)),
        attribution_causal=verdict_words(attribution.causal, (r.trial for r in records)),
    )


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """The header and rows of a metrics table, its header checked (names, repeats, the columns Figure 2 needs)."""
    if not path.is_file():
        raise ValueError(f"metrics table {path} does not exist (or is not a file)")
    try:
        # utf-8-sig: a table saved by a spreadsheet starts with a byte order mark, which is not part of "trial".
        with open(path, newline="", encoding="utf-8-sig") as file:
            reader = csv.DictReader(file)
            columns = list(reader.fieldnames or [])
            rows = list(reader)
    except UnicodeDecodeError as error:
        raise ValueError(f"metrics table {path} is not UTF-8 text ({error.reason} at byte {error.start})") from None
    except csv.Error as error:
        raise ValueError(f"metrics table {path} is not a readable CSV table ({error})") from None
    repeated = sorted({c for c in columns if columns.count(c) > 1})
    if repeated:
        raise ValueError(f"metrics table {path} repeats column(s) {repeated}")
    if any(c.strip() == "" for c in columns):
        raise ValueError(f"metrics table {path} has a column without a name (header {columns})")
    missing = [c for c in ("trial", "target", "success", "td_error") if c not in columns]
    if not actions_of(columns):
        missing.append(COLUMN[f"q_{ACTION}"].name.replace(ACTION, "<action>"))
    if missing:
        raise ValueError(f"metrics table {path} lacks column(s) {missing}; is it from rlbmi run --metrics?")
    if not rows:
        raise ValueError(f"metrics table {path} has no trials")
    return columns, rows


def _cell(path: Path, number: int, name: str, text: str, *, column: str | None = None, named: bool = False) -> Any:
    """The value of the cell of column ``name`` (schema ``column``, default ``name``: ``Column.parse``); a bad cell
    is a ValueError naming it (``named``: as "row N: trial '1.5' ...", else "row N, column 'td_error': ...")."""
    try:
        return COLUMN[column or name].parse(text)
    except CellError as error:
        where = f"row {number}: {name}" if named else f"row {number}, column {name!r}:"
        raise ValueError(f"{path}: {where} {error}") from None


def _column(path: Path, rows: Sequence[Mapping[str, str]], column: str, message: str) -> list[Any]:
    """Every row's value of ``column``; a bad cell is a ValueError about the column (``message``)."""
    try:
        return [COLUMN[column].parse(row[column]) for row in rows]
    except CellError:
        raise ValueError(f"metrics table {path}: column {column!r} {message}") from None


def read_metrics(path: str | Path) -> TrialSeries:
    """Read a metrics table written by ``rlbmi run --metrics`` (its columns: ``app.experiment.table.COLUMNS``).

    Needs the columns trial, target, success, td_error and one q_<action> per action; lapse, attribution and
    attribution_causal are read when present. A leading UTF-8 byte order mark is skipped. A missing file, a
    missing, empty or repeated column, a bad cell, or trial numbers that are not positive, unique and increasing
    is a ValueError naming it.
    """
    path = Path(path)
    columns, rows = _read_csv(path)
    q_columns = actions_of(columns)
    names = tuple(q_columns.values())
    trial, target, success, td, q = [], [], [], [], []
    for number, row in enumerate(rows, start=2):
        if None in row or any(value is None for value in row.values()):
            raise ValueError(f"{path}: row {number} has {'more' if None in row else 'fewer'} cells than the header")
        value = _cell(path, number, "trial", row["trial"], named=True)
        if value < 1:
            raise ValueError(f"{path}: row {number}: trial {value} is not a trial number (they start at 1)")
        if trial and value <= trial[-1]:
            again = "repeats" if value in trial else "comes after a later"
            raise ValueError(f"{path}: row {number}: trial {value} {again} trial (trials must increase)")
        trial.append(value)
        if row["target"] not in names:
            raise ValueError(f"{path}: row {number}: target {row['target']!r} is none of the actions {names}")
        target.append(names.index(row["target"]))
        success.append(_cell(path, number, "success", row["success"], named=True))
        td.append(_cell(path, number, "td_error", row["td_error"]))
        q.append([_cell(path, number, c, row[c], column=f"q_{ACTION}") for c in q_columns])
    lapse = None
    if "lapse" in columns:
        cells = _column(path, rows, "lapse", "must hold 0, 1 or nothing (no ground truth)")
        # Empty cells: a recording with no ground truth (app.experiment.loop leaves them empty); then none is known.
        lapse = None if None in cells else np.array(cells, dtype=bool)

    def labels(column: str) -> tuple[str, ...] | None:
        if column not in columns:
            return None
        values = tuple(row[column] for row in rows)
        bad = sorted({v for v in values if v not in {w.value for w in Verdict}})
        if bad:
            raise ValueError(
                f"metrics table {path}: column {column!r} holds {bad}; expected user, decoder, undetermined or ''"
            )
        return values

    return TrialSeries(
        source=str(path),
        action_names=names,
        trial=np.array(trial, dtype=np.int64),
        target=np.array(target, dtype=np.int64),
        success=np.array(success, dtype=bool),
        td_error=np.array(td, dtype=np.float64),
        q=np.array(q, dtype=np.float64).reshape(len(rows), len(names)),
        lapse=lapse,
        attribution=labels("attribution"),
        attribution_causal=labels("attribution_causal"),
    )


# --------------------------------------------------------------------------- Figure 2
def _title_and_legend(ax: Any, title: str) -> None:
    """Title on the left and legend on the right, both above the panel, so neither hides a trial."""
    ax.set_title(title, fontsize=10, loc="left")
    ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), fontsize=7, ncols=4, frameon=False, borderaxespad=0.1)


def figure2(series: TrialSeries, *, title: str | None = None) -> Figure:
    """The paper's Figure 2: success index (+1/-1), TD error and Q values per trial, stacked, one trial axis.

    Failures in the top panel are coloured by their hindsight verdict when known (user / decoder / undetermined).
    """
    fig = Figure(figsize=(7.5, 6.5), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax_success, ax_td, ax_q = fig.subplots(3, 1, sharex=True)
    t = series.trial
    index = np.where(series.success, 1.0, -1.0)

    ax_success.vlines(t, 0.0, index, colors="0.55", linewidth=0.8)
    ax_success.scatter(
        t[series.success], index[series.success], s=14, color=styles.hex_color(styles.SUCCESS_INDEX), zorder=3,
        label="success",
    )  # fmt: skip
    rate = np.cumsum(series.success) / np.arange(1, series.n_trials + 1)
    ax_success.plot(t, rate, color=styles.hex_color(styles.SUCCESS_RATE), linewidth=1.4, label="running success rate")
    failed = ~series.success
    if series.attribution is not None:
        for word in _FAILED:
            chosen = failed & (np.asarray(series.attribution) == word)
            if chosen.any():
                ax_success.scatter(
                    t[chosen],
                    index[chosen],
                    s=26,
                    color=_VERDICT_COLORS[word],
                    zorder=3,
                    label=f"failed: {word}",
                    edgecolors="0.2",
                    linewidths=0.5,  # the light undetermined grey reads on white
                )
    else:
        ax_success.scatter(t[failed], index[failed], s=22, color="#c00000", zorder=3, label="failed")
    ax_success.axhline(0.0, color="0.3", linewidth=0.6)
    ax_success.set_ylim(-1.4, 1.4)
    ax_success.set_yticks([-1, 1])
    ax_success.set_ylabel("success index")
    _title_and_legend(ax_success, "success index (+1 / -1)")

    ax_td.plot(t, series.td_error, color=styles.hex_color(styles.TD_ERROR), linewidth=1.0, marker=".", markersize=4)
    ax_td.axhline(0.0, color="0.3", linewidth=0.6)
    ax_td.set_ylabel("TD error")
    ax_td.set_title("TD error e_TD = r - Q(x, a)", fontsize=10, loc="left")

    colors = _colors(series.action_names)
    for a, name in enumerate(series.action_names):
        ax_q.plot(t, series.q[:, a], color=colors[a], linewidth=1.0, marker=".", markersize=4, label=f"Q({name})")
    ax_q.axhline(0.0, color="0.3", linewidth=0.6)
    ax_q.set_ylabel("Q value")
    ax_q.set_xlabel("trial")
    _title_and_legend(ax_q, "Q values of the decoded state")
    ax_q.set_xlim(t.min() - 0.5, t.max() + 0.5)
    for ax in (ax_success, ax_td, ax_q):
        ax.grid(True, axis="x", color="0.9", linewidth=0.6)
    wins, n = int(series.success.sum()), series.n_trials
    fig.suptitle(title or f"Fig. 2: {series.source}: {wins}/{n} successful ({wins / n:.0%})", fontsize=11)
    return fig


# --------------------------------------------------------------------------- Figure 3
def _draw_states(
    ax: Any,
    frame: AnalysisFrame,
    target_labels: Sequence[str],
    colors: Sequence[str],
    attribution: Mapping[int, TrialAttribution] | None,
    first_trial: int,
) -> None:
    """States of successful trials as hollow rings by target; failures as the paper's red stars (missed A) and
    green dots (missed B), or with more targets crosses in the target's colour (``app.viz.styles``)."""
    points, targets, success = frame.projected_states, frame.targets, frame.success
    for k in np.unique(targets):
        chosen = success & (targets == k)
        label = target_labels[k] if k < len(target_labels) else str(k)
        ax.scatter(
            points[chosen, 0], points[chosen, 1], s=16, facecolors="none", edgecolors=colors[int(k)], linewidths=0.9,
            label=f"{label} trials", zorder=3,
        )  # fmt: skip
    failed = ~success
    if styles.uses_paper_markers(frame.n_actions):
        missed = [
            (failed & (targets == TARGET_A), dict(marker=styles.MISSED_A.matplotlib_marker, s=150, color=colors[0])),
            (failed & (targets == TARGET_B), dict(marker=styles.MISSED_B.matplotlib_marker, s=60, color=colors[-1])),
        ]
    else:
        missed = [
            (failed & (targets == k), dict(marker=styles.MISSED_OTHER.matplotlib_marker, s=60, color=colors[k]))
            for k in range(frame.n_actions)
        ]
    for chosen, style in missed:
        if chosen.any():
            ax.scatter(points[chosen, 0], points[chosen, 1], edgecolors="black", linewidths=0.6, zorder=4, **style)
    if attribution:
        for i in np.flatnonzero(failed):
            word = verdict_of(attribution.get(first_trial + int(i))).word
            if word in GLYPHS:
                ax.annotate(
                    GLYPHS[word], points[i], xytext=(4, 4), textcoords="offset points", fontsize=7,
                    fontweight="bold", color=_VERDICT_COLORS[word], zorder=5, path_effects=_glyph_outline(word),
                    gid=f"verdict-trial-{first_trial + int(i)}",
                )  # fmt: skip


def _figure3_legend(
    names: Sequence[str], target_labels: Sequence[str], target_colors: Sequence[str], policy_colors: Sequence[Any]
) -> list[Any]:
    """The legend of Figure 3: the policy's colours, the failure markers (``app.viz.styles``), the trials' rings."""
    handles: list[Any] = [
        Patch(color=color, label=f"policy: {name}") for name, color in zip(names, policy_colors, strict=True)
    ]
    if styles.uses_paper_markers(len(names)):
        handles += [
            Line2D([], [], marker=styles.MISSED_A.matplotlib_marker, linestyle="", markersize=11,
                   color=target_colors[TARGET_A], markeredgecolor="black", label=f"missed {target_labels[TARGET_A]}"),
            Line2D([], [], marker=styles.MISSED_B.matplotlib_marker, linestyle="", markersize=7,
                   color=target_colors[-1], markeredgecolor="black",
                   label=f"missed {target_labels[TARGET_B] if len(target_labels) > 1 else 'B'}"),
        ]  # fmt: skip
    else:
        handles.append(
            Line2D([], [], marker=styles.MISSED_OTHER.matplotlib_marker, linestyle="", markersize=7, color="0.5",
                   markeredgecolor="black", label="missed (cross in the target's colour)")
        )  # fmt: skip
    handles += [
        Line2D(
            [], [], marker="o", linestyle="", markerfacecolor="none", markeredgecolor=target_colors[k],
            label=f"{text} trials",
        )
        for k, text in enumerate(target_labels)
    ]  # fmt: skip
    return handles


def _q_panels(fig: Figure, axes: Sequence[Any], frame: AnalysisFrame, names: Sequence[str]) -> None:
    """Fig. 3 (a), (b), ...: each action's Q contours through the pre-images, with its colour bar."""
    letters = "abcdefghijklmnopqrstuvwxyz"
    for a, ax in enumerate(axes):
        image = frame.q_images[a]
        low, high = float(image.min()), float(image.max())
        if high > low:
            filled = ax.contourf(frame.xs, frame.ys, image, levels=12, cmap="viridis")
            ax.contour(frame.xs, frame.ys, image, levels=filled.levels, colors="white", linewidths=0.4, alpha=0.7)
            fig.colorbar(filled, ax=ax, shrink=0.85, label="Q")
        else:  # a decoder that has not learned yet: a flat image, no contour levels
            ax.imshow(
                image, origin="lower", extent=frame.extent, aspect="auto", cmap="viridis", vmin=low - 1, vmax=high + 1
            )
        ax.set_title(f"({letters[a]}) Q(x, a = {names[a]})", fontsize=10)


def figure3(
    frame: AnalysisFrame,
    *,
    action_names: Sequence[str],
    target_labels: Sequence[str] = ("A", "B"),
    attribution: Mapping[int, TrialAttribution] | None = None,
    first_trial: int = 1,
    title: str | None = None,
) -> Figure:
    """The paper's Figure 3 at the frame's trial: one Q contour panel per action, then the policy partition,
    with the projected states by target and the failures marked (red stars = missed A, green dots = missed B).

    ``attribution`` (by trial number; state i of the frame is trial ``first_trial + i``) labels each failure
    U (user) or D (decoder). A frame that is not ready (too few states) is a ValueError.
    """
    if not frame.ready:
        raise ValueError(f"Figure 3 cannot be drawn at trial {frame.trial}: {frame.status}")
    names = list(action_names)
    if len(names) != frame.n_actions:
        raise ValueError(f"{len(names)} action names given for a decoder of {frame.n_actions} actions")
    n_panels = frame.n_actions + 1
    # One row as in the paper up to three actions; a grid beyond (9 panels in a row would be unreadable).
    n_cols = n_panels if n_panels <= 4 else math.ceil(math.sqrt(n_panels))
    n_rows = math.ceil(n_panels / n_cols)
    fig = Figure(
        figsize=(4.3 * n_cols + (1.6 if n_rows > 1 else 0.0), 4.3 * n_rows + 0.3), dpi=110, layout="constrained"
    )
    FigureCanvasAgg(fig)
    grid = fig.subplots(n_rows, n_cols, sharex=True, sharey=True, squeeze=False).ravel()
    for ax in grid[n_panels:]:
        ax.set_visible(False)
    axes = grid[:n_panels]
    xs, ys = frame.xs, frame.ys
    letters = "abcdefghijklmnopqrstuvwxyz"
    _q_panels(fig, axes[:-1], frame, names)
    ax_policy = axes[-1]
    target_colors = _colors(names)
    colors = [to_rgba(target_colors[a], 0.35) for a in range(frame.n_actions)]
    ax_policy.pcolormesh(
        xs, ys, frame.policy, cmap=ListedColormap(colors), vmin=-0.5, vmax=frame.n_actions - 0.5, shading="nearest"
    )
    ax_policy.set_title(
        f"({letters[frame.n_actions]}) policy argmax_a Q, agreement {frame.agreement:.0%} ({frame.preimage})",
        fontsize=10,
    )
    (x_ticks, x_labels), (y_ticks, y_labels) = frame.ticks()  # the viewer's ticks too
    for ax in axes:
        _draw_states(ax, frame, target_labels, target_colors, attribution, first_trial)
        ax.set_xlim(frame.extent[0], frame.extent[1])
        ax.set_ylim(frame.extent[2], frame.extent[3])
        ax.set_xticks(x_ticks, x_labels)
        ax.set_yticks(y_ticks, y_labels)
        ax.set_xlabel(frame.axis_labels[0])
        ax.set_ylabel(frame.axis_labels[1])
    handles = _figure3_legend(names, target_labels, target_colors, colors)
    ax_policy.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    variance = float(np.sum(frame.explained_variance_ratio))
    kind = "kernel " if frame.projection == "kernel_pca" else ""  # kernel PCA: a share of the centred kernel's trace
    accuracy = separability(frame.projected_states, frame.targets)
    separates = "" if math.isnan(accuracy) else f", separates the targets {accuracy:.0%} (CV)"
    fig.suptitle(
        title
        or f"Fig. 3 at trial {frame.trial} ({_PROJECTION_NAMES[frame.projection]}): {frame.n_states} states, "
        + (f"{frame.n_centers} centres, h = {frame.kernel_size:.3g}, " if frame.n_centers is not None else "")
        + f"plane holds {variance:.0%} of the {kind}variance{separates}"
        # On a line of its own: on one line the title ran out of the figure at both ends (3 views, 15 inches).
        + ("\nU / D / ? = failure attributed to the user / the decoder / undetermined" if attribution else ""),
        fontsize=10,
    )
    if attribution:
        fig.supxlabel(f"U / D / ? (hindsight): {UNDETERMINED_RULE}", fontsize=7)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG (Agg), whole or not at all (``app.experiment.outputs.atomic_path``); the path."""
    path = Path(path)
    with atomic_path(path, what="the figure") as temp:
        fig.savefig(temp, format="png")
    return path


# --------------------------------------------------------------------------- the summary table
def summary_table(
    series: TrialSeries,
    *,
    performance: PerformanceSeries | None = None,
    attribution: SessionAttribution | None = None,
    block_trials: int = 10,
) -> str:
    """Per block of ``block_trials`` trials and in total: successes, ground-truth lapses (when known), failures
    attributed to the user / decoder (hindsight, causal), the subject's separability at the block's end and
    the decoder's success on the trials not blamed on the user (hindsight); then, with ground truth, how often
    the attribution is right."""
    if not isinstance(block_trials, int) or block_trials < 1:
        raise ValueError(f"block_trials must be an integer >= 1, got {block_trials!r}")
    n = series.n_trials
    hindsight = np.asarray(series.attribution) if series.attribution is not None else None
    causal = np.asarray(series.attribution_causal) if series.attribution_causal is not None else None
    header = (
        f"{'trials':>9} {'success':>9} {'lapses':>6} {'user':>5} {'dec':>4} {'und':>4} {'user c':>6} {'dec c':>5} "
        f"{'und c':>5} {'separable':>9} {'decoder ok':>10}"
    )
    lines = [f"{series.source}: {n} trials", header]

    def cell(values: np.ndarray | None, rows: slice, label: str) -> str:
        return "-" if values is None else str(int(np.count_nonzero(values[rows] == label)))

    def row(name: str, rows: slice) -> str:
        ok = series.success[rows]
        lapses = "-" if series.lapse is None else str(int(series.lapse[rows].sum()))
        separable = "-"
        if performance is not None:
            value = performance.separability[rows][-1]
            separable = "-" if math.isnan(value) else f"{value:.2f}"
        decoder_ok = "-"
        if hindsight is not None:
            counted = ok | np.isin(hindsight[rows], (Verdict.DECODER, Verdict.UNDETERMINED))
            decoder_ok = f"{ok.sum() / counted.sum():.2f}" if counted.any() else "-"
        return (
            f"{name:>9} {f'{int(ok.sum())}/{ok.size}':>9} {lapses:>6} {cell(hindsight, rows, Verdict.USER):>5} "
            f"{cell(hindsight, rows, Verdict.DECODER):>4} {cell(hindsight, rows, Verdict.UNDETERMINED):>4} "
            f"{cell(causal, rows, Verdict.USER):>6} {cell(causal, rows, Verdict.DECODER):>5} "
            f"{cell(causal, rows, Verdict.UNDETERMINED):>5} {separable:>9} {decoder_ok:>10}"
        )

    for start in range(0, n, block_trials):
        stop = min(start + block_trials, n)
        lines.append(row(f"{series.trial[start]}-{series.trial[stop - 1]}", slice(start, stop)))
    lines.append(row("all", slice(0, n)))
    lines.append(
        "user/dec/und: failures attributed to the user / the decoder / undetermined in hindsight; 'c': causally "
        "(data up to the trial); separable: cross-validated accuracy of the states so far against their targets; "
        f"decoder ok: success on the trials not blamed on the user; {UNDETERMINED_RULE}"
    )
    if attribution is not None and series.lapse is not None:
        lapse = {int(t): bool(v) for t, v in zip(series.trial, series.lapse, strict=True)}
        parts = []
        for form in FORMS:
            score = score_attributions(attribution.of(form).values(), lapse, form=form)
            parts.append(
                f"{form} balanced accuracy {score.balanced_accuracy:.3f} ({score.true_user}/{score.n_lapse_failures} "
                f"lapse failures called user, {score.true_decoder}/{score.n_engaged_failures} engaged called decoder)"
            )
        lines.append("against the ground-truth lapses: " + "; ".join(parts))
    elif series.attribution is None:
        lines.append("no attribution columns in this table: user/dec counts need the session (--scenario/--seed)")
    return "\n".join(lines)
