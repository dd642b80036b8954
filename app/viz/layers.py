"""The table of layers of a Fig. 3 plane: one row per kind of mark, from which the frame logging, the Legend view,
the About text's reading guide and the plane views' contents are all generated.

A ``Layer`` names its entity path under the plane's root (``projection`` in a session, ``decoders/<decoder>`` in
``rlbmi compare``), the views that show it, its archetype builder (the trial's ``PlaneMarks`` to what is logged),
its legend swatch and text, and its sentence of the reading guide. Adding a view of the planes is adding a row to
``PLANE_LAYERS``: the recorder logs it at every frame, the legend draws it, the guide explains it and the blueprint
puts it in its views.

Coordinates are image pixels (row 0 at the top, the plane's largest y); ``Plane`` converts.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from app.analysis.projection import AnalysisFrame, axis_ticks
from app.experiment.verdicts import UNDETERMINED_RULE
from app.viz import styles
from app.viz.paths import part

COLORBAR_STEPS = 64
FADE_AFTER_TRIALS = 100
"""Failures older than this many trials fade (down to ``FADE_FLOOR`` opacity), so that hundreds of old crosses do
not bury the states of successful trials: the recent ones, which the decoder is learning from, stay opaque."""
FADE_FLOOR = 40
GLYPHS_SHOWN = 8
"""The attribution's glyphs (U / D / ?) are drawn beside the most recent this many failures only; every failure has
its ring. Hundreds of glyph labels would bury the plane."""


@dataclass(frozen=True)
class Plane:
    """A frame's grid as an image: its size in pixels and the plane's extent it covers."""

    gx: int
    gy: int
    extent: tuple[float, float, float, float]
    """(x0, x1, y0, y1) of the grid's nodes on the plane."""

    @classmethod
    def of(cls, frame: AnalysisFrame) -> Plane:
        gy, gx = frame.policy.shape
        return cls(gx, gy, tuple(float(v) for v in frame.extent))

    @property
    def u(self) -> float:
        """The unit of the geometry around the image, in pixels: in proportion to the grid."""
        return max(self.gx, self.gy) / 128.0

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        """Plane coordinates (n, 2) as image pixel coordinates (n, 2)."""
        x0, x1, y0, y1 = self.extent
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        px = (points[:, 0] - x0) / (x1 - x0) * (self.gx - 1) + 0.5
        py = (y1 - points[:, 1]) / (y1 - y0) * (self.gy - 1) + 0.5  # image row 0 is the top: the largest y
        return np.stack([px, py], axis=1)


def q_range(q_images: np.ndarray) -> tuple[float, float]:
    """The Q scale shared by every action's image at a trial (widened when the images are flat)."""
    lo, hi = float(q_images.min()), float(q_images.max())
    if hi <= lo:
        lo, hi = lo - 1.0, hi + 1.0
    return lo, hi


def plane_agreement(frame: AnalysisFrame) -> float | None:
    """The share of the drawn states whose policy region equals the decoder's own greedy action there
    (``AnalysisFrame.agreement``; None while the plane cannot be drawn)."""
    value = float(frame.agreement)
    return value if math.isfinite(value) else None


def nice_ticks(lo: float, hi: float, *, n: int = 4) -> np.ndarray:
    """Round tick values inside [lo, hi]: ``axis_ticks``, the helper the report's PNGs use too."""
    return axis_ticks(lo, hi, n_ticks=n)[0]


@dataclass(frozen=True)
class Verdicts:
    """Who failed each drawn state's trial: a verdict word per state ("" on a success)."""

    words: np.ndarray
    """(t,) str: "user", "decoder", "undetermined" or "" (a success)."""


@dataclass(frozen=True)
class PlaneMarks:
    """Everything a plane's layers draw at one trial."""

    frame: AnalysisFrame
    plane: Plane
    pixels: np.ndarray
    """(t, 2) the states' image pixel coordinates, in trial order."""
    colors: tuple[styles.RGB, ...]
    """One colour per target."""
    lo: float
    hi: float
    """The shared Q scale."""
    trial: int
    verdicts: Verdicts | None = None
    lapses: np.ndarray | None = None
    """(t,) bool ground-truth lapses, None without ground truth."""


@dataclass(frozen=True)
class LegendContext:
    """What a legend swatch and text depend on."""

    target_labels: tuple[str, ...]
    action_names: tuple[str, ...]
    colors: tuple[styles.RGB, ...]
    projection: str = "pca"
    held_out: bool = False
    """The planes also show held-out trials (a multi-epoch replay with a test split)."""

    @property
    def paper(self) -> bool:
        return styles.uses_paper_markers(len(self.action_names))


Draw = Callable[[PlaneMarks, int], Any]
"""A frame's archetype builder: (marks, action index; 0 for a layer not per action) to what is logged."""
Swatch = Callable[[np.ndarray, LegendContext], Any]
"""A legend swatch builder: the cells' positions (k, 2) in legend units to what is drawn there (an archetype, or a
list of them, each logged as its own child entity)."""


@dataclass(frozen=True)
class Layer:
    """One kind of mark of the planes."""

    path: str
    """Entity path under the plane's root; ``{action}`` is replaced by each action's escaped name."""
    views: str
    """Which plane views show it: "all", "q" (each action's Q view) or "policy"."""
    draw: Draw | None
    """The frame's archetype (None: logged elsewhere, e.g. once statically)."""
    guide: str | Callable[[LegendContext], str] = ""
    """Its sentence in the About text's reading guide."""
    legend: Callable[[LegendContext], tuple[str, ...]] | None = None
    """The legend's texts (one cell each), None when it has no legend row."""
    swatch: Swatch | None = None
    when: Callable[[LegendContext], bool] = field(default=lambda ctx: True)
    """Whether the layer exists for this session (e.g. the paper's star only with two targets)."""

    @property
    def per_action(self) -> bool:
        return "{action}" in self.path

    def paths(self, ctx: LegendContext) -> list[str]:
        if not self.per_action:
            return [self.path]
        return [self.path.format(action=part(name)) for name in ctx.action_names]


# ------------------------------------------------------------------ builders of the frame's archetypes
def _q_image(m: PlaneMarks, k: int) -> Any:
    image = np.ascontiguousarray(m.frame.q_images[k][::-1], dtype=np.float32)
    return rr.DepthImage(image, meter=1.0, colormap="viridis", depth_range=[m.lo, m.hi], draw_order=0.0)


def _q_contours(m: PlaneMarks, k: int) -> Any:
    lines = [line for line in m.frame.contours[k] if len(line.points) > 1]
    return rr.LineStrips2D(
        [m.plane.to_pixels(line.points) for line in lines], colors=[(255, 255, 255, 200)], radii=[-0.75], draw_order=1.0
    )


def _label_points(points: Sequence[Sequence[float]], texts: Sequence[str], color: styles.RGB) -> Any:
    return rr.Points2D(points, radii=[0.0], labels=list(texts), show_labels=True, colors=[color])


def _colorbar_ticks(m: PlaneMarks, k: int) -> Any:
    gx, gy, u = m.plane.gx, m.plane.gy, m.plane.u
    ticks = nice_ticks(m.lo, m.hi)
    heights = (m.hi - ticks) / (m.hi - m.lo) * gy
    return rr.LineStrips2D(
        [[[gx + 7.0 * u, y], [gx + 9.0 * u, y]] for y in heights], colors=[styles.LABEL], radii=[-1.0], draw_order=1.0
    )


def _colorbar_values(m: PlaneMarks, k: int) -> Any:
    gx, gy, u = m.plane.gx, m.plane.gy, m.plane.u
    ticks = nice_ticks(m.lo, m.hi)
    heights = (m.hi - ticks) / (m.hi - m.lo) * gy
    texts = [f"{t:g}" for t in ticks]
    return _label_points([[gx + 14.0 * u, y - 1.5 * u] for y in heights], texts, styles.LABEL)


def _policy(m: PlaneMarks, k: int) -> Any:
    classes = policy_classes(m.frame.policy, m.frame.n_actions)
    return rr.SegmentationImage(classes, opacity=0.45, draw_order=0.0)


def policy_classes(policy: np.ndarray, n_actions: int) -> np.ndarray:
    """The policy image as class ids (action + 1, 0 = background), rows flipped for a top-left image origin:
    uint8 up to 254 actions, uint16 beyond (so 256+ targets do not wrap)."""
    styles.check_action_count(n_actions)
    dtype = np.uint8 if n_actions + 1 <= 255 else np.uint16
    return np.ascontiguousarray(np.asarray(policy)[::-1] + 1, dtype=dtype)


def _axis_ticks(m: PlaneMarks, k: int) -> Any:
    x0, x1, y0, y1 = m.plane.extent
    gy, u = m.plane.gy, m.plane.u
    tx, ty = nice_ticks(x0, x1), nice_ticks(y0, y1)
    xs = m.plane.to_pixels(np.stack([tx, np.full(len(tx), y0)], axis=1))[:, 0]
    ys = m.plane.to_pixels(np.stack([np.full(len(ty), x0), ty], axis=1))[:, 1]
    strips = [[[x, gy], [x, gy + 2.0 * u]] for x in xs] + [[[0.0, y], [-2.0 * u, y]] for y in ys]
    return rr.LineStrips2D(strips, colors=[styles.LABEL], radii=[-1.0], draw_order=1.0)


def _axis_values(m: PlaneMarks, k: int) -> Any:
    x0, x1, y0, y1 = m.plane.extent
    gy, u = m.plane.gy, m.plane.u
    (tx, x_texts), (ty, y_texts) = axis_ticks(x0, x1, n_ticks=4), axis_ticks(y0, y1, n_ticks=4)
    xs = m.plane.to_pixels(np.stack([tx, np.full(len(tx), y0)], axis=1))[:, 0]
    ys = m.plane.to_pixels(np.stack([np.full(len(ty), x0), ty], axis=1))[:, 1]
    points = [[x, gy + 2.5 * u] for x in xs] + [[-7.0 * u, y - 1.5 * u] for y in ys]
    return _label_points(points, [*x_texts, *y_texts], styles.LABEL)


def _axis_names(m: PlaneMarks, k: int) -> Any:
    gx, gy, u = m.plane.gx, m.plane.gy, m.plane.u
    names = m.frame.axis_labels
    # x's name centred below its tick values; y's name centred above the image (a label is drawn centred on its
    # point and keeps its size in points, so a name left of a small view's image would run out of the view).
    return _label_points([[gx / 2.0, gy + 12.0 * u], [gx / 2.0, -7.0 * u]], names, styles.HIGHLIGHT)


def _title(m: PlaneMarks, k: int) -> Any:
    agreement = plane_agreement(m.frame)
    if agreement is None:
        return rr.Clear(recursive=False)
    text = f"agreement {agreement:.2f}"
    # Above y's name (at -7) by more than a label's height in a small view (compare's 2 x 6 grid: at -16 they touched).
    return _label_points([[m.plane.gx / 2.0, -20.0 * m.plane.u]], [text], styles.HIGHLIGHT)


def _state_radius(m: PlaneMarks) -> float:
    return styles.STATE.size_points * (1.0 if len(m.pixels) <= 200 else 0.75)


def _states_outline(m: PlaneMarks, k: int) -> Any:
    ok = m.frame.success
    return rr.Points2D(m.pixels[ok], radii=[-(_state_radius(m) + 1.2)], colors=[styles.STATE_OUTLINE], draw_order=3.2)


def _states_fill(m: PlaneMarks, k: int) -> Any:
    ok = m.frame.success
    return rr.Points2D(
        m.pixels[ok], class_ids=m.frame.targets[ok] + 1, radii=[-_state_radius(m)], draw_order=3.3, show_labels=False
    )


def _ages_alpha(m: PlaneMarks, chosen: np.ndarray, *, floor: int = FADE_FLOOR) -> np.ndarray:
    """Opacity of the chosen states' failure marks: opaque for the last ``FADE_AFTER_TRIALS``, fading before down
    to ``floor``."""
    age = len(m.pixels) - 1 - chosen
    fade = 255.0 - (age - FADE_AFTER_TRIALS).clip(0) * (255.0 - floor) / max(FADE_AFTER_TRIALS, 1)
    return fade.clip(floor, 255).astype(np.uint8)


def _missed_a(m: PlaneMarks, k: int) -> Any:
    missed = m.pixels[~m.frame.success & (m.frame.targets == 0)]
    # One (n, points, 2) array per batch: Rerun converts it in one go (a list of strips costs ~0.1 ms each).
    stars = missed[:, None, :] + styles.STAR_OUTLINE[None] * 3.2 * m.plane.u
    return rr.LineStrips2D(
        np.concatenate([stars, stars]),
        colors=[styles.OUTLINE] * len(stars) + [m.colors[0]] * len(stars),
        radii=[-2.6] * len(stars) + [-1.3] * len(stars),
        draw_order=3.0,
    )


def _missed_b_outline(m: PlaneMarks, k: int) -> Any:
    missed = m.pixels[~m.frame.success & (m.frame.targets == 1)]
    return rr.Points2D(missed, radii=[-(styles.MISSED_B.size_points + 1.2)], colors=[styles.OUTLINE], draw_order=3.0)


def _missed_b_fill(m: PlaneMarks, k: int) -> Any:
    missed = m.pixels[~m.frame.success & (m.frame.targets == 1)]
    color = m.colors[-1 if len(m.colors) < 2 else 1]
    return rr.Points2D(missed, radii=[-styles.MISSED_B.size_points], colors=[color], draw_order=3.1)


def _missed_crosses(m: PlaneMarks, k: int) -> Any:
    chosen = np.flatnonzero(~m.frame.success)
    crosses = (m.pixels[chosen][:, None, None, :] + styles.CROSS[None] * 2.2 * m.plane.u).reshape(-1, 2, 2)
    alpha = _ages_alpha(m, chosen).repeat(len(styles.CROSS))
    palette = np.asarray(m.colors, dtype=np.uint8)[m.frame.targets[chosen]].repeat(len(styles.CROSS), axis=0)
    fill = np.concatenate([palette, alpha[:, None]], axis=1)
    outline = np.concatenate([np.broadcast_to(np.asarray(styles.OUTLINE, np.uint8), palette.shape), alpha[:, None]], 1)
    return rr.LineStrips2D(
        np.concatenate([crosses, crosses]),
        colors=np.concatenate([outline, fill]),
        radii=np.repeat(np.array([-2.2, -1.1], dtype=np.float32), len(crosses)),
        draw_order=3.0,
    )


def _judged(m: PlaneMarks) -> tuple[np.ndarray, list[styles.VerdictStyle]]:
    if m.verdicts is None or len(m.verdicts.words) != len(m.pixels):
        return np.zeros(0, dtype=np.int64), []
    chosen = np.flatnonzero(m.verdicts.words != "")
    return chosen, [styles.verdict_style(str(m.verdicts.words[i])) for i in chosen]


_RING_RADIUS = 3.4
"""The attribution ring's radius in grid pixels at a 128 grid: just outside the star, dot and cross."""


def _attribution_rings(m: PlaneMarks, k: int) -> Any:
    chosen, drawn = _judged(m)
    # Rings fade out entirely (the failure's own cross stays, faded): at 400-800 trials and 150-250 failures, rings
    # kept at the crosses' floor covered the 8-target policy plane with a lime and magenta haze. Who failed over
    # the whole session is the "Failures so far" series.
    alpha = _ages_alpha(m, chosen, floor=0)
    keep = alpha > 0
    chosen, drawn, alpha = chosen[keep], [d for d, kept in zip(drawn, keep, strict=True) if kept], alpha[keep, None]
    rings = m.pixels[chosen][:, None, :] + styles.RING[None] * _RING_RADIUS * m.plane.u
    color = np.array([d.color for d in drawn], dtype=np.uint8).reshape(-1, 3)
    outline = np.broadcast_to(np.asarray(styles.OUTLINE, dtype=np.uint8), color.shape)
    return rr.LineStrips2D(
        np.concatenate([rings, rings]).reshape(-1, len(styles.RING), 2),
        colors=np.concatenate([np.concatenate([outline, alpha], 1), np.concatenate([color, alpha], 1)]),
        radii=[-1.7] * len(drawn) + [-0.85] * len(drawn),
        draw_order=3.15,  # above every failure's own mark; the successful states (3.2) above it, never buried
    )


def _attribution_glyphs(m: PlaneMarks, k: int) -> Any:
    chosen, drawn = _judged(m)
    chosen, drawn = chosen[-GLYPHS_SHOWN:], drawn[-GLYPHS_SHOWN:]
    offset = np.array([1.0, -1.0]) * _RING_RADIUS * m.plane.u
    return rr.Points2D(
        m.pixels[chosen] + offset,
        radii=[0.0],
        labels=[d.glyph for d in drawn],
        colors=[d.color for d in drawn],
        show_labels=True,
        draw_order=3.7,
    )


def _lapses(m: PlaneMarks, k: int) -> Any:
    if m.lapses is None or len(m.lapses) < len(m.pixels):
        return rr.Clear(recursive=False)
    lapsed = np.asarray(m.lapses[: len(m.pixels)], dtype=bool)
    return rr.Points2D(m.pixels[lapsed], radii=[-styles.LAPSE.size_points], colors=[styles.OUTLINE], draw_order=3.5)


_CURRENT_RADIUS = 6.0
"""The selected trial's ring radius in grid pixels at a 128 grid."""


def _current(m: PlaneMarks, k: int) -> Any:
    ring = m.pixels[-1] + styles.RING * _CURRENT_RADIUS * m.plane.u
    return rr.LineStrips2D([ring, ring], colors=[styles.OUTLINE, styles.HIGHLIGHT], radii=[-2.4, -1.1], draw_order=4.0)


def _current_label(m: PlaneMarks, k: int) -> Any:
    # Below the ring, on the policy view only: in a grid of 4-8 small Q maps the same label, 8 times over, covered
    # the states around the selected one.
    at = m.pixels[-1] + np.array([0.0, _CURRENT_RADIUS * m.plane.u])
    return rr.Points2D([at], radii=[0.0], labels=[f"trial {m.trial}"], show_labels=True, colors=[styles.HIGHLIGHT])


# ------------------------------------------------------------------ legend swatches
def _swatch_states(at: np.ndarray, ctx: LegendContext) -> Any:
    return rr.Points2D(at, radii=[-(styles.STATE.size_points + 1.5)], colors=ctx.colors, draw_order=2.0)


def _swatch_star(at: np.ndarray, ctx: LegendContext) -> Any:
    return rr.LineStrips2D([at[0] + styles.STAR_OUTLINE * 0.32], colors=[ctx.colors[0]], radii=[-1.5])


def _swatch_dot(at: np.ndarray, ctx: LegendContext) -> Any:
    color = ctx.colors[-1 if len(ctx.colors) < 2 else 1]
    return rr.Points2D(at, radii=[-styles.MISSED_B.size_points], colors=[color])


def _swatch_cross(at: np.ndarray, ctx: LegendContext) -> Any:
    return rr.LineStrips2D(at[0] + styles.CROSS * 0.25, colors=[ctx.colors[0]], radii=[-1.5])


_VERDICT_ORDER = ("user", "decoder", "undetermined")


def _swatch_rings(at: np.ndarray, ctx: LegendContext) -> list[Any]:
    drawn = [styles.verdict_style(w) for w in _VERDICT_ORDER]
    rings = [p + styles.RING * 0.3 for p in at]
    return [
        rr.LineStrips2D(rings, colors=[d.color for d in drawn], radii=[-1.4]),
        rr.Points2D(
            at + np.array([0.0, -0.45]),
            radii=[0.0],
            labels=[d.glyph for d in drawn],
            colors=[d.color for d in drawn],
            show_labels=True,
        ),
    ]


def _swatch_lapse(at: np.ndarray, ctx: LegendContext) -> list[Any]:
    # The dark dot on a light disc, so that it reads on the legend's dark background as on a marker.
    return [
        rr.Points2D(at, radii=[-styles.LAPSE.size_points * 3.0], colors=[styles.LABEL], draw_order=1.0),
        rr.Points2D(at, radii=[-styles.LAPSE.size_points * 1.5], colors=[styles.OUTLINE], draw_order=2.0),
    ]


def _swatch_heldout(at: np.ndarray, ctx: LegendContext) -> Any:
    return rr.Boxes2D(centers=at, half_sizes=[[0.3, 0.3]] * len(at), colors=[styles.LABEL], radii=[-1.2])


def _swatch_current(at: np.ndarray, ctx: LegendContext) -> Any:
    ring = at[0] + styles.RING * 0.3
    return rr.LineStrips2D([ring, ring], colors=[styles.OUTLINE, styles.HIGHLIGHT], radii=[-2.5, -1.2])


def _target_texts(ctx: LegendContext) -> tuple[str, ...]:
    return tuple(
        label if label == name else f"{label} ({name})"
        for label, name in zip(ctx.target_labels, ctx.action_names, strict=False)
    )


def _missed_text(ctx: LegendContext) -> str:
    if ctx.paper and len(ctx.target_labels) >= 2:
        return (
            f"**stars** are missed {ctx.target_labels[0]} trials and **filled dots** missed {ctx.target_labels[1]} "
            "trials (the paper's red stars and green dots)"
        )
    return (
        "**crosses** in a target's colour are its missed trials, outlined; crosses older than "
        f"{FADE_AFTER_TRIALS} trials fade, and the successful states are drawn above them, so that neither buries "
        "the other"
    )


def _guide_states(ctx: LegendContext) -> str:
    states = "outlined discs are the states of successful trials, by target"
    return f"**Markers** on every plane: {states}; {_missed_text(ctx)}."


def _guide_rings(ctx: LegendContext) -> str:
    parts = ", ".join(f"{styles.verdict_style(w).glyph} = {styles.verdict_style(w).meaning}" for w in _VERDICT_ORDER)
    return (
        "On the policy view, a **ring outside a failure's marker and its glyph**, drawn above every failure's mark "
        f"(the states of successful trials above them; rings older than {FADE_AFTER_TRIALS} trials fade out over "
        f"the next {FADE_AFTER_TRIALS}), say whom the causal "
        f"attribution (data up to that trial) blames: {parts}. Their colours (lime, magenta, light grey) are no "
        f"target's; the glyphs are on the last {GLYPHS_SHOWN} failures; {UNDETERMINED_RULE}."
    )


def _is_paper(ctx: LegendContext) -> bool:
    return ctx.paper


def _is_crosses(ctx: LegendContext) -> bool:
    return not ctx.paper


PLANE_LAYERS: tuple[Layer, ...] = (
    Layer(
        "q/{action}/image",
        "q",
        _q_image,
        guide="**Q per action** (Fig. 3, all actions side by side): the decoder after its update at the selected "
        "trial, on a grid of the plane, through pre-images x = mean + W y (eq. 4); colour = Q, on the scale at the "
        "right, shared by every action at this trial.",
    ),
    Layer("q/{action}/contours", "q", _q_contours, guide="White lines are Q's contours."),
    Layer("colorbar/bar", "q", None, guide="The colour bar's ticks are Q values."),
    Layer("colorbar/ticks", "q", _colorbar_ticks),
    Layer("colorbar/values", "q", _colorbar_values),
    Layer(
        "policy",
        "policy",
        _policy,
        guide="**Policy** (Fig. 3): argmax over actions, each region in its action's colour.",
    ),
    Layer(
        "axes/names",
        "all",
        _axis_names,
        guide="The axes are named with the share of the states' variance they hold, their ticks in plane units.",
    ),
    Layer("axes/ticks", "all", _axis_ticks),
    Layer("axes/values", "all", _axis_values),
    Layer(
        "title",
        "policy",
        _title,
        guide="The policy's title gives the plane's **agreement**: the share of the drawn states whose region is "
        "the decoder's own greedy action on that state (also the `agreement` series).",
    ),
    Layer(
        "states/outline",
        "all",
        _states_outline,
        guide=_guide_states,
        legend=_target_texts,
        swatch=_swatch_states,
    ),
    Layer("states/fill", "all", _states_fill),
    Layer(
        "states/heldout",
        "all",
        None,  # logged by the epochs recording at each epoch's end (``app.viz.epochs``), not per frame
        guide="**Hollow squares** in a target's colour are the held-out trials' states (never learned from).",
        legend=lambda ctx: ("held-out trial (hollow square)",),
        swatch=_swatch_heldout,
        when=lambda ctx: ctx.held_out,
    ),
    Layer(
        "failures/missed_a",
        "all",
        _missed_a,
        legend=lambda ctx: (f"missed {ctx.target_labels[0]} (star)",),
        swatch=_swatch_star,
        when=_is_paper,
    ),
    Layer("failures/missed_b/outline", "all", _missed_b_outline, when=_is_paper),
    Layer(
        "failures/missed_b/fill",
        "all",
        _missed_b_fill,
        legend=lambda ctx: (f"missed {ctx.target_labels[1] if len(ctx.target_labels) > 1 else 'B'} (dot)",),
        swatch=_swatch_dot,
        when=_is_paper,
    ),
    Layer(
        "failures/missed",
        "all",
        _missed_crosses,
        legend=lambda ctx: ("missed (cross, target's colour)",),
        swatch=_swatch_cross,
        when=_is_crosses,
    ),
    Layer(
        "attribution/rings",
        "policy",
        _attribution_rings,
        guide=_guide_rings,
        legend=lambda ctx: tuple(f"{styles.verdict_style(w).meaning}" for w in _VERDICT_ORDER),
        swatch=_swatch_rings,
    ),
    Layer("attribution/glyphs", "policy", _attribution_glyphs),
    Layer(
        "lapses",
        "all",
        _lapses,
        guide="A **black centre dot** marks a ground-truth lapse of the simulated subject.",
        legend=lambda ctx: ("lapse (ground truth, centre dot)",),
        swatch=_swatch_lapse,
    ),
    Layer(
        "current",
        "all",
        _current,
        guide="The **black-and-white ring** is the selected trial (its number below it on the policy view).",
        legend=lambda ctx: ("selected trial (ring)",),
        swatch=_swatch_current,
    ),
    Layer("labels/current", "policy", _current_label),
    Layer(
        "status",
        "all",
        None,
        guide="Until three states exist the planes say why they are empty.",
    ),
)
"""Every layer of the planes, drawn in this order (draw orders keep the rings and the selected trial on top)."""


def layers_for(ctx: LegendContext) -> list[Layer]:
    """The layers of a session with these targets and actions."""
    return [layer for layer in PLANE_LAYERS if layer.when(ctx)]


def log_plane(rec: rr.RecordingStream, root: str, marks: PlaneMarks, ctx: LegendContext) -> None:
    """Every layer's archetype of one frame, under ``root``."""
    for layer in layers_for(ctx):
        if layer.draw is None:
            continue
        if layer.per_action:
            for k, path in enumerate(layer.paths(ctx)):
                rec.log(f"{root}/{path}", layer.draw(marks, k))
        else:
            rec.log(f"{root}/{layer.path}", layer.draw(marks, 0))


def view_contents(root: str, ctx: LegendContext, *, view: str, action: int | None = None) -> list[str]:
    """The contents of one plane view ("q" of ``action``, or "policy"): its layers' entity paths."""
    contents = []
    for layer in layers_for(ctx):
        if layer.views not in ("all", view):
            continue
        if layer.per_action:
            if action is not None:
                contents.append(f"+ {root}/{layer.paths(ctx)[action]}/**")
        else:
            contents.append(f"+ {root}/{layer.path}/**")
    return contents


def guide_lines(ctx: LegendContext) -> list[str]:
    """The reading guide's sentences of the planes, one per layer that has one."""
    out = []
    for layer in layers_for(ctx):
        text = layer.guide(ctx) if callable(layer.guide) else layer.guide
        if text:
            out.append(text)
    return out


def log_colorbar(rec: rr.RecordingStream, root: str, plane: Plane) -> None:
    """The colour bar's gradient beside the Q images (once: it carries forward)."""
    gx, gy, u = plane.gx, plane.gy, plane.u
    # Depth 0 reads as "no depth": the gradient runs over (0, 1].
    gradient = np.linspace(1.0, 1.0 / COLORBAR_STEPS, COLORBAR_STEPS, dtype=np.float32)[:, None].repeat(2, 1)
    rec.log(
        f"{root}/colorbar/bar",
        rr.Transform3D(translation=[gx + 3.0 * u, 0.0, 0.0], scale=[4.0 * u / 2.0, gy / COLORBAR_STEPS, 1.0]),
    )
    rec.log(
        f"{root}/colorbar/bar/image",
        rr.DepthImage(gradient, meter=1.0, colormap="viridis", depth_range=[1.0 / COLORBAR_STEPS, 1.0], draw_order=0.0),
    )


def plane_bounds(grid_size: int) -> tuple[list[float], list[float]]:
    """The x and y ranges of a plane view: the image with room for its axes, title and colour bar."""
    u = grid_size / 128.0
    # Below: x's name (at +12) is a label of fixed point size; in a 2x2 or 4x2 grid of Q views +22 cut it in half.
    return [-16.0 * u, grid_size + 24.0 * u], [-25.0 * u, grid_size + 28.0 * u]
