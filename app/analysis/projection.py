"""The paper's Section III analysis: states, Q values and policy of the decoder seen on one plane, trial by trial.

Section III of the paper (docs/references.md) projects the states seen up to trial t,
X = [x(1), ..., x(t)]^T, on their first two principal components W (d x 2), lays an even grid Y_grid over the
plane, maps it back to the state space as pre-images x_hat = mean + W y, and evaluates the decoder after its
update at t, Q^(t)(x_hat, a), for every action: one contour plot per action, and the policy argmax_a Q^(t) as a
partition of the plane. The states are drawn by target, failed trials marked (red stars = missed A trials,
green dots = missed B trials). The conclusion allows any projection with pre-images; kernel PCA with a learned
inverse transform is the second one here, and a discriminant plane (linear discriminant analysis, supervised by
the targets) the third: a 2-D PCA of many units can fold many reach directions onto one another, the
discriminant plane is the one that separates the targets best. Its pre-images follow the same rule,
x_hat = mean + W y, with W the pseudo-inverse of the projection.

The plain pre-image lies in the plane, far from the states in the d - 2 other dimensions: with many units and
targets, argmax Q there is not what the decoder does at the states drawn on the plane (issue 23: 39% agreement on
an 8-target, 98-unit LDA plane). By default (``preimage="conditional"``) Q is corrected by the off-plane part of
the nearby states' Q (``ConditionalCorrection``), so each drawn state sits in the region of the decoder's own
action there; every frame states that share, its ``agreement`` (docs/picture.md).

An axis is always its projection's own component (x = PC 1 / LD 1), named with its share ("PC 1 (34% var)");
``AxisSigns`` fixes the signs from the states alone, so a session's frame at trial t has one orientation in the
viewer and in the report whichever other trials got frames. ``axis_ticks`` gives both the same tick values.

This module is pure numpy / scikit-learn / torch (no Rerun). ``ProjectionTracker`` is fed one trial at a time
and returns one ``AnalysisFrame`` per trial; an ``ExpandingExtent`` keeps the grid from jumping while scrubbing.

Conventions: plane coordinates are (x, y) = (first, second component). Images are indexed [row, col] =
[y index, x index]: ``q_images[a, i, j]`` is Q^(t) at the plane point (xs[j], ys[i]); row 0 is ys[0], the smallest
y, so draw them with the origin at the bottom (matplotlib ``origin="lower"``) or flip the rows for a top-left
image origin. ``extent`` is (x_min, x_max, y_min, y_max), the grid's first and last nodes.
"""

from __future__ import annotations

import enum
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from sklearn.decomposition import PCA, KernelPCA
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
from sklearn.metrics.pairwise import rbf_kernel

from app.analysis.qimage import (
    ContourLine,
    QDecoder,
    _as_numpy,
    _frozen,
    _kernel_size_of,
    contour_lines,
    grid_points,
    n_centers_of,
    policy_image,
    q_image,
    q_image_at_preimages,
)

PROJECTIONS = ("pca", "kernel_pca", "lda")
"""The projections ``ProjectionTracker`` offers: Section III's PCA, the conclusion's kernel PCA and the
discriminant plane of linear discriminant analysis (LDA, supervised by the targets)."""

AXIS_NAMES = {"pca": ("PC 1", "PC 2"), "kernel_pca": ("kernel PC 1", "kernel PC 2"), "lda": ("LD 1", "LD 2")}
"""The names of the plane's two axes under each projection."""

TARGET_A = 0
"""Target A of Section II-B: left, red LED, food shown."""
TARGET_B = 1
"""Target B of Section II-B: right, green LED, wooden bead shown."""


class Marker(enum.IntEnum):
    """How a projected state is marked (Section IV, Fig. 3): failures by the target they missed."""

    NONE = 0
    """A successful trial: no failure marker (drawn by its target only)."""
    MISSED_A = 1
    """A failed A trial: red star."""
    MISSED_B = 2
    """A failed B trial: green dot."""
    MISSED_OTHER = 3
    """A failed trial of a target beyond A and B (not in the paper): black cross."""


@dataclass(frozen=True, eq=False)
class AnalysisFrame:
    """The Section III picture at one trial: projected states, Q^(t) on a grid, contours and policy.

    Arrays are read-only. When ``ready`` is False (``status`` says why, e.g. not enough states yet) the grid,
    images and per-state arrays are empty (size 0) and ``basis`` is None. No image or coordinate is ever NaN
    (only ``kernel_size``, while the decoder's is undefined).
    """

    trial: int
    """The trial this frame shows (the decoder after its update at this trial)."""
    projection: str
    """"pca", "kernel_pca" or "lda"."""
    preimage: str
    """"conditional" or "plain": how the grid's points were mapped back to the state space (``PREIMAGES``)."""
    ready: bool
    """False while the projection cannot be formed (too few states, zero variance)."""
    status: str
    """"ok", or why the frame is not ready."""
    n_states: int
    """Number of states seen up to this trial (the rows of X)."""
    n_actions: int
    """Number of actions (output units) of the decoder."""
    n_centers: int | None
    """Number of centres in the decoder's dictionary (None: a decoder without centres)."""
    kernel_size: float
    """The decoder's kernel size h at this trial (NaN while undefined: then every Q value is 0)."""
    mean: np.ndarray
    """(d,) mean of the states seen (the plane's origin in state space)."""
    basis: np.ndarray | None
    """(d, 2) orthonormal W of PCA or LDA, column k the projection's own k-th component, signs set by
    ``AxisSigns``; None for kernel PCA (no linear basis). The plane coordinates are y = W^T (x - mean) and the
    plain pre-images x_hat = mean + W y."""
    explained_variance_ratio: np.ndarray
    """(2,) share of the states' variance along each plane axis (kernel PCA: of the centred kernel's trace)."""
    axis_shares: np.ndarray
    """(2,) the shares the axis names state: ``explained_variance_ratio`` for PCA and kernel PCA, the share of
    the between-target scatter for LDA (0 while not ready)."""
    axis_labels: tuple[str, str]
    """The axis names with their shares, e.g. ("PC 1 (34% var)", "PC 2 (12% var)"), "LD 1 (61% between-target
    var)"; the bare names while not ready. An axis is always its projection's own component, so the name is true."""
    bandwidths: np.ndarray
    """(t, 2) each state's kernel bandwidth on the plane in the conditional correction (``state_bandwidths``);
    NaN for the plain pre-image."""
    xs: np.ndarray
    """(Gx,) grid node x coordinates, increasing: the image columns."""
    ys: np.ndarray
    """(Gy,) grid node y coordinates, increasing: the image rows (row 0 = smallest y)."""
    extent: tuple[float, float, float, float]
    """(x_min, x_max, y_min, y_max) of the grid's nodes."""
    q_images: np.ndarray
    """(n_actions, Gy, Gx) float64 at [a, i, j], for the plane point y = (xs[j], ys[i]): Q^(t)(x_hat(y), a) at
    the plain pre-image x_hat, plus (conditional) the off-plane part of the nearby states' Q
    (``ConditionalCorrection``)."""
    policy: np.ndarray
    """(Gy, Gx) int64, argmax over actions of ``q_images`` (ties to the lowest action index)."""
    contours: tuple[tuple[ContourLine, ...], ...]
    """Per action, the contour lines of its Q image at the frame's levels."""
    projected_states: np.ndarray
    """(t, 2) plane coordinates of the states seen, in trial order."""
    targets: np.ndarray
    """(t,) int64 target index of each state's trial (``TARGET_A``, ``TARGET_B``)."""
    success: np.ndarray
    """(t,) bool, whether each trial reached its target."""
    markers: np.ndarray
    """(t,) int8 ``Marker`` codes."""
    greedy_actions: np.ndarray
    """(t,) int64 the decoder's own greedy action argmax_a Q^(t)(x(i), a) at each true state x(i)."""
    regions: np.ndarray
    """(t,) int64 the policy region each state is drawn in: ``policy`` at the grid node nearest its coordinates."""
    agreement: float
    """The share of the states drawn whose region is the decoder's greedy action there (``regions ==
    greedy_actions``): how far the plane's partition tells what the decoder does; NaN while not ready."""

    def ticks(
        self, *, n_ticks: int = 5
    ) -> tuple[tuple[np.ndarray, tuple[str, ...]], tuple[np.ndarray, tuple[str, ...]]]:
        """((x positions, labels), (y positions, labels)) of nice ticks over the grid (``axis_ticks``)."""
        x0, x1, y0, y1 = self.extent
        return axis_ticks(x0, x1, n_ticks=n_ticks), axis_ticks(y0, y1, n_ticks=n_ticks)


def failure_markers(targets: Any, success: Any) -> np.ndarray:
    """The paper's marker of each state (Section IV): ``Marker`` codes, int8, NONE for a successful trial."""
    targets = np.asarray(targets, dtype=np.int64)
    success = np.asarray(success, dtype=bool)
    if targets.shape != success.shape:
        raise ValueError(f"targets {targets.shape} and success {success.shape} differ in shape")
    markers = np.full(targets.shape, Marker.MISSED_OTHER, dtype=np.int8)
    markers[targets == TARGET_A] = Marker.MISSED_A
    markers[targets == TARGET_B] = Marker.MISSED_B
    markers[success] = Marker.NONE
    return markers


# --------------------------------------------------------------------------- orientation
ANCHOR_GROWTH = 1.2
"""Past ``ANCHOR_DENSE`` states, the orientation's anchor fits are at about 20% more states each time."""
ANCHOR_DENSE = 32
"""Up to this many states the orientation has an anchor fit at every number of states (small fits are cheap)."""


def anchor_sizes(first: int, t: int, *, dense: int = ANCHOR_DENSE, growth: float = ANCHOR_GROWTH) -> list[int]:
    """The numbers of states at which ``AxisSigns`` fits an anchor, up to t: every one from ``first`` to ``dense``,
    then x ``growth`` each time."""
    sizes, n = [], int(first)
    while n <= t:
        sizes.append(n)
        n = n + 1 if n < dense else max(n + 1, math.ceil(n * growth))
    return sizes


def _cube_signs(reference: np.ndarray) -> np.ndarray:
    """The first anchor's signs, from its own fit alone: each column's entries cubed sum to >= 0 (its largest
    entries are positive; smoother than scikit-learn's single largest entry, which jumps when two trade places)."""
    return np.where(np.sum(reference**3, axis=0) < 0.0, -1.0, 1.0)


class AxisSigns:
    """The signs of the plane's two axes, from anchor fits at fixed numbers of states (stateful, frame-independent).

    An axis is always its projection's own component (x = the first principal or discriminant component, never
    swapped), so its name and its share of variance stay true; only its sign is chosen here. A sign matched to
    the previous frame drawn would make the orientation depend on which trials got frames (the report's one frame
    and the recording's every k-th would disagree); a rule on one fit alone flips whenever its statistic crosses
    zero. So the signs follow a chain of anchors: fits on the first n_0, n_1, ... states (``anchor_sizes``: every
    number of states up to 32, then about 20% more each time), each anchor's signs matched to the previous
    anchor's by the sign of their overlap, the first by ``_cube_signs``; a frame of t states is matched to the last
    anchor at or before t. The anchors depend on the states only, so a session's frame at trial t has one
    orientation whichever other frames were drawn, for about 30 + log(t / 32) / log(1.2) fits per session (47 for
    800 trials, most of them on few states; those at a frame's own number of states are the frame's fit).

    The arrays compared (``reference``) are the basis W (d, 2) for PCA and LDA (overlap W_anchor^T W) or the
    projected states (n, 2) for kernel PCA (overlap on the states both share: the anchor's rows).
    """

    def __init__(self, first: int) -> None:
        self.first = int(first)
        self._anchors: list[tuple[int, np.ndarray]] = []
        self._tried = 0

    def reset(self) -> None:
        self._anchors.clear()
        self._tried = 0

    def signs(self, t: int, reference: np.ndarray, fit_prefix: Callable[[int], np.ndarray | None]) -> np.ndarray:
        """Signs (2,) of a frame of t states whose unsigned ``reference`` is given; ``fit_prefix(n)`` is the
        unsigned reference of the fit on the first n states (None where that fit is degenerate: no anchor)."""
        sizes = anchor_sizes(self.first, t)
        for n in sizes[self._tried :]:
            raw = reference if n == t else fit_prefix(n)
            if raw is not None:
                self._anchors.append((n, raw * self._match(raw, n)))
        self._tried = max(self._tried, len(sizes))
        return self._match(reference, t)

    def _match(self, raw: np.ndarray, t: int) -> np.ndarray:
        earlier = [anchor for n, anchor in self._anchors if n <= t]
        if not earlier:
            return _cube_signs(raw)
        anchor = earlier[-1]
        common = min(anchor.shape[0], raw.shape[0])
        return np.where(np.sum(anchor[:common] * raw[:common], axis=0) < 0.0, -1.0, 1.0)


class ExpandingExtent:
    """Grid bounds that only ever expand: the union of every frame's padded bounding box of the states.

    A frame's box is the projected states' bounding box padded on each side by ``margin`` times its larger
    side (so a flat, rank-1 cloud still gets a 2-D box). The extent grows when states land outside it and
    never shrinks, so the grid does not jump back and forth while scrubbing.
    """

    def __init__(self, *, margin: float = 0.15) -> None:
        if not margin > 0.0:
            raise ValueError(f"margin must be > 0, got {margin}")
        self.margin = float(margin)
        self._extent: tuple[float, float, float, float] | None = None

    def reset(self) -> None:
        self._extent = None

    @property
    def extent(self) -> tuple[float, float, float, float] | None:
        return self._extent

    def update(self, points: np.ndarray) -> tuple[float, float, float, float]:
        """Expand by the padded bounding box of ``points`` (k, 2); returns (x_min, x_max, y_min, y_max)."""
        low, high = points.min(axis=0), points.max(axis=0)
        side = float(np.max(high - low))
        pad = self.margin * side if side > 0.0 else 1.0
        box = (low[0] - pad, high[0] + pad, low[1] - pad, high[1] + pad)
        if self._extent is not None:
            old = self._extent
            box = (min(old[0], box[0]), max(old[1], box[1]), min(old[2], box[2]), max(old[3], box[3]))
        self._extent = tuple(float(v) for v in box)
        return self._extent


def grid_axes(extent: tuple[float, float, float, float], grid_size: int | tuple[int, int]) -> tuple[np.ndarray, ...]:
    """(xs, ys): evenly spaced nodes over ``extent``; ``grid_size`` is G or (Gx, Gy)."""
    gx, gy = (grid_size, grid_size) if isinstance(grid_size, int | np.integer) else grid_size
    return np.linspace(extent[0], extent[1], int(gx)), np.linspace(extent[2], extent[3], int(gy))


# --------------------------------------------------------------------------- pre-images
PREIMAGES = ("conditional", "plain")
"""How Q is read off the plane (``ProjectionTracker``'s ``preimage``): "conditional" (the default: Q at the plain
pre-image corrected by the off-plane part of the states drawn near the point, ``ConditionalCorrection``) or
"plain" (Section III: Q at the pre-image alone, x_hat = mean + W y)."""

PREIMAGE_FLOOR = math.exp(-4.5)
"""The conditional correction's zero pseudo-state weight, and the most weight a state's kernel gives its nearest
neighbour (exp(-3^2 / 2): a state's bandwidth is a third of its distance to the nearest other state)."""


def state_bandwidths(coords: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Each state's kernel bandwidth (t, 2) on the plane, a sample-point (adaptive) bandwidth ([Silverman1986] 5.3).

    In the plane coordinates scaled by their spread (sigma_k), h_i is a third of the distance from y_i to its
    nearest other state, capped by Scott's rule for the whole cloud (sigma_k n^(-1/6) in 2-D, [Scott1992]) so an
    isolated state does not reach far, and at least ``floor`` (the tracker gives half a grid cell, so that the grid
    node nearest a state gives it a weight of at least exp(-1)): at y_i every other state's weight is then at most
    ``PREIMAGE_FLOOR``, each state owns its neighbourhood. States closer than the floor share it. A flat axis
    borrows the other's spread."""
    n = coords.shape[0]
    sigma = coords.std(axis=0) if n > 1 else np.zeros(2)
    sigma = np.where(sigma > 0.0, sigma, float(sigma.max()) if sigma.max() > 0.0 else 1.0)
    scaled = coords / sigma
    nearest = cKDTree(scaled).query(scaled, k=2)[0][:, 1] if n > 1 else np.ones(1)
    reach = np.minimum(nearest / 3.0, n ** (-1.0 / 6.0))
    return np.maximum(reach[:, None] * sigma[None, :], np.asarray(floor, dtype=np.float64)[None, :])


class ConditionalCorrection:
    """The off-plane part of Q at the states near a plane point: a kernel estimate of E[Q(x, a) - Q(x_hat(y), a) | y]
    from the states drawn.

    With the states' plane coordinates y_i, their Q at the true state Q(x_i, a) and at their plain pre-image
    Q(x_hat(y_i), a) (x_hat: mean + W y for PCA and LDA, the learned inverse transform for kernel PCA), the
    conditional Q of a plane point is

        Q_c(y, a) = Q(x_hat(y), a) + sum_i K_i(y) [Q(x_i, a) - Q(x_hat(y_i), a)] / (sum_i K_i(y) + k_0),

    K_i(y) = exp(-((y_1 - y_i1)/h_i1)^2/2 - ((y_2 - y_i2)/h_i2)^2/2): the kernel regression of [Nadaraya1964] and
    [Watson1964] of the states' off-plane residual of Q, with sample-point bandwidths h_i (``state_bandwidths``).
    It reads Q off the plane as a conditional expectation given the plane point (the "M plot" of [Apley2020])
    rather than at one point of the state space. At a drawn state Q_c is the Q the decoder gives at that state
    (its neighbours weigh at most k_0), so the
    policy argmax_a Q_c shows what the decoder does at each state drawn; the pseudo-state of weight k_0
    (``PREIMAGE_FLOOR``) with a zero residual makes the correction fall smoothly to 0 away from the states, where
    Q_c is the paper's plain Q image. With the states in the plane (x_i = x_hat(y_i)) every residual is 0 and Q_c
    is the plain Q. Why this form and not a smoother one (Q at the kernel mean of the nearby states, or a Scott
    bandwidth) is measured in docs/picture.md.
    """

    def __init__(self, coords: np.ndarray, residuals: np.ndarray, bandwidths: np.ndarray) -> None:
        self.coords = np.asarray(coords, dtype=np.float64)
        self.residuals = np.asarray(residuals, dtype=np.float64)
        """(t, A) Q(x_i, a) - Q(x_hat(y_i), a)."""
        self.bandwidths = np.asarray(bandwidths, dtype=np.float64)
        """(t, 2) h_i."""

    def weights(self, points: np.ndarray) -> np.ndarray:
        """K_i(y) at plane points (k, 2): (k, t)."""
        points = np.asarray(points, dtype=np.float64)
        u = (points[:, None, :] - self.coords[None, :, :]) / self.bandwidths[None, :, :]
        return np.exp(-0.5 * np.sum(u * u, axis=2))

    def at(self, points: np.ndarray) -> np.ndarray:
        """The correction at plane points (k, 2): (k, A)."""
        weights = self.weights(points)
        return (weights @ self.residuals) / (weights.sum(axis=1, keepdims=True) + PREIMAGE_FLOOR)

    def on_grid(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """The correction on the grid (ys x xs): (A, Gy, Gx), by the kernel's separability (sum_i K_y[i, r] w_i
        K_x[i, c] = (K_y^T diag(w) K_x)[r, c]: two GEMMs for all actions, the weights' and the sums')."""
        kx = np.exp(-0.5 * ((xs[None, :] - self.coords[:, :1]) / self.bandwidths[:, :1]) ** 2)  # (t, Gx)
        ky = np.exp(-0.5 * ((ys[None, :] - self.coords[:, 1:]) / self.bandwidths[:, 1:]) ** 2)  # (t, Gy)
        total = ky.T @ kx + PREIMAGE_FLOOR
        t, n_actions = self.residuals.shape
        weighted = (self.residuals[:, :, None] * kx[:, None, :]).reshape(
            t, n_actions * xs.size
        )  # every action, one GEMM
        sums = (ky.T @ weighted).reshape(ys.size, n_actions, xs.size)
        return np.ascontiguousarray(sums.transpose(1, 0, 2)) / total[None, :, :]


# --------------------------------------------------------------------------- agreement
def state_regions(policy: np.ndarray, xs: np.ndarray, ys: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """The policy region each plane point falls in (k,): the label of its grid cell (the nearest grid node)."""
    cols = np.clip(np.rint((coords[:, 0] - xs[0]) / (xs[1] - xs[0])), 0, xs.size - 1).astype(np.int64)
    rows = np.clip(np.rint((coords[:, 1] - ys[0]) / (ys[1] - ys[0])), 0, ys.size - 1).astype(np.int64)
    return policy[rows, cols].astype(np.int64)


# --------------------------------------------------------------------------- axis names and ticks
SHARE_WORDS = {"pca": "var", "kernel_pca": "kernel var", "lda": "between-target var"}
"""What an axis's share in its name is a share of, under each projection (``axis_labels``)."""


def axis_labels(projection: str, shares: Any) -> tuple[str, str]:
    """The plane's axis names with their shares, e.g. ("PC 1 (34% var)", "PC 2 (12% var)")."""

    def percent(share: float) -> str:
        return "<1%" if 0.0 < share < 0.005 else f"{share:.0%}"

    names, word = AXIS_NAMES[projection], SHARE_WORDS[projection]
    return (f"{names[0]} ({percent(float(shares[0]))} {word})", f"{names[1]} ({percent(float(shares[1]))} {word})")


def axis_ticks(low: float, high: float, *, n_ticks: int = 5) -> tuple[np.ndarray, tuple[str, ...]]:
    """Nice tick positions within [low, high] (matplotlib's MaxNLocator: steps 1, 2, 2.5, 5) and their labels.

    One helper for the viewer and the report: both draw a plane's ticks at the same values with the same text."""
    from matplotlib.ticker import MaxNLocator  # only where ticks are drawn

    if not high > low:
        return np.array([float(low)]), (f"{low:g}",)
    values = MaxNLocator(nbins=n_ticks, steps=[1, 2, 2.5, 5, 10]).tick_values(low, high)
    slack = 1e-9 * (high - low)
    values = values[(values >= low - slack) & (values <= high + slack)]
    step = float(values[1] - values[0]) if values.size > 1 else abs(float(values[0])) or 1.0
    decimals = 0
    while decimals < 12 and abs(step * 10**decimals - round(step * 10**decimals)) > 1e-6 * step * 10**decimals:
        decimals += 1
    labels = tuple(f"{0.0 if abs(v) < slack else v:.{decimals}f}" for v in values)
    return values, labels


# --------------------------------------------------------------------------- the tracker
@dataclass(frozen=True, eq=False)
class _Plane:
    """One fit of the projection on the states so far, oriented (``AxisSigns``)."""

    mean: np.ndarray
    basis: np.ndarray | None
    ratio: np.ndarray
    shares: np.ndarray
    coords: np.ndarray
    base_preimage: Callable[[np.ndarray], np.ndarray]


class ProjectionTracker:
    """Section III at every trial: fed one trial at a time, it returns that trial's ``AnalysisFrame``.

    Use ``step(state, target=..., success=..., decoder=...)`` after the decoder's update at that trial, or
    ``observe`` then ``frame``. The projection is refitted on all states seen so far at every frame (the
    paper's X up to time t); ``AxisSigns`` fixes its axes' signs (never their order) from the states alone, and
    an ``ExpandingExtent`` keeps its grid.

    Hyperparameters (keyword-only):

    projection:     "pca" (Section III), "kernel_pca" (the conclusion: scikit-learn's KernelPCA, RBF kernel,
                    with its learned inverse transform giving the pre-images) or "lda" (the discriminant plane of
                    scikit-learn's LinearDiscriminantAnalysis, see ``_fit_lda``).
    preimage:       "conditional" (default: the projection's pre-image plus the off-plane part of the states
                    near each point, ``ConditionalOffsets``) or "plain" (Section III's pre-image alone).
    grid_size:      G, or (Gx, Gy): grid nodes per axis.
    margin:         padding of the grid around the states, as a share of their bounding box's larger side.
    contour_levels: a count of evenly spaced levels per action and frame, or fixed levels (e.g. the reward
                    scale -1..1), which keep the contour lines comparable from trial to trial.
    min_states:     fewer states than this give a not-ready frame (at least 3).
    kernel_gamma:   kernel PCA's RBF gamma on the standardised states (centred, divided by their RMS distance
                    to the mean); the default 0.5 is 1 / the mean pairwise squared distance there. scikit-learn
                    uses the same gamma for the inverse transform's kernel on the projected plane.
    kernel_alpha:   ridge of kernel PCA's learned inverse transform.
    dtype, device:  of the fast PCA image (float64 by default; CUDA when present unless a device is given).
    random_state:   seed of kernel PCA's eigensolver when it draws (arpack).
    """

    def __init__(
        self,
        projection: str = "pca",
        *,
        preimage: str = "conditional",
        grid_size: int | tuple[int, int] = 256,
        margin: float = 0.15,
        contour_levels: int | Sequence[float] = 5,
        min_states: int = 3,
        kernel_gamma: float = 0.5,
        kernel_alpha: float = 1e-3,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device | None = None,
        random_state: int = 0,
    ) -> None:
        if projection not in PROJECTIONS:
            raise ValueError(f"projection must be one of {PROJECTIONS}, got {projection!r}")
        if preimage not in PREIMAGES:
            raise ValueError(f"preimage must be one of {PREIMAGES}, got {preimage!r}")
        sizes = (grid_size, grid_size) if isinstance(grid_size, int | np.integer) else tuple(grid_size)
        if len(sizes) != 2 or min(sizes) < 2:
            raise ValueError(f"grid_size must be >= 2 per axis, got {grid_size!r}")
        if min_states < 3:
            raise ValueError(f"min_states must be >= 3, got {min_states}")
        if not kernel_gamma > 0.0 or not kernel_alpha > 0.0:
            raise ValueError("kernel_gamma and kernel_alpha must be > 0")
        self.projection = projection
        self.preimage = preimage
        self.grid_size = (int(sizes[0]), int(sizes[1]))
        self.margin = float(margin)
        self.contour_levels = contour_levels
        self.min_states = int(min_states)
        self.kernel_gamma = float(kernel_gamma)
        self.kernel_alpha = float(kernel_alpha)
        self.dtype = dtype
        self.device = device
        self.random_state = random_state
        self._signs = AxisSigns(self.min_states)
        self._preimage_of: Any = None
        self._extent = ExpandingExtent(margin=self.margin)
        self._states: list[np.ndarray] = []
        self._targets: list[int] = []
        self._success: list[bool] = []

    def reset(self) -> None:
        """Forget every state and the orientation and extent kept so far."""
        self._signs.reset()
        self._extent.reset()
        self._preimage_of = None
        self._states.clear()
        self._targets.clear()
        self._success.clear()

    @property
    def n_states(self) -> int:
        return len(self._states)

    def observe(self, state: Any, *, target: int, success: bool) -> None:
        """Add one trial's state, its target index and whether it succeeded."""
        x = _as_numpy(state).ravel()
        if self._states and x.shape != self._states[0].shape:
            raise ValueError(f"state has dimension {x.size}, earlier states have {self._states[0].size}")
        if not np.isfinite(x).all():
            raise ValueError("state contains NaN or infinite values")
        self._states.append(x.copy())
        self._targets.append(int(target))
        self._success.append(bool(success))

    def step(
        self, state: Any, *, target: int, success: bool, decoder: QDecoder, trial: int | None = None
    ) -> AnalysisFrame:
        """``observe`` then ``frame``: the frame of this trial, with the decoder after its update."""
        self.observe(state, target=target, success=success)
        return self.frame(decoder, trial=trial)

    def frame(self, decoder: QDecoder, *, trial: int | None = None) -> AnalysisFrame:
        """The frame for the states observed so far and ``decoder`` as it is now (trial defaults to t - 1)."""
        t = len(self._states)
        trial = t - 1 if trial is None else int(trial)
        n_actions = int(decoder.n_actions)
        if t < self.min_states:
            return self._not_ready(decoder, trial, f"not enough states yet ({t} < {self.min_states})")
        x = np.stack(self._states)
        if x.shape[1] < 2:
            return self._not_ready(decoder, trial, f"states have dimension {x.shape[1]} < 2")
        if not np.any(x != x[0]):
            return self._not_ready(decoder, trial, "states have zero variance")
        plane = self._fit(x)
        extent = self._extent.update(plane.coords)
        xs, ys = grid_axes(extent, self.grid_size)
        self._preimage_of = plane.base_preimage
        if plane.basis is not None:
            images = q_image(decoder, plane.mean, plane.basis, xs, ys, dtype=self.dtype, device=self.device)
        else:
            images = q_image_at_preimages(decoder, plane.base_preimage(grid_points(xs, ys)), (ys.size, xs.size))
        q_states = _as_numpy(decoder.q_values(x)).reshape(t, n_actions)
        bandwidths = np.full((t, 2), math.nan)
        if self.preimage == "conditional":
            bandwidths = state_bandwidths(plane.coords, 0.5 * np.array([xs[1] - xs[0], ys[1] - ys[0]]))
            q_base = _as_numpy(decoder.q_values(plane.base_preimage(plane.coords))).reshape(t, n_actions)
            images = images + ConditionalCorrection(plane.coords, q_states - q_base, bandwidths).on_grid(xs, ys)
        policy = policy_image(images)
        greedy = np.argmax(q_states, axis=1).astype(np.int64)  # the decoder's own greedy action at each state
        regions = state_regions(policy, xs, ys, plane.coords)
        targets = np.asarray(self._targets, dtype=np.int64)
        success = np.asarray(self._success, dtype=bool)
        contours = tuple(contour_lines(images[a], xs, ys, levels=self.contour_levels) for a in range(n_actions))
        return AnalysisFrame(
            trial=trial,
            projection=self.projection,
            preimage=self.preimage,
            ready=True,
            status="ok",
            n_states=t,
            n_actions=n_actions,
            n_centers=n_centers_of(decoder),
            kernel_size=_kernel_size_of(decoder),
            mean=_frozen(plane.mean),
            basis=None if plane.basis is None else _frozen(plane.basis),
            explained_variance_ratio=_frozen(plane.ratio),
            axis_shares=_frozen(plane.shares),
            axis_labels=axis_labels(self.projection, plane.shares),
            bandwidths=_frozen(bandwidths),
            xs=_frozen(xs),
            ys=_frozen(ys),
            extent=extent,
            q_images=_frozen(images),
            policy=_frozen(policy),
            contours=contours,
            projected_states=_frozen(plane.coords),
            targets=_frozen(targets),
            success=_frozen(success),
            markers=_frozen(failure_markers(targets, success)),
            greedy_actions=_frozen(greedy),
            regions=_frozen(regions),
            agreement=float(np.mean(regions == greedy)),
        )

    def preimages(self, points: Any) -> np.ndarray:
        """Plain pre-images in state space (k, d) of plane points (k, 2) under the last ready frame's projection.

        PCA and LDA: mean + W y; kernel PCA: the learned inverse transform (the conditional Q image corrects Q at
        these, ``ConditionalCorrection``). Raises before the first ready frame.
        """
        if self._preimage_of is None:
            raise ValueError("no ready frame yet: the projection is not formed")
        return self._preimage_of(np.atleast_2d(np.asarray(points, dtype=np.float64)))

    # ------------------------------------------------------------------ projections
    def _fit(self, x: np.ndarray) -> _Plane:
        """The projection of X, its axes' signs set by ``AxisSigns`` (the same for every frame at this t)."""
        t = x.shape[0]
        if self.projection == "kernel_pca":
            fit = self._fit_kernel_pca(x)
            coords_of = lambda n: _degenerate_or(x[:n], lambda: self._fit_kernel_pca(x[:n]).coords)  # noqa: E731
            signs = self._signs.signs(t, fit.coords, coords_of)
            base = fit.base_preimage
            return _Plane(
                mean=fit.mean,
                basis=None,
                ratio=fit.ratio,
                shares=fit.shares,
                coords=fit.coords * signs,
                base_preimage=lambda points: base(np.asarray(points, dtype=np.float64) * signs),
            )
        fit_basis = self._pca_basis if self.projection == "pca" else self._lda_basis
        mean, basis, ratio, shares = fit_basis(x)
        prefix = lambda n: _degenerate_or(x[:n], lambda: fit_basis(x[:n])[1])  # noqa: E731
        basis = basis * self._signs.signs(t, basis, prefix)
        return _Plane(
            mean=mean,
            basis=basis,
            ratio=ratio,
            shares=shares,
            coords=(x - mean) @ basis,
            base_preimage=lambda points: mean + np.asarray(points, dtype=np.float64) @ basis.T,
        )

    @staticmethod
    def _pca_basis(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Section III's PCA of X: mean, basis W (d, 2) (x = PC 1), variance ratios (also the axes' shares)."""
        pca = PCA(n_components=2, svd_solver="full").fit(x)
        ratio = np.asarray(pca.explained_variance_ratio_, dtype=np.float64)
        return pca.mean_, pca.components_.T, ratio, ratio

    def _lda_basis(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The discriminant plane of X against the trials' targets: mean, W (d, 2), variance ratios, shares.

        scikit-learn's LinearDiscriminantAnalysis (SVD solver: no d x d covariance) gives min(2, targets - 1)
        discriminant directions (its ``scalings_``); with two targets (one direction), while one target only
        has been seen, or while there are no more states than targets seen (LDA needs more: the first trials of
        an 8-target session), the plane is completed by the leading principal components of the states with the
        discriminant part removed. The plane's directions are orthonormalised (QR, LD 1 first), so that
        W^T W = I: the projection is y = W^T (x - mean) and its pseudo-inverse is W itself, giving the pre-images
        x_hat = mean + W y of Section III and the factorised Q image. The axes' shares are of the between-target
        scatter sum_c n_c ||m_c - m||^2 (of the total variance while fewer than two targets are seen).
        """
        mean = x.mean(axis=0)
        centred = x - mean
        targets = np.asarray(self._targets[: x.shape[0]], dtype=np.int64)
        directions = np.empty((x.shape[1], 0))
        labels, inverse = np.unique(targets, return_inverse=True)
        if 2 <= labels.size < len(targets):
            with warnings.catch_warnings():  # few states: collinear variables are expected, and handled
                warnings.simplefilter("ignore")
                lda = LinearDiscriminantAnalysis(solver="svd").fit(x, targets)
            directions = np.asarray(lda.scalings_, dtype=np.float64)[:, :2]
            directions = directions[:, np.linalg.norm(directions, axis=0) > 0.0]
            if directions.shape[1]:
                directions, _ = np.linalg.qr(directions)
        if directions.shape[1] < 2:  # complete the plane with the leading direction of what is left
            residual = centred - (centred @ directions) @ directions.T
            _, _, vt = np.linalg.svd(residual, full_matrices=False)
            directions = np.column_stack([directions, vt[: 2 - directions.shape[1]].T])
        basis, _ = np.linalg.qr(directions)
        coords = centred @ basis
        total = float(np.sum(centred * centred))
        ratio = np.sum(coords * coords, axis=0) / total if total > 0.0 else np.zeros(2)
        counts = np.bincount(inverse)
        class_means = np.stack([centred[inverse == k].mean(axis=0) for k in range(labels.size)])
        between = float(np.sum(counts[:, None] * class_means**2))
        shares = ratio
        if labels.size >= 2 and between > 0.0:
            shares = np.sum(counts[:, None] * (class_means @ basis) ** 2, axis=0) / between
        return mean, basis, ratio, shares

    def _fit_kernel_pca(self, x: np.ndarray) -> _Plane:
        """Kernel PCA (RBF) of the standardised states, with its learned inverse transform for the pre-images.

        The states are centred and divided by their RMS distance to the mean first: scikit-learn's inverse
        transform reuses the forward kernel's gamma on the projected plane, and a unit scale lets one gamma fit
        both. Far from the states the learned pre-image then decays to the mean, not to the origin. Unsigned.
        """
        mean = x.mean(axis=0)
        scale = math.sqrt(float(np.mean(np.sum((x - mean) ** 2, axis=1))))
        z = (x - mean) / scale
        kpca = KernelPCA(
            n_components=2,
            kernel="rbf",
            gamma=self.kernel_gamma,
            fit_inverse_transform=True,
            alpha=self.kernel_alpha,
            eigen_solver="dense",
            random_state=self.random_state,
        )
        coords = kpca.fit_transform(z)
        kernel = rbf_kernel(z, gamma=self.kernel_gamma)
        trace = float(np.trace(kernel) - kernel.sum() / kernel.shape[0])  # trace(H K H), H the centring
        ratio = kpca.eigenvalues_ / trace if trace > 0.0 else np.zeros(2)

        def preimage_of(points: np.ndarray) -> np.ndarray:
            return mean + scale * kpca.inverse_transform(np.asarray(points, dtype=np.float64))

        return _Plane(mean=mean, basis=None, ratio=ratio, shares=ratio, coords=coords, base_preimage=preimage_of)

    def _not_ready(self, decoder: QDecoder, trial: int, status: str) -> AnalysisFrame:
        n_actions = int(decoder.n_actions)
        mean = np.stack(self._states).mean(axis=0) if self._states else np.empty(0)
        return AnalysisFrame(
            trial=trial,
            projection=self.projection,
            preimage=self.preimage,
            ready=False,
            status=status,
            n_states=len(self._states),
            n_actions=n_actions,
            n_centers=n_centers_of(decoder),
            kernel_size=_kernel_size_of(decoder),
            mean=_frozen(mean),
            basis=None,
            explained_variance_ratio=_frozen(np.zeros(2)),
            axis_shares=_frozen(np.zeros(2)),
            axis_labels=AXIS_NAMES[self.projection],
            bandwidths=_frozen(np.empty((0, 2))),
            xs=_frozen(np.empty(0)),
            ys=_frozen(np.empty(0)),
            extent=(0.0, 0.0, 0.0, 0.0),
            q_images=_frozen(np.zeros((n_actions, 0, 0))),
            policy=_frozen(np.zeros((0, 0), dtype=np.int64)),
            contours=tuple(() for _ in range(n_actions)),
            projected_states=_frozen(np.empty((0, 2))),
            targets=_frozen(np.empty(0, dtype=np.int64)),
            success=_frozen(np.empty(0, dtype=bool)),
            markers=_frozen(np.empty(0, dtype=np.int8)),
            greedy_actions=_frozen(np.empty(0, dtype=np.int64)),
            regions=_frozen(np.empty(0, dtype=np.int64)),
            agreement=math.nan,
        )


def _degenerate_or(x: np.ndarray, fit: Callable[[], np.ndarray]) -> np.ndarray | None:
    """``fit()`` unless the states x are too few or all equal (no projection: no orientation anchor)."""
    if x.shape[0] < 3 or not np.any(x != x[0]):
        return None
    return fit()
