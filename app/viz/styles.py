"""The one source of the colours and marker styles of every output: the Rerun recording, the report's PNGs and
the event texts.

One colour per target, the same in every task: the paper's two-target convention (Section II-B) is A = left =
red LED, B = right = green LED, so a target named by a direction takes the colour of that direction wherever it
appears ("left" / "deg180" red, "right" / "deg000" green, center-out's other directions the colours after them);
targets without a direction name (a replayed recording) take red, green, then the rest in order. Every colour is
of middle lightness so that it reads on the viewer's dark and light themes alike.

Marker styles follow the paper's Fig. 3 (red stars = missed A trials, green dots = missed B trials) and extend it:
states of successful trials are outlined discs in their target's colour; with more than two targets every miss is
a cross in its target's colour; a ring outside a failure's marker, with a
glyph, says whom its causal attribution blames (lime U = the user, magenta D = the decoder, light grey ? =
undetermined: ``VERDICTS``); a black centre dot marks a ground-truth lapse; the current trial is a black-and-white
ring.
"""

from __future__ import annotations

import colorsys
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.experiment.verdicts import GLYPHS

RGB = tuple[int, int, int]
RGBA = tuple[int, int, int, int]

# Okabe & Ito's colour-blind-safe palette (https://jfly.uni-koeln.de/color/), by name: the targets' colours and the
# lines of runs and conditions are drawn from it, here only.
ORANGE: RGB = (230, 159, 0)
SKY_BLUE: RGB = (86, 180, 233)
BLUISH_GREEN: RGB = (0, 158, 115)
YELLOW: RGB = (240, 228, 66)
BLUE: RGB = (0, 114, 178)
VERMILLION: RGB = (213, 94, 0)
REDDISH_PURPLE: RGB = (204, 121, 167)

RED: RGB = VERMILLION
"""Target A, left: the red LED (Okabe-Ito vermillion)."""
GREEN: RGB = BLUISH_GREEN
"""Target B, right: the green LED (Okabe-Ito bluish green)."""
_OTHERS: tuple[RGB, ...] = (
    SKY_BLUE,
    ORANGE,
    BLUE,
    REDDISH_PURPLE,
    YELLOW,
    (153, 153, 153),  # grey (Okabe-Ito's black, which vanishes on the dark theme, as grey 60%)
)
"""Colours of targets beyond A and B, in order (center-out: counter-clockwise from the right, skipping left): with
red and green, the 8 colours of Okabe & Ito's colour-blind-safe palette (https://jfly.uni-koeln.de/color/), black
replaced by grey. Beyond 8 targets, evenly spread hues follow."""

_DIRECTION_COLOR = {"left": RED, "right": GREEN}

LINE_COLORS: tuple[RGB, ...] = (ORANGE, SKY_BLUE, BLUISH_GREEN, VERMILLION, REDDISH_PURPLE, BLUE, YELLOW)
"""Lines that stand for runs or conditions (epochs' runs, a study's conditions), in the recordings and the PNGs
alike: Okabe-Ito without its black (invisible on the dark theme), yellow last (the weakest on white)."""
MEAN_COLOR: RGB = (128, 128, 128)
"""A statistic over those lines (a mean over runs): grey, contrast about 4:1 on white and 5:1 on black."""
RANGE_COLOR: RGB = (85, 85, 85)
"""The min and max over runs, thin and darker than the mean, so that the three grey swatches of a plot legend are
told apart (in one grey they read as three copies of one line)."""


def line_color(k: int) -> RGB:
    """The colour of line k (from 0); the palette repeats past its seven colours."""
    return LINE_COLORS[k % len(LINE_COLORS)]


_DEGREES = re.compile(r"^deg(\d{3})$")

USER: RGB = (160, 240, 0)
"""A failure the attribution blames on the user: a lime ring and a "U" glyph (no target is lime; it reads on the
viewer's dark theme and, outlined, on the report's white)."""
DECODER: RGB = (255, 0, 255)
"""A failure the attribution blames on the decoder: a magenta ring and a "D" glyph (no target is magenta; the glyph
tells it from reddish purple where colour vision does not)."""
UNCERTAIN: RGB = (215, 215, 215)
"""A failure whose attribution is undetermined: a light grey ring and a "?" glyph. Light, not dark: a dark grey
(110) ring and glyph all but vanished on the dark theme's planes and label chips; 215 stays clear of the 8th
target's grey (153) and, over the ring's dark outline, reads on a light background too."""
OUTLINE: RGB = (15, 15, 15)
"""Outline of the state discs and of the current-trial ring (reads on every target colour and on the images)."""
STATE_OUTLINE: RGB = (235, 235, 235)
"""Outline of the successful states' discs: light, so that a state reads on its own target's region of the policy
partition (its colour at 45% opacity over the dark background, where a dark outline vanished) as on the Q images."""
HIGHLIGHT: RGB = (255, 255, 255)
"""Inner ring of the current trial; contour lines on the Q images."""
FAILED_PATH: RGB = (128, 128, 128)
"""The end effector's path on a failed trial."""

DECODER_COLORS: dict[str, RGB] = {
    "qktd": (225, 90, 160),  # pink: the paper's decoder
    "linear": (40, 160, 220),
    "mlp": (235, 150, 20),
    "supervised": (150, 150, 150),  # grey: the supervised reference, not a reinforcement learner
    "other": (165, 95, 215),
}
"""One colour per decoder where decoders are overlaid (``rlbmi compare``), of middle lightness (dark and light
themes)."""

# Series (Fig. 2): every one of middle lightness, distinct from the target colours where they share a view.
SUCCESS_INDEX: RGB = (0, 160, 230)
"""The success index points (+1 reached, -1 missed)."""
SUCCESS_RATE: RGB = (230, 70, 170)
"""The running success rate line."""
RECORDED_OUTCOME: RGB = (150, 150, 150)
"""A replay's recorded outcome (+1 / -1) beside the replayed one."""
TD_ERROR: RGB = (110, 110, 230)
KERNEL_SIZE: RGB = (165, 95, 215)
DICTIONARY_SIZE: RGB = (190, 130, 50)
SEPARABILITY: RGB = ORANGE
"""The subject's separability series (orange)."""
DECODER_SUCCESS: RGB = SKY_BLUE
"""The decoder's success on the trials not blamed on the user (sky blue)."""
MOVING: RGB = YELLOW
"""A moving average drawn beside its raw series (yellow)."""
Q_DECODED: RGB = SKY_BLUE
"""More than two actions: Q of the decoded action."""
Q_BEST_OTHER: RGB = ORANGE
"""More than two actions: the best Q among the other actions."""
EVENT: RGB = (235, 150, 20)
"""Session events (a reorganization) marked on the series."""

LED_OFF_BRIGHTNESS = 0.22
"""An LED that is off: its colour at this brightness."""


@dataclass(frozen=True)
class MarkerStyle:
    """How one kind of marker is drawn: its shape, its size in UI points (a radius) and its description."""

    shape: str
    """"disc", "star", "dot", "cross", "ring", "centre-dot"."""
    size_points: float
    """Radius (disc, dot, ring) or half-width (star, cross) in UI points."""
    description: str
    """What it marks, as the legend and the About text say it."""
    matplotlib_marker: str
    """The matplotlib marker of the same shape (report PNGs)."""


STATE = MarkerStyle("disc", 3.0, "a state of a successful trial, in its target's colour, outlined", "o")
MISSED_A = MarkerStyle("star", 9.0, "a missed A trial (the paper's red star)", "*")
MISSED_B = MarkerStyle("dot", 5.0, "a missed B trial (the paper's green dot)", "o")
MISSED_OTHER = MarkerStyle("cross", 5.0, "a missed trial, in its target's colour (more than two targets)", "X")
ATTRIBUTION = MarkerStyle("ring", 9.0, "who failed (causal): a ring outside the marker and a U / D / ? glyph", "o")
LAPSE = MarkerStyle("centre-dot", 1.6, "a ground-truth lapse of the simulated subject", ".")
CURRENT = MarkerStyle("ring", 11.0, "the selected trial", "o")


def _star_outline() -> np.ndarray:
    angles = math.pi / 2 + np.arange(11) * math.pi / 5  # the first point straight up, then every 36 degrees
    radii = np.where(np.arange(11) % 2 == 0, 1.0, 0.45)  # outer points and inner corners alternate
    # Image coordinates: y points down, so "up" is -y.
    outline = np.stack([np.cos(angles) * radii, -np.sin(angles) * radii], axis=1)
    outline.setflags(write=False)
    return outline


STAR_OUTLINE = _star_outline()
"""(11, 2) the closed outline of the ``MISSED_A`` star of radius 1 around the origin, in image coordinates (y
down), its top point up on screen: a Rerun view draws it as ``LineStrips2D`` scaled and moved to a state."""

CROSS = np.array([[[-1.0, -1.0], [1.0, 1.0]], [[-1.0, 1.0], [1.0, -1.0]]])
"""(2, 2, 2) the two strokes of the ``MISSED_OTHER`` cross of half-width 1 around the origin."""
CROSS.setflags(write=False)

RING = np.stack([np.cos(np.linspace(0.0, 2.0 * math.pi, 25)), np.sin(np.linspace(0.0, 2.0 * math.pi, 25))], axis=1)
"""(25, 2) the closed outline of the ``CURRENT`` ring (and the legend's lapse ring) of radius 1."""
RING.setflags(write=False)


def target_colors(action_names: Sequence[str]) -> tuple[RGB, ...]:
    """One colour per target (target k is reached by action k), the same for the same direction in every task."""
    n = len(action_names)
    colors: list[RGB | None] = [None] * n
    for k, name in enumerate(action_names):
        colors[k] = _direction_color(str(name))
    if not any(colors):  # no direction names (a replay): A red, B green, then the others in order
        colors = [RED, GREEN][:n] + [None] * max(0, n - 2)
    free = iter(_palette(n))
    used = {c for c in colors if c is not None}
    for k in range(n):
        if colors[k] is None:
            color = next(free)
            while color in used:
                color = next(free)
            colors[k] = color
            used.add(color)
    return tuple(c for c in colors if c is not None)


def _direction_color(name: str) -> RGB | None:
    if name in _DIRECTION_COLOR:
        return _DIRECTION_COLOR[name]
    match = _DEGREES.match(name)
    if match is not None:
        return {0: GREEN, 180: RED}.get(int(match.group(1)))
    return None


def _palette(n: int):
    """The colours after red and green: the fixed ones, then evenly spread hues (any number of targets)."""
    yield from _OTHERS
    k = 0
    while True:  # golden-ratio hues: distinct for any count, middle lightness
        hue = (0.13 + k * 0.618034) % 1.0
        r, g, b = colorsys.hls_to_rgb(hue, 0.5, 0.65)
        yield (int(r * 255), int(g * 255), int(b * 255))
        k += 1


def dimmed(color: RGB, brightness: float) -> RGB:
    """``color`` at ``brightness`` in [0, 1] (an LED that is off)."""
    return (int(color[0] * brightness), int(color[1] * brightness), int(color[2] * brightness))


def with_alpha(color: RGB, alpha: int) -> RGBA:
    return (color[0], color[1], color[2], alpha)


def hex_color(color: RGB) -> str:
    """``#rrggbb`` for matplotlib."""
    return "#{:02x}{:02x}{:02x}".format(*color)


@dataclass(frozen=True)
class VerdictStyle:
    """How one attribution verdict is drawn on the planes: a ring outside every marker and a glyph beside it."""

    word: str
    """The verdict: "user", "decoder" or "undetermined"."""
    color: RGB
    """The ring's and the glyph's colour: none of the target colours."""
    glyph: str
    """The letter drawn at the ring's upper right."""
    meaning: str
    """What it says, as the legend and the About text write it."""


VERDICTS: dict[str, VerdictStyle] = {
    "user": VerdictStyle("user", USER, GLYPHS["user"], "failed: the user's (not separable)"),
    "decoder": VerdictStyle("decoder", DECODER, GLYPHS["decoder"], "failed: the decoder's"),
    "undetermined": VerdictStyle("undetermined", UNCERTAIN, GLYPHS["undetermined"], "failed: undetermined"),
}
"""The one mapping from an attribution verdict to its drawing (the recording's planes, its legend and guide)."""


def verdict_style(word: str) -> VerdictStyle:
    """The drawing of verdict ``word`` ("user", "decoder", "undetermined")."""
    return VERDICTS[str(word)]


def verdict_color(word: str) -> RGB:
    """The colour of verdict ``word``, for outputs that draw only its colour (the report's PNGs)."""
    return verdict_style(word).color


def color_name(color: RGB) -> str:
    """A word for a target colour, for the event texts ("LED on (red)")."""
    names = {
        RED: "red",
        GREEN: "green",
        _OTHERS[0]: "sky blue",
        _OTHERS[1]: "orange",
        _OTHERS[2]: "blue",
        _OTHERS[3]: "purple",
        _OTHERS[4]: "yellow",
        _OTHERS[5]: "grey",
    }
    return names.get(tuple(color), "#{:02x}{:02x}{:02x}".format(*color))


def uses_paper_markers(n_targets: int) -> bool:
    """The paper's red stars and green dots for two targets; crosses in the target's colour beyond."""
    return n_targets <= 2


LABEL: RGB = (175, 175, 175)
"""Text of the legend's and the scales' labels: a grey that reads on both themes."""


MAX_CLASS_ID = 65535
"""Class ids are uint16: a policy of more actions cannot be drawn (refused up front)."""


def check_action_count(n_actions: int) -> None:
    """Refuse a policy whose class ids would not fit (uint16 class ids, class 0 the background)."""
    if n_actions + 1 > MAX_CLASS_ID:
        raise ValueError(f"{n_actions} targets: the policy view draws at most {MAX_CLASS_ID - 1} (uint16 class ids)")
