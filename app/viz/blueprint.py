"""The recording's default layout (``build_blueprint``): arm, legend and texts left; Fig. 3 and Fig. 2 right.

Pure: it names the views and the entity paths they show (``app.viz.paths``, as ``app.viz.recording`` logs them).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import rerun.blueprint as rrb
import rerun.blueprint.archetypes as rrba
import rerun.blueprint.encodings as rrbe

from app.analysis.projection import AXIS_NAMES
from app.viz import styles
from app.viz.data import DATA_X_RANGE, DATA_Y_RANGE
from app.viz.layers import LegendContext, plane_bounds, view_contents
from app.viz.legend import legend_bounds
from app.viz.paths import COLLISION_MESHES, TIME, TRIAL
from app.viz.series import SERIES_VIEWS, view_paths
from app.viz.styles import check_action_count

ARM_EYE_M = (-0.4, 0.0, 1.45)
"""Where the arm view's camera sits: behind and above the robot's base, looking over it at the task plane, so
that A (left, +y) is on the left and B (right, -y) on the right, the workspace filling the view."""
ARM_LOOK_M = (0.55, 0.0, 0.45)
MAX_GRID_ACTIONS = 8
"""Up to this many actions every Q view is shown at once (a grid); beyond, they are tabs beside the policy."""


def _grid_columns(n: int) -> int:
    return n if n <= 2 else 2 if n <= 4 else 3 if n <= 6 else 4


def plane_views(
    root: str,
    ctx: LegendContext,
    *,
    grid_size: int,
    title: str = "",
    tall: bool = False,
) -> Any:
    """The Fig. 3 views of one plane root: every action's Q view in a grid (one shared colour scale), the policy
    larger beside them. Their contents come from the layer table (``app.viz.layers``).

    ``tall``: the views fill an area taller than wide (the epochs recording's first tab), where a 4 x 2 grid of 5-8
    Q views made each view three times taller than wide and its map 130 px wide; there the grid is 2 x 4.
    """
    x_range, y_range = plane_bounds(grid_size)
    bounds = rrb.VisualBounds2D(x_range=x_range, y_range=y_range)
    axes = AXIS_NAMES.get(ctx.projection, AXIS_NAMES["pca"])
    q_views = [
        rrb.Spatial2DView(
            name=f"{title}Q({name})",
            origin=root,
            contents=view_contents(root, ctx, view="q", action=k),
            visual_bounds=bounds,
        )
        for k, name in enumerate(ctx.action_names)
    ]
    policy = rrb.Spatial2DView(
        name=f"{title}Policy (argmax Q) on {axes[0]} x {axes[1]}",
        origin=root,
        contents=view_contents(root, ctx, view="policy"),
        visual_bounds=bounds,
    )
    n = len(q_views)
    if n > MAX_GRID_ACTIONS:
        return rrb.Horizontal(policy, rrb.Tabs(*q_views), column_shares=[1, 1])
    columns = min(_grid_columns(n), 2) if tall else _grid_columns(n)
    rows = -(-n // columns)
    grid = rrb.Grid(*q_views, grid_columns=columns)
    # The policy as tall as the grid and about 1.4 times a Q view's width (in a tall area: 1.3 times the grid's).
    policy_share = 1.3 * columns if tall else 1.4 * rows if rows > 1 else 1.3
    return rrb.Horizontal(grid, policy, column_shares=[columns, policy_share])


def _series_view(ctx: LegendContext, key: str) -> Any:
    view = SERIES_VIEWS[key]
    axis = None if view.y_range is None else rrb.ScalarAxis(range=view.y_range, zoom_lock=True)
    return rrb.TimeSeriesView(
        name=view.name,
        origin="/",
        contents=view_paths(ctx, key),
        axis_y=axis,
        plot_legend=rrb.PlotLegend(corner=view.legend_corner, visible=view.legend_visible),
    )


def _series_views(ctx: LegendContext) -> Any:
    q = _series_view(ctx, "q")
    q_views = rrb.Tabs(q, _series_view(ctx, "q_all")) if len(ctx.action_names) > 2 else q
    return rrb.Horizontal(
        rrb.Vertical(_series_view(ctx, "success"), _series_view(ctx, "td_error"), q_views),
        rrb.Vertical(
            _series_view(ctx, "performance"),
            _series_view(ctx, "failures"),
            rrb.Tabs(*(_series_view(ctx, key) for key in ("kernel_size", "n_centers", "agreement"))),
        ),
        rrb.Spatial2DView(
            name="Data: units x trials (normalized per unit)",
            origin="data",
            visual_bounds=rrb.VisualBounds2D(x_range=list(DATA_X_RANGE), y_range=list(DATA_Y_RANGE)),
        ),
        column_shares=[2, 2, 1.4],
    )


def _texts() -> Any:
    columns = rrba.TextLogColumns(
        timeline_columns=[rrbe.TimelineColumn(TRIAL, visible=False), rrbe.TimelineColumn(TIME, visible=False)],
        text_log_columns=[
            rrbe.TextLogColumn(rrbe.TextLogColumnKind.EntityPath, visible=False),
            rrbe.TextLogColumn(rrbe.TextLogColumnKind.LogLevel, visible=True),
            rrbe.TextLogColumn(rrbe.TextLogColumnKind.Body, visible=True),
        ],
    )
    return rrb.Tabs(
        rrb.TextDocumentView(name="Q readout", origin="readout"),
        rrb.TextLogView(name="Events", origin="events", columns=columns),
        rrb.TextDocumentView(name="Summary", origin="summary"),
        rrb.TextDocumentView(name="About", origin="description"),
    )


def build_blueprint(
    action_names: Sequence[str], *, arm: bool = True, projection: str = "pca", grid_size: int = 128
) -> rrb.Blueprint:
    """The default layout (1920x1080): arm, legend and texts left; Fig. 3 (Q per action, policy) and the Fig. 2
    series right. With more than three targets the policy is large and the Q views are tabs beside it.

    Without an arm (a replayed recording) the legend and texts take the left column alone.
    """
    check_action_count(len(action_names))
    names = tuple(action_names)
    ctx = LegendContext(names, names, styles.target_colors(names), projection)
    texts = _texts()
    legend = rrb.Spatial2DView(name="Legend", origin="legend", visual_bounds=legend_bounds(ctx))
    left: list[Any] = [legend, texts]
    shares = [2, 3]
    if arm:
        left.insert(
            0,
            rrb.Spatial3DView(
                name="Arm",
                origin="/",
                contents=["+ world/**", "+ arm/**", f"- {COLLISION_MESHES}/**"],
                eye_controls=rrb.EyeControls3D(position=ARM_EYE_M, look_target=ARM_LOOK_M, eye_up=(0, 0, 1)),
            ),
        )
        shares = [4, 2, 3]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*left, row_shares=shares),
            rrb.Vertical(
                plane_views("projection", ctx, grid_size=grid_size),
                _series_views(ctx),
                row_shares=[3, 2],
            ),
            column_shares=[2, 5],
        ),
        rrb.TimePanel(timeline=TRIAL, expanded=False),
        rrb.BlueprintPanel(expanded=False),
        rrb.SelectionPanel(expanded=False),
        collapse_panels=False,
    )
