"""The recording's default layout (``build_blueprint``): arm, legend and texts left; Fig. 3 and Fig. 2 right.

Pure: it names the views and the entity paths they show (``app.viz.paths``, as ``app.viz.recording`` logs them).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import rerun.blueprint as rrb

from app.analysis.projection import AXIS_NAMES
from app.viz.legend import legend_bounds
from app.viz.paths import COLLISION_MESHES, TRIAL, part
from app.viz.styles import check_action_count

ARM_EYE_M = (-0.3, 0.0, 1.6)
"""Where the arm view's camera sits: behind and above the robot's base, looking over it at the task plane, so
that A (left, +y) is on the left and B (right, -y) on the right."""


def _projection_views(action_names: Sequence[str], projection: str, grid_size: int) -> Any:
    axes = AXIS_NAMES.get(projection, AXIS_NAMES["pca"])
    shared = [
        "+ projection/states/**",
        "+ projection/failures/**",
        "+ projection/attribution/**",
        "+ projection/lapses/**",
        "+ projection/current/**",
        "+ projection/axes/**",
        "+ projection/status/**",
    ]
    # Room for the axis names (left, below) and the colour scale (right) around the grid's image.
    u = (
        grid_size / 128.0
    )  # the geometry around the image scales with it (see app.viz.recording.SessionRecorder._log_axes)
    bounds = rrb.VisualBounds2D(x_range=[-17.0 * u, grid_size + 32.0 * u], y_range=[-13.0 * u, grid_size + 18.0 * u])
    q_views = [
        rrb.Spatial2DView(
            name=f"Q({name})",
            origin="projection",
            contents=[f"+ projection/q/{part(name)}/**", "+ projection/colorbar/**", *shared],
            visual_bounds=bounds,
        )
        for name in action_names
    ]
    policy = rrb.Spatial2DView(
        name=f"Policy (argmax Q) on {axes[0]} x {axes[1]}",
        origin="projection",
        contents=["+ projection/policy/**", *shared],
        visual_bounds=bounds,
    )
    if len(action_names) <= 3:
        return rrb.Horizontal(*q_views, policy)
    # Many targets: the policy large, each Q view as large in its own tab.
    return rrb.Horizontal(policy, rrb.Tabs(*q_views), column_shares=[1, 1])


def build_blueprint(
    action_names: Sequence[str], *, arm: bool = True, projection: str = "pca", grid_size: int = 128
) -> rrb.Blueprint:
    """The default layout (1920x1080): arm, legend and texts left; Fig. 3 (Q per action, policy) and the Fig. 2
    series right. With more than three targets the policy is large and the Q views are tabs beside it.

    Without an arm (a replayed recording) the legend and texts take the left column alone.
    """
    check_action_count(len(action_names))
    hide_legend = rrb.PlotLegend(visible=False)  # the legend view explains every series
    series = rrb.Vertical(
        rrb.TimeSeriesView(
            name="Success index (+1 / -1) and running success rate",
            origin="metrics",
            contents=[
                "+ metrics/success",
                "+ metrics/recorded_success",
                "+ metrics/success_rate",
                "+ metrics/lapse",
                "+ metrics/events/**",
            ],
            axis_y=rrb.ScalarAxis(range=(-1.25, 1.25), zoom_lock=True),
            plot_legend=hide_legend,
        ),
        rrb.TimeSeriesView(name="TD error", origin="metrics/td_error", plot_legend=hide_legend),
        rrb.TimeSeriesView(name="Q values of the decoded state", origin="metrics/q", plot_legend=hide_legend),
    )
    learning = rrb.Vertical(
        rrb.TimeSeriesView(
            name="Subject: separability (orange) vs decoder: success when separable (blue)",
            origin="attribution/performance",
            axis_y=rrb.ScalarAxis(range=(0.0, 1.05), zoom_lock=True),
            plot_legend=hide_legend,
        ),
        rrb.TimeSeriesView(
            name="Who failed (causal, cumulative): user (orange), decoder (blue)",
            origin="attribution/failures",
            plot_legend=hide_legend,
        ),
        rrb.Tabs(
            rrb.TimeSeriesView(name="Kernel size", origin="metrics/kernel_size", plot_legend=hide_legend),
            rrb.TimeSeriesView(name="Dictionary size", origin="metrics/n_centers", plot_legend=hide_legend),
        ),
    )
    texts = rrb.Tabs(
        rrb.TextLogView(name="Events", origin="events"),
        rrb.TextDocumentView(name="Summary", origin="summary"),
        rrb.TextDocumentView(name="About", origin="description"),
    )
    legend = rrb.Spatial2DView(name="Legend", origin="legend", visual_bounds=legend_bounds(len(action_names)))
    left: list[Any] = [legend, texts]
    shares = [3, 2]
    if arm:
        left.insert(
            0,
            rrb.Spatial3DView(
                name="Arm",
                origin="/",
                contents=["+ world/**", "+ arm/**", f"- {COLLISION_MESHES}/**"],
                eye_controls=rrb.EyeControls3D(position=ARM_EYE_M, look_target=(0.55, 0.0, 0.5), eye_up=(0, 0, 1)),
            ),
        )
        shares = [4, 3, 2]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*left, row_shares=shares),
            rrb.Vertical(
                _projection_views(action_names, projection, grid_size),
                rrb.Horizontal(series, learning),
                row_shares=[3, 2],
            ),
            column_shares=[2, 5],
        ),
        rrb.TimePanel(timeline=TRIAL, expanded=False),
        rrb.BlueprintPanel(expanded=False),
        rrb.SelectionPanel(expanded=False),
        collapse_panels=False,
    )
