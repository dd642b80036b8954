"""The Legend view (``legend/...``), drawn from a table of rows, and the About text's guide to reading the views.

A row is what the legend shows of one kind of mark: the entities that draw it (path, archetype builder), the
cells it takes and the text beside each. Each column's texts are one labels entity (``legend/<column>/labels``).
Marker shapes and sizes come from ``app.viz.styles``, as the frame's marks do.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from app.analysis.projection import AXIS_NAMES
from app.experiment.verdicts import UNDETERMINED_RULE
from app.viz import styles

COLUMN = 12.0
"""Legend units between columns."""
CHAR = 0.26
"""A label character's width in legend units at the default layout."""
_DX = np.array([1.0, 0.0])

SERIES: tuple[tuple[str, styles.RGB], ...] = (
    ("success index +1 / -1", styles.SUCCESS_INDEX),
    ("running success rate", styles.SUCCESS_RATE),
    ("TD error", styles.TD_ERROR),
    ("lapse (ground truth)", styles.UNCERTAIN),
    ("session event", styles.EVENT),
    ("kernel size h", styles.KERNEL_SIZE),
    ("dictionary size", styles.DICTIONARY_SIZE),
)
"""The series of the Fig. 2 views, as the legend names them, with their colours."""

_MARKER_ROWS = 7


def left_aligned(x: float, y: float, text: str, *, char: float = CHAR) -> list[float]:
    """Where a label's point goes so that the label, drawn centred on it, starts near ``x``."""
    return [x + 0.5 * char * len(text), y]


def legend_rows(n_targets: int) -> int:
    """Rows of the legend: the targets then the series in the first column, the markers (7) in the second."""
    return max(n_targets + 1 + len(SERIES), _MARKER_ROWS)


def legend_bounds(n_targets: int) -> rrb.VisualBounds2D:
    """The Legend view's bounds: every row of both columns."""
    return rrb.VisualBounds2D(x_range=[-0.8, 2 * COLUMN], y_range=[-0.8, legend_rows(n_targets) - 0.2])


Draw = Callable[[np.ndarray], Any]
"""An archetype builder: the cells' positions (k, 2) in legend units to what is drawn there."""


@dataclass(frozen=True)
class LegendRow:
    """One kind of mark in the legend."""

    column: str
    """The labels entity its texts join: ``legend/<column>/labels``."""
    cells: tuple[tuple[int, int], ...]
    """(column, row) of each position it takes."""
    texts: tuple[str, ...]
    """The text beside each cell ("" for none)."""
    draws: tuple[tuple[str, Draw], ...] = ()
    """(entity path under ``legend/``, builder) of each entity that draws it."""


def _at(cell: tuple[int, int]) -> list[float]:
    return [cell[0] * COLUMN, float(cell[1])]


def _target_rows(target_labels: Sequence[str], action_names: Sequence[str], colors: Sequence[Any]) -> list[LegendRow]:
    """Column 1: the targets, as outlined discs in their colour (the states of successful trials)."""
    texts = tuple(
        label if label == name else f"{label} ({name})"
        for label, name in zip(target_labels, action_names, strict=False)
    )

    def outline(at: np.ndarray) -> Any:
        return rr.Points2D(at, radii=[-(styles.STATE.size_points + 2.0)], colors=[styles.OUTLINE], draw_order=1.0)

    def fill(at: np.ndarray) -> Any:
        return rr.Points2D(at, radii=[-(styles.STATE.size_points + 1.0)], colors=colors, draw_order=2.0)

    cells = tuple((0, k) for k in range(len(action_names)))
    return [LegendRow("targets", cells, texts, (("targets/outline", outline), ("targets/fill", fill)))]


def _failure_rows(target_labels: Sequence[str], colors: Sequence[Any]) -> list[LegendRow]:
    """Column 2, top: the missed trials' marks (the paper's star and dot with two targets, else crosses)."""
    if not styles.uses_paper_markers(len(colors)):
        cross = LegendRow(
            "markers",
            ((1, 0),),
            ("missed (target's colour)",),
            (
                (
                    "markers/cross",
                    lambda at: rr.LineStrips2D(at[0] + styles.CROSS * 0.25, colors=[colors[0]], radii=[-1.5]),
                ),
            ),
        )
        return [cross, LegendRow("markers", ((1, 1),), ("",))]
    b = target_labels[1] if len(target_labels) > 1 else "B"
    star = LegendRow(
        "markers",
        ((1, 0),),
        (f"missed {target_labels[0]} (star)",),
        (
            (
                "markers/star",
                lambda at: rr.LineStrips2D([at[0] + styles.STAR_OUTLINE * 0.35], colors=[colors[0]], radii=[-1.5]),
            ),
        ),
    )
    dot_color = colors[-1 if len(colors) < 2 else 1]
    dot = LegendRow(
        "markers",
        ((1, 1),),
        (f"missed {b} (dot)",),
        (("markers/dot", lambda at: rr.Points2D(at, radii=[-styles.MISSED_B.size_points], colors=[dot_color])),),
    )
    return [star, dot]


def _marker_rows() -> list[LegendRow]:
    """Column 2, below the failures: halos, the lapse dot and the selected trial's ring."""
    halo_colors = [styles.with_alpha(c, styles.HALO_ALPHA) for c in (styles.USER, styles.DECODER, styles.UNCERTAIN)]
    halos = LegendRow(
        "markers",
        ((1, 2), (1, 3), (1, 4)),
        ("failed: the user (causal)", "failed: the decoder", "failed: undetermined"),
        (("markers/halos", lambda at: rr.Points2D(at, radii=[-styles.ATTRIBUTION.size_points], colors=halo_colors)),),
    )
    lapse = LegendRow(
        "markers",
        ((1, 5),),
        ("lapse (ground truth)",),
        (
            (
                "markers/lapse",
                lambda at: rr.Points2D(at, radii=[-styles.LAPSE.size_points * 1.5], colors=[styles.OUTLINE]),
            ),
            (
                "markers/lapse_ring",
                lambda at: rr.LineStrips2D([at[0] + styles.RING * 0.3], colors=[styles.UNCERTAIN], radii=[-0.8]),
            ),
        ),
    )

    def current(at: np.ndarray) -> Any:
        ring = at[0] + styles.RING * 0.3
        return rr.LineStrips2D([ring, ring], colors=[styles.OUTLINE, styles.HIGHLIGHT], radii=[-2.5, -1.2])

    return [halos, lapse, LegendRow("markers", ((1, 6),), ("selected trial (ring)",), (("markers/current", current),))]


def _series_rows(n_targets: int) -> list[LegendRow]:
    """Column 1, below the targets: one short line per series in its colour."""

    def lines(at: np.ndarray) -> Any:
        return rr.LineStrips2D(
            [[s - _DX * 0.4, s + _DX * 0.4] for s in at], colors=[c for _, c in SERIES], radii=[-2.0]
        )

    cells = tuple((0, n_targets + 1 + k) for k in range(len(SERIES)))
    return [LegendRow("series", cells, tuple(t for t, _ in SERIES), (("series/lines", lines),))]


def legend_table(target_labels: Sequence[str], action_names: Sequence[str], colors: Sequence[Any]) -> list[LegendRow]:
    """Every row of the legend, column by column."""
    return [
        *_target_rows(target_labels, action_names, colors),
        *_failure_rows(target_labels, colors),
        *_marker_rows(),
        *_series_rows(len(action_names)),
    ]


def log_legend(
    rec: rr.RecordingStream, *, target_labels: Sequence[str], action_names: Sequence[str], colors: Sequence[Any]
) -> None:
    """The drawn legend, statically: targets and their colours, the markers of the planes, the series' colours."""
    rows = legend_table(target_labels, action_names, colors)
    labels: dict[str, list[tuple[str, list[float]]]] = {}
    for row in rows:
        at = np.array([_at(cell) for cell in row.cells])
        for path, draw in row.draws:
            rec.log(f"legend/{path}", draw(at), static=True)
        labels.setdefault(row.column, []).extend(zip(row.texts, at.tolist(), strict=True))
    for column, marks in labels.items():
        rec.log(
            f"legend/{column}/labels",
            rr.Points2D(
                [left_aligned(p[0] + 0.6, p[1], t) for t, p in marks],
                radii=[0.0],
                labels=[t for t, _ in marks],
                show_labels=True,
                colors=colors if column == "targets" else [styles.LABEL],
            ),
            static=True,
        )


def reading_guide(target_labels: Sequence[str], action_names: Sequence[str], projection: str) -> str:
    """The About text's section on reading the views (what every marker and colour means)."""
    colors = styles.target_colors(action_names)
    axes = AXIS_NAMES.get(projection, AXIS_NAMES["pca"])
    plane = {
        "pca": "the plane of the first two principal components of the states seen so far",
        "kernel_pca": "the plane of the first two kernel principal components (RBF) of the states seen so far",
        "lda": "the discriminant plane of the states seen so far against their targets (LDA)",
    }.get(projection, projection)
    targets = "; ".join(
        f"{label} ({name}): {styles.color_name(c)}"
        for label, name, c in zip(target_labels, action_names, colors, strict=False)
    )
    paper = styles.uses_paper_markers(len(action_names))
    missed = (
        f"**stars** are missed {target_labels[0]} trials and **filled dots** missed {target_labels[1]} trials "
        "(the paper's red stars and green dots)"
        if paper and len(target_labels) >= 2
        else "**crosses** in a target's colour are its missed trials"
    )
    return f"""## Reading the views
- **Targets** and their colours, the same in every view: {targets}.
- **Q per action** (Fig. 3): the decoder after its update at the selected trial, evaluated on a grid of {plane}
  ({axes[0]} across, {axes[1]} up), through pre-images x = mean + W y. Colour = Q (the scale on the right,
  shared by every action at this trial); white lines are contours, labelled with their Q value.
- **Policy** (Fig. 3): argmax over actions, each region in its action's colour.
- **Markers** on every plane: outlined discs are the states of successful trials, by target; {missed}.
  A **halo** behind a failure says whom the causal attribution (data up to that trial) blames: orange = the
  user (the subject was not separable), blue = the decoder; grey = {UNDETERMINED_RULE}.
  A **black centre dot** marks a ground-truth lapse of the simulated subject. The **black-and-white ring** is the
  selected trial.
- Until three states exist the planes show why they are empty.
- **Series** (Fig. 2): success index (+1 reached / -1 missed, dots), running success rate (line), TD error, Q
  values of the decoded state by action; lapses (ground truth) as asterisks; session events (a reorganization)
  as diamonds at their trial, also in the events log.
- **Arm**: the KUKA arm reaching the decoded target; on the `trial` timeline each trial shows its end pose and
  path (grey when missed), on `time` every frame. The sphere above each target is its LED: bright on the trial
  it lights, dim otherwise.
- Scrub the `trial` timeline (or `time`, simulated seconds) to watch the decoder and the subject learn.
"""
