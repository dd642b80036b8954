"""The Legend view (``legend/...``) and the About text's guide to reading the views, both generated from the table of
layers (``app.viz.layers.PLANE_LAYERS``) and of series (``app.viz.series.SERIES_ROWS``).

The legend has two columns: the targets (the states layer's texts, in their colours) and every other layer that has
a legend text, one row per text. The series need no row here: each series view has its own plot legend.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from app.viz import styles
from app.viz.layers import Layer, LegendContext, guide_lines, layers_for
from app.viz.series import guide_line

COLUMN = 9.0
"""Legend units between the columns."""
CHAR = 0.25
"""A label character's mean width in legend units at the default layout (the Legend view about 550 px wide at
1920x1080): measured on the real viewer's screenshots, where 0.3 moved a label's start about 0.6 px right per
character, so that longer texts started visibly right of shorter ones."""
LABEL_DROP = 0.42
"""Rerun draws a point's label just below it: the label's point sits this far (in rows) above its swatch, so that
text and swatch share a line."""


def left_aligned(x: float, y: float, text: str, *, char: float = CHAR) -> list[float]:
    """Where a label's point goes so that the label, drawn centred on it, starts near ``x``."""
    return [x + 0.5 * char * len(text), y]


def _cells(ctx: LegendContext) -> list[tuple[Layer, list[tuple[int, int]], tuple[str, ...]]]:
    """Each legend layer with its cells (column, row) and texts: the targets left, the other marks right."""
    out, row = [], 0
    for layer in layers_for(ctx):
        if layer.legend is None:
            continue
        texts = layer.legend(ctx)
        if layer.path.startswith("states/"):
            out.append((layer, [(0, k) for k in range(len(texts))], texts))
            continue
        out.append((layer, [(1, row + k) for k in range(len(texts))], texts))
        row += len(texts)
    return out


def legend_rows(ctx: LegendContext) -> int:
    """Rows of the legend: the longer of its two columns."""
    return max(max(cell[1] for _, cells, _ in _cells(ctx) for cell in cells) + 1, len(ctx.action_names))


def legend_bounds(ctx: LegendContext) -> rrb.VisualBounds2D:
    """The Legend view's bounds: every row of both columns, with room for the labels."""
    return rrb.VisualBounds2D(x_range=[-0.8, 2.55 * COLUMN], y_range=[-0.9, legend_rows(ctx) - 0.1])


def _at(cell: tuple[int, int]) -> list[float]:
    return [cell[0] * COLUMN, float(cell[1])]


def log_legend(rec: rr.RecordingStream, ctx: LegendContext) -> None:
    """The drawn legend, statically: the targets and their colours, every mark of the planes."""
    labels: dict[str, list[tuple[str, list[float], Any]]] = {"targets": [], "markers": []}
    for layer, cells, texts in _cells(ctx):
        at = np.array([_at(cell) for cell in cells], dtype=np.float64)
        drawn = layer.swatch(at, ctx) if layer.swatch is not None else []
        for k, archetype in enumerate(drawn if isinstance(drawn, list) else [drawn]):
            rec.log(f"legend/{layer.path}/{k}", archetype, static=True)
        column = "targets" if layer.path.startswith("states/") else "markers"
        for j, (text, point) in enumerate(zip(texts, at.tolist(), strict=True)):
            color = ctx.colors[j] if column == "targets" else styles.LABEL
            labels[column].append((text, point, color))
    for column, marks in labels.items():
        marks = [m for m in marks if m[0]]
        rec.log(
            f"legend/{column}/labels",
            rr.Points2D(
                [left_aligned(p[0] + 0.7, p[1] - LABEL_DROP, t) for t, p, _ in marks],
                radii=[0.0],
                labels=[t for t, _, _ in marks],
                show_labels=True,
                colors=[c for _, _, c in marks],
            ),
            static=True,
        )


_PLANES = {
    "pca": "the plane of the first two principal components of the states seen so far",
    "kernel_pca": "the plane of the first two kernel principal components (RBF) of the states seen so far",
    "lda": "the discriminant plane of the states seen so far against their targets (LDA)",
}


def reading_guide(target_labels: Sequence[str], action_names: Sequence[str], projection: str) -> str:
    """The About text's section on reading the views (what every marker and colour means)."""
    ctx = LegendContext(tuple(target_labels), tuple(action_names), styles.target_colors(action_names), projection)
    targets = "; ".join(
        f"{label} ({name}): {styles.color_name(c)}"
        for label, name, c in zip(target_labels, action_names, ctx.colors, strict=False)
    )
    planes = "\n".join(f"- {line}" for line in guide_lines(ctx))
    return f"""## Reading the views
- **Targets** and their colours (Okabe-Ito, colour-blind safe), the same in every view: {targets}.
- Every plane is {_PLANES.get(projection, projection)}.
{planes}
- {guide_line()}
- **Data**: the neural data itself, units x trials up to the selected trial, each unit's rate normalized to its own
  range so far; lapsed trials are ticked below it and a reorganization is a vertical line.
- **Q readout**: this trial's Q value of every action at the decoded state, the decoded action marked.
- **Arm**: the KUKA arm reaching the decoded target; on the `trial` timeline each trial shows its end pose and
  path (grey when missed), on `time` every frame. The sphere above each target is its LED: bright on the trial
  it lights, dim otherwise.
- Scrub the `trial` timeline (or `time`, simulated seconds) to watch the decoder and the subject learn.
"""


__all__ = ["left_aligned", "legend_bounds", "log_legend", "reading_guide"]
