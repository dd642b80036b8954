"""Colours of lines that stand for runs or conditions (epochs' runs, a study's conditions), shared by the Rerun
recordings and the PNG figures, readable on the viewer's dark theme, its light theme and a white PNG.

Okabe & Ito's colour-blind-safe palette without its black (invisible on the dark theme), yellow last (the
weakest on white): line k of a figure and of its recording get ``line_color(k)``. Statistics over the lines (a
mean over runs) are drawn in ``MEAN_COLOR``, a middle grey that reads on both backgrounds.
"""

from __future__ import annotations

__all__ = ["LINE_COLORS", "MEAN_COLOR", "RANGE_COLOR", "line_color", "matplotlib_color"]

RGB = tuple[int, int, int]

LINE_COLORS: tuple[RGB, ...] = (
    (230, 159, 0),  # orange
    (86, 180, 233),  # sky blue
    (0, 158, 115),  # bluish green
    (213, 94, 0),  # vermillion
    (204, 121, 167),  # reddish purple
    (0, 114, 178),  # blue
    (240, 228, 66),  # yellow
)
"""Okabe-Ito minus black, in the order lines get them."""

MEAN_COLOR: RGB = (128, 128, 128)
"""A mean over lines: grey, contrast about 4:1 on white and 5:1 on black."""
RANGE_COLOR: RGB = (85, 85, 85)
"""The min and max over runs, thin and darker than the mean, so that the three grey swatches of a plot legend are
told apart (in one grey they read as three copies of one line)."""


def line_color(k: int) -> RGB:
    """The colour of line k (from 0); the palette repeats past its seven colours."""
    return LINE_COLORS[k % len(LINE_COLORS)]


def matplotlib_color(color: RGB) -> tuple[float, float, float]:
    """An (r, g, b) of 0-255 as matplotlib takes it (0-1)."""
    return (color[0] / 255.0, color[1] / 255.0, color[2] / 255.0)
