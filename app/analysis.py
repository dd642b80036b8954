"""The paper's Section III analysis: states, Q values and policy of the decoder seen on one plane, trial by trial.

Section III of the paper (``shared/seeds/000_a6a6e67f6923473d.txt``) projects the states seen up to trial t,
X = [x(1), ..., x(t)]^T, on their first two principal components W (d x 2), lays an even grid Y_grid over the
plane, maps it back to the state space as pre-images x_hat = mean + W y, and evaluates the decoder after its
update at t, Q^(t)(x_hat, a), for every action: one contour plot per action, and the policy argmax_a Q^(t) as a
partition of the plane. The states are drawn by target, failed trials marked (red stars = missed A trials,
green dots = missed B trials). The conclusion allows any projection with pre-images; kernel PCA with a learned
inverse transform is the second one here.

This module is pure numpy / scikit-learn / torch (no Rerun). ``ProjectionTracker`` is fed one trial at a time
and returns one ``AnalysisFrame`` per trial; it keeps the plane's orientation and the grid's extent from one
frame to the next so that scrubbing through trials shows the decoder change, not the axes.

Conventions: plane coordinates are (x, y) = (first, second component). Images are indexed [row, col] =
[y index, x index]: ``q_images[a, i, j]`` is Q^(t)(mean + W (xs[j], ys[i]), a); row 0 is ys[0], the smallest y,
so draw them with the origin at the bottom (matplotlib ``origin="lower"``) or flip the rows for a top-left
image origin. ``extent`` is (x_min, x_max, y_min, y_max), the grid's first and last nodes.

Fast Q image (the identity of ``shared/notes/rlbmi-background.md``): with W's columns orthonormal and
p_c = W^T (c - mean),

    ||mean + W y - c||^2 = ||y - p_c||^2 + (||c - mean||^2 - ||p_c||^2),

so Q_a(y) = sum_c alpha_{c,a} exp(-r_c / 2h^2) exp(-(y_1 - p_c1)^2 / 2h^2) exp(-(y_2 - p_c2)^2 / 2h^2), with
r_c = ||c - mean||^2 - ||p_c||^2: a 2-D Gaussian sum whose cost does not depend on d, and because it factorises
over the two grid axes, Q_a = Gy diag(alpha_a * exp(-r_c / 2h^2)) Gx^T, a matrix product; the actions' weighted
Gy stack into one operand (one GEMM for all), or, when each centre has one nonzero coefficient as eq. (3) makes
it, each action is contracted over its own centres only (half the work for two actions).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from skimage.measure import find_contours
from sklearn.decomposition import PCA, KernelPCA
from sklearn.metrics.pairwise import rbf_kernel

__all__ = [
    "FAILURE_MARKER_STYLES",
    "PROJECTIONS",
    "TARGET_A",
    "TARGET_B",
    "AnalysisFrame",
    "BasisAligner",
    "ContourLine",
    "ExpandingExtent",
    "Marker",
    "MarkerStyle",
    "ProjectionTracker",
    "QDecoder",
    "contour_lines",
    "failure_markers",
    "gaussian_q_image",
    "grid_axes",
    "grid_points",
    "policy_image",
    "q_image",
    "q_image_at_preimages",
    "q_image_preimage",
]

PROJECTIONS = ("pca", "kernel_pca")
"""The projections ``ProjectionTracker`` offers: Section III's PCA and the conclusion's kernel PCA."""

TARGET_A = 0
"""Target A of Section II-B: left, red LED, food shown."""
TARGET_B = 1
"""Target B of Section II-B: right, green LED, wooden bead shown."""

# Pre-image evaluations through the decoder go in blocks of about this many (points x centres) kernel values.
_PREIMAGE_BLOCK_ELEMENTS = 1 << 22
# The fast image contracts over blocks of centres whose temporaries (A*Gy + Gx + Gy rows) hold about this many
# values: 8 MiB in float64, under glibc's mmap threshold, so that the blocks reuse heap memory from one call
# to the next instead of page-faulting fresh pages each time (that cost as much as the GEMM).
_CHUNK_ELEMENTS = 1 << 20


class QDecoder(Protocol):
    """What the analysis reads from a decoder (``decoder.QKTD`` has it): a Gaussian-kernel Q function."""

    n_actions: int

    @property
    def centers(self) -> Any: ...  # (n_centers, d)

    @property
    def coefficients(self) -> Any: ...  # (n_centers, n_actions)

    @property
    def kernel_size_(self) -> float: ...  # h, NaN while undefined

    def q_values(self, states: Any) -> Any: ...  # (n, d) -> (n, n_actions), side-effect free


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


@dataclass(frozen=True)
class MarkerStyle:
    """Colour (8-bit RGB) and shape of a failure marker."""

    color: tuple[int, int, int]
    shape: str


FAILURE_MARKER_STYLES: dict[Marker, MarkerStyle] = {
    Marker.MISSED_A: MarkerStyle(color=(255, 0, 0), shape="star"),
    Marker.MISSED_B: MarkerStyle(color=(0, 160, 0), shape="dot"),
    Marker.MISSED_OTHER: MarkerStyle(color=(0, 0, 0), shape="cross"),
}
"""The paper's rule: red stars = missed A trials, green dots = missed B trials."""


@dataclass(frozen=True, eq=False)
class ContourLine:
    """One connected contour line of one action's Q image at ``level``; ``points`` is (k, 2) plane (x, y)."""

    level: float
    points: np.ndarray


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
    """"pca" or "kernel_pca"."""
    ready: bool
    """False while the projection cannot be formed (too few states, zero variance)."""
    status: str
    """"ok", or why the frame is not ready."""
    n_states: int
    """Number of states seen up to this trial (the rows of X)."""
    n_actions: int
    """Number of actions (output units) of the decoder."""
    n_centers: int
    """Number of centres in the decoder's dictionary."""
    kernel_size: float
    """The decoder's kernel size h at this trial (NaN while undefined: then every Q value is 0)."""
    mean: np.ndarray
    """(d,) mean of the states seen (the plane's origin in state space)."""
    basis: np.ndarray | None
    """(d, 2) orthonormal W of PCA, oriented like the previous frame's; None for kernel PCA (no linear basis)."""
    explained_variance_ratio: np.ndarray
    """(2,) share of the states' variance along each plane axis (kernel PCA: of the centred kernel's trace)."""
    xs: np.ndarray
    """(Gx,) grid node x coordinates, increasing: the image columns."""
    ys: np.ndarray
    """(Gy,) grid node y coordinates, increasing: the image rows (row 0 = smallest y)."""
    extent: tuple[float, float, float, float]
    """(x_min, x_max, y_min, y_max) of the grid's nodes."""
    q_images: np.ndarray
    """(n_actions, Gy, Gx) float64, Q^(t)(x_hat(xs[j], ys[i]), a) at [a, i, j]."""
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
    """(t,) int8 ``Marker`` codes (see ``FAILURE_MARKER_STYLES``)."""


# --------------------------------------------------------------------------- helpers
def _resolve_device(device: str | torch.device | None) -> torch.device:
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _as_tensor(value: Any, *, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value.detach().to(device=device, dtype=dtype)
    array = np.asarray(value, dtype=np.float64)
    if not array.flags.writeable:  # torch refuses to wrap read-only memory (e.g. a frame's arrays) silently
        array = array.copy()
    return torch.as_tensor(array, dtype=dtype, device=device)


def _as_numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().double().numpy()
    return np.asarray(value, dtype=np.float64)


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.setflags(write=False)
    return array


def _kernel_size_of(decoder: QDecoder) -> float:
    value = decoder.kernel_size_
    return float(value.item() if isinstance(value, torch.Tensor) else value)


def _underflow_exponent(dtype: torch.dtype) -> float:
    """The x beyond which exp(-x) is exactly 0 in ``dtype`` (below the smallest subnormal), plus a safety unit."""
    info = torch.finfo(dtype)
    return -(math.log(info.tiny) + math.log(info.eps)) + 1.0


# --------------------------------------------------------------------------- Q images
def gaussian_q_image(
    centers: Any,
    coefficients: Any,
    kernel_size: float,
    mean: Any,
    basis: Any,
    xs: Any,
    ys: Any,
    *,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device | None = None,
    split_actions: bool | None = None,
) -> np.ndarray:
    """Q_a on the grid (ys x xs) of the plane mean + W y, for a Gaussian-kernel Q function; (A, Gy, Gx) float64.

    Uses the identity of the module docstring: cost O(n (Gx + Gy) + A Gx Gy n), independent of d past the
    O(n d) projection of the centres; the contraction over the centres is one GEMM per block of centres (all
    actions stacked; with sparse coefficients, as eq. (3) makes them, one per action over its own centres).
    ``basis`` must have orthonormal columns.

    Underflow: every exponent is <= 0 (up to rounding), so every factor lies in [0, 1]: far-away centres
    underflow to exactly 0 and no inf can ever meet a 0. Centres whose whole contribution is below the smallest
    subnormal are dropped first, which changes nothing. A NaN (undefined) or non-positive h is the kernel's
    h -> 0 limit, nonzero only on a grid node that coincides with a centre: the image is then 0 (what the
    decoder gives off its centres); h = inf makes every kernel value 1.

    ``split_actions``: None chooses one GEMM per action over its own centres when that does at most
    (A + 1) / 2A of the stacked GEMM's work (3/4 for two actions; eq. (3)'s one nonzero coefficient per
    centre does 1/A), else the stacked GEMM; True / False force one way.
    """
    coefficients = _as_numpy(coefficients)
    xs_np, ys_np = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    if xs_np.ndim != 1 or ys_np.ndim != 1:
        raise ValueError("xs and ys must be 1-D grid axes")
    n_actions = coefficients.shape[1] if coefficients.ndim == 2 else 0
    out = np.zeros((n_actions, ys_np.size, xs_np.size))
    n = coefficients.shape[0]
    h = float(kernel_size)
    if n == 0 or n_actions == 0 or xs_np.size == 0 or ys_np.size == 0 or math.isnan(h) or h <= 0.0:
        return out
    basis_np = np.asarray(basis, dtype=np.float64)
    if basis_np.ndim != 2 or basis_np.shape[1] != 2:
        raise ValueError(f"basis must be (d, 2), got shape {basis_np.shape}")
    if not np.allclose(basis_np.T @ basis_np, np.eye(2), atol=1e-8):
        raise ValueError("basis columns must be orthonormal for the factorised Q image")
    if np.shape(centers)[1] != basis_np.shape[0] or np.shape(mean) != (basis_np.shape[0],):
        raise ValueError(
            f"centres {tuple(np.shape(centers))}, mean {tuple(np.shape(mean))} and basis {basis_np.shape} "
            "disagree on the state dimension"
        )
    if math.isinf(h):  # every kernel value is 1
        out[:] = coefficients.sum(axis=0)[:, None, None]
        return out
    dev = _resolve_device(device)
    c = _as_tensor(centers, dtype=dtype, device=dev)
    alpha = _as_tensor(coefficients, dtype=dtype, device=dev)
    m = _as_tensor(mean, dtype=dtype, device=dev)
    w_basis = _as_tensor(basis_np, dtype=dtype, device=dev)
    gx_nodes = _as_tensor(xs_np, dtype=dtype, device=dev)
    gy_nodes = _as_tensor(ys_np, dtype=dtype, device=dev)
    inv = 0.5 / (h * h)

    offset = c - m  # (n, d)
    p = offset @ w_basis  # (n, 2): p_c = W^T (c - mean)
    residual = ((offset * offset).sum(dim=1) - (p * p).sum(dim=1)).clamp_min_(0.0)  # distance to the plane^2
    # Exact pruning: the smallest exponent a centre reaches over the grid's rectangle.
    out_x = (gx_nodes[0] - p[:, 0]).clamp_min(0.0) + (p[:, 0] - gx_nodes[-1]).clamp_min(0.0)
    out_y = (gy_nodes[0] - p[:, 1]).clamp_min(0.0) + (p[:, 1] - gy_nodes[-1]).clamp_min(0.0)
    keep = ((out_x * out_x + out_y * out_y + residual) * inv <= _underflow_exponent(dtype)) & (alpha != 0).any(dim=1)
    if not bool(keep.all()):
        p, residual, alpha = p[keep], residual[keep], alpha[keep]
    weight = alpha * torch.exp(residual * -inv)[:, None]  # (n, A): alpha_a * exp(-r_c / 2h^2)
    nonzero = (weight != 0).sum(dim=0).tolist()
    if split_actions is None:
        split_actions = 2 * sum(nonzero) <= (n_actions + 1) * p.shape[0]
    if split_actions:
        # Sparse coefficients (eq. (3): a centre's only nonzero coefficient is its chosen action's): contract
        # each action over its own centres, which skips the zero half of the stacked GEMM's work for A = 2.
        images = torch.empty((n_actions, ys_np.size, xs_np.size), dtype=dtype, device=dev)
        for action in range(n_actions):
            chosen = weight[:, action] != 0
            images[action] = _gaussian_gemm(p[chosen], weight[chosen, action : action + 1], gx_nodes, gy_nodes, inv)
    else:
        images = _gaussian_gemm(p, weight, gx_nodes, gy_nodes, inv).view(n_actions, ys_np.size, xs_np.size)
    return images.to(torch.float64).cpu().numpy()


def _gaussian_factor(nodes: torch.Tensor, centres: torch.Tensor, inv: float) -> torch.Tensor:
    """exp(-(nodes[j] - centres[c])^2 inv) as a (k, G) array, in two passes over it (one small GEMM, one exp).

    The square is expanded, -inv (u^2 - 2 u v + v^2), as a (k, 3) @ (3, G) product; both coordinates are
    taken relative to the grid's centre first, so the expansion loses no more than eps * (grid span / h)^2
    of the exponent (centres farther away have already been pruned or underflow).
    """
    middle = 0.5 * (nodes[0] + nodes[-1])
    u, v = nodes - middle, centres - middle
    lhs = torch.stack([v, torch.ones_like(v), v * v], dim=1)  # (k, 3)
    rhs = torch.stack([2.0 * inv * u, -inv * u * u, torch.full_like(u, -inv)])  # (3, G)
    return torch.mm(lhs, rhs).exp_()


def _gaussian_gemm(
    p: torch.Tensor, weight: torch.Tensor, gx_nodes: torch.Tensor, gy_nodes: torch.Tensor, inv: float
) -> torch.Tensor:
    """sum_c Gy[c, i] weight[c, b] Gx[c, j] for every column b, stacked: (B * Gy, Gx), in blocks of centres.

    Gx[c, j] = exp(-(xs[j] - p_c1)^2 inv), Gy[c, i] = exp(-(ys[i] - p_c2)^2 inv); the B weighted copies of Gy
    form one (k, B * Gy) operand, so each block of k centres is a single GEMM, (B * Gy, k) @ (k, Gx).
    """
    n, n_out = weight.shape
    n_rows = n_out * gy_nodes.numel()
    px, py = p[:, 0].contiguous(), p[:, 1].contiguous()
    result = torch.zeros((n_rows, gx_nodes.numel()), dtype=p.dtype, device=p.device)
    block = max(256, _CHUNK_ELEMENTS // (n_rows + gx_nodes.numel() + gy_nodes.numel()))
    for start in range(0, n, block):
        stop = min(start + block, n)
        gx = _gaussian_factor(gx_nodes, px[start:stop], inv)  # (k, Gx)
        gy = _gaussian_factor(gy_nodes, py[start:stop], inv)  # (k, Gy)
        if n_out == 1:
            lhs = gy.mul_(weight[start:stop])
        else:
            lhs = torch.mul(gy[:, None, :], weight[start:stop, :, None]).view(stop - start, n_rows)
        result.addmm_(lhs.T, gx)
    return result


def q_image(
    decoder: QDecoder,
    mean: Any,
    basis: Any,
    xs: Any,
    ys: Any,
    *,
    dtype: torch.dtype = torch.float64,
    device: str | torch.device | None = None,
    split_actions: bool | None = None,
) -> np.ndarray:
    """Q^(t)(mean + W y, a) of ``decoder`` on the grid (ys x xs), by the factorised identity; (A, Gy, Gx).

    Equals ``decoder.q_values`` at the pre-images (Section III's x_hat = W y, with the mean put back), at a cost
    independent of the state dimension d. See ``gaussian_q_image``.
    """
    coefficients = _as_numpy(decoder.coefficients).reshape(-1, decoder.n_actions)
    return gaussian_q_image(
        decoder.centers,
        coefficients,
        _kernel_size_of(decoder),
        mean,
        basis,
        xs,
        ys,
        dtype=dtype,
        device=device,
        split_actions=split_actions,
    )


def q_image_at_preimages(decoder: QDecoder, preimages: Any, shape: tuple[int, int]) -> np.ndarray:
    """The decoder's own ``q_values`` at ``preimages`` ((Gy*Gx, d), row-major over (y, x)); (A, Gy, Gx).

    Evaluated in blocks so that the decoder's (points x centres) temporaries stay small. Cost grows with d.
    """
    points = _as_numpy(preimages)
    n_centers = _as_numpy(decoder.coefficients).reshape(-1, decoder.n_actions).shape[0]
    block = max(256, _PREIMAGE_BLOCK_ELEMENTS // max(n_centers, 1))
    q = np.empty((points.shape[0], decoder.n_actions))
    for start in range(0, points.shape[0], block):
        q[start : start + block] = _as_numpy(decoder.q_values(points[start : start + block]))
    return np.ascontiguousarray(q.T.reshape(decoder.n_actions, *shape))


def grid_points(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """The grid nodes as (Gy*Gx, 2) plane points, row-major: index i*Gx + j is (xs[j], ys[i])."""
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


def q_image_preimage(decoder: QDecoder, mean: Any, basis: Any, xs: Any, ys: Any) -> np.ndarray:
    """The direct method: pre-images x_hat = mean + W y of every grid node through ``decoder.q_values``.

    Cost (grid points x centres x d); the reference ``q_image`` is checked and timed against.
    """
    xs, ys = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    preimages = np.asarray(mean, dtype=np.float64) + grid_points(xs, ys) @ np.asarray(basis, dtype=np.float64).T
    return q_image_at_preimages(decoder, preimages, (ys.size, xs.size))


# --------------------------------------------------------------------------- policy, contours, markers
def policy_image(q_images: np.ndarray) -> np.ndarray:
    """The policy argmax_a Q (Section III) as an int64 label image; ties go to the lowest action index."""
    q_images = np.asarray(q_images)
    if q_images.shape[0] == 0:
        return np.zeros(q_images.shape[1:], dtype=np.int64)
    return np.argmax(q_images, axis=0).astype(np.int64)


def _contour_levels(image: np.ndarray, levels: int | Sequence[float]) -> np.ndarray:
    low, high = float(image.min()), float(image.max())
    if not high > low:
        return np.empty(0)
    if isinstance(levels, int | np.integer):
        return np.linspace(low, high, int(levels) + 2)[1:-1]
    chosen = np.asarray(levels, dtype=np.float64)
    return chosen[(chosen > low) & (chosen < high)]


def contour_lines(
    image: np.ndarray, xs: np.ndarray, ys: np.ndarray, *, levels: int | Sequence[float] = 5
) -> tuple[ContourLine, ...]:
    """Contour lines of one [row = y, col = x] image (skimage's marching squares), in plane (x, y) coordinates.

    ``levels``: a count n (n levels evenly spaced strictly inside the image's range) or explicit levels (those
    outside the image's range are skipped). A constant image has no contour lines.
    """
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 2 or min(image.shape) < 2:
        return ()
    rows, cols = np.arange(image.shape[0]), np.arange(image.shape[1])
    lines = []
    for level in _contour_levels(image, levels):
        for rc in find_contours(image, float(level)):
            # find_contours gives fractional (row, col): col -> x, row -> y, linear between grid nodes.
            points = np.stack([np.interp(rc[:, 1], cols, xs), np.interp(rc[:, 0], rows, ys)], axis=1)
            lines.append(ContourLine(level=float(level), points=_frozen(points)))
    return tuple(lines)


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


# --------------------------------------------------------------------------- frame-to-frame stability
def _signed_permutation(overlap: np.ndarray, *, reorder: bool = True) -> np.ndarray:
    """The 2x2 signed permutation S making new @ S agree with the previous axes, given overlap = prev^T new.

    Components are matched by |dot| (the pairing with the larger sum of |overlap| wins; with ``reorder`` False
    they keep their order), then each matched column's sign is set so its dot with the previous axis is >= 0.
    """
    a = np.abs(overlap)
    keep = not reorder or a[0, 0] + a[1, 1] >= a[0, 1] + a[1, 0]
    perm = np.eye(2) if keep else np.array([[0.0, 1.0], [1.0, 0.0]])
    matched = overlap @ perm
    signs = np.where(np.diag(matched) < 0.0, -1.0, 1.0)
    return perm * signs[None, :]


class BasisAligner:
    """Keeps a 2-D orientation stable from frame to frame: no sign flips, no swapped axes (stateful).

    ``align(new)`` returns ``new @ S`` for the signed permutation S that best matches the previous aligned
    result, and remembers it. For PCA, ``new`` is the basis W (d, 2) and the match is W_prev^T W_new; for
    kernel PCA it is the projected coordinates of the states (t, 2), matched on the states both frames share
    (the previous frame's rows). Once matched to the previous frame, an axis keeps its identity even if its
    variance falls below the other's: stability is what scrubbing needs. ``reorder=False`` keeps the
    components in their variance order (first on x) and fixes the signs only.
    """

    def __init__(self, *, reorder: bool = True) -> None:
        self.reorder = reorder
        self._previous: np.ndarray | None = None

    def reset(self) -> None:
        self._previous = None

    @property
    def previous(self) -> np.ndarray | None:
        return self._previous

    def transform(self, new: np.ndarray) -> np.ndarray:
        """The signed permutation S (2, 2) for ``new`` against the previous result (identity at first)."""
        if self._previous is None:
            return np.eye(2)
        common = min(self._previous.shape[0], new.shape[0])
        return _signed_permutation(self._previous[:common].T @ new[:common], reorder=self.reorder)

    def align(self, new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(new @ S, S); the aligned array becomes the reference of the next call."""
        s = self.transform(new)
        aligned = new @ s
        self._previous = aligned.copy()
        return aligned, s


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


# --------------------------------------------------------------------------- the tracker
class ProjectionTracker:
    """Section III at every trial: fed one trial at a time, it returns that trial's ``AnalysisFrame``.

    Use ``step(state, target=..., success=..., decoder=...)`` after the decoder's update at that trial, or
    ``observe`` then ``frame``. The projection is refitted on all states seen so far at every frame (the
    paper's X up to time t); a ``BasisAligner`` keeps its orientation and an ``ExpandingExtent`` its grid.

    Hyperparameters (keyword-only):

    projection:     "pca" (Section III) or "kernel_pca" (the conclusion: scikit-learn's KernelPCA, RBF kernel,
                    with its learned inverse transform giving the pre-images).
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
    reorder_axes:   match each frame's components to the previous frame's axes by |dot| (no swapped axes;
                    an axis may then end up with less variance than the other). False keeps the first
                    component on x and aligns signs only, at the price of a swap when two variances cross.
    random_state:   seed of kernel PCA's eigensolver when it draws (arpack).
    """

    def __init__(
        self,
        projection: str = "pca",
        *,
        grid_size: int | tuple[int, int] = 256,
        margin: float = 0.15,
        contour_levels: int | Sequence[float] = 5,
        min_states: int = 3,
        kernel_gamma: float = 0.5,
        kernel_alpha: float = 1e-3,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device | None = None,
        reorder_axes: bool = True,
        random_state: int = 0,
    ) -> None:
        if projection not in PROJECTIONS:
            raise ValueError(f"projection must be one of {PROJECTIONS}, got {projection!r}")
        sizes = (grid_size, grid_size) if isinstance(grid_size, int | np.integer) else tuple(grid_size)
        if len(sizes) != 2 or min(sizes) < 2:
            raise ValueError(f"grid_size must be >= 2 per axis, got {grid_size!r}")
        if min_states < 3:
            raise ValueError(f"min_states must be >= 3, got {min_states}")
        if not kernel_gamma > 0.0 or not kernel_alpha > 0.0:
            raise ValueError("kernel_gamma and kernel_alpha must be > 0")
        self.projection = projection
        self.grid_size = (int(sizes[0]), int(sizes[1]))
        self.margin = float(margin)
        self.contour_levels = contour_levels
        self.min_states = int(min_states)
        self.kernel_gamma = float(kernel_gamma)
        self.kernel_alpha = float(kernel_alpha)
        self.dtype = dtype
        self.device = device
        self.reorder_axes = bool(reorder_axes)
        self.random_state = random_state
        self._aligner = BasisAligner(reorder=self.reorder_axes)
        self._preimage_of: Any = None
        self._extent = ExpandingExtent(margin=self.margin)
        self._states: list[np.ndarray] = []
        self._targets: list[int] = []
        self._success: list[bool] = []

    def reset(self) -> None:
        """Forget every state and the orientation and extent kept so far."""
        self._aligner.reset()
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
        mean = x.mean(axis=0)
        if self.projection == "pca":
            mean, basis, ratio, coords = self._fit_pca(x)
            extent = self._extent.update(coords)
            xs, ys = grid_axes(extent, self.grid_size)
            images = q_image(decoder, mean, basis, xs, ys, dtype=self.dtype, device=self.device)
            self._preimage_of = lambda points: mean + np.asarray(points, dtype=np.float64) @ basis.T
        else:
            basis = None
            ratio, coords, self._preimage_of = self._fit_kernel_pca(x, mean)
            extent = self._extent.update(coords)
            xs, ys = grid_axes(extent, self.grid_size)
            images = q_image_at_preimages(decoder, self._preimage_of(grid_points(xs, ys)), (ys.size, xs.size))
        targets = np.asarray(self._targets, dtype=np.int64)
        success = np.asarray(self._success, dtype=bool)
        contours = tuple(contour_lines(images[a], xs, ys, levels=self.contour_levels) for a in range(n_actions))
        return AnalysisFrame(
            trial=trial,
            projection=self.projection,
            ready=True,
            status="ok",
            n_states=t,
            n_actions=n_actions,
            n_centers=_as_numpy(decoder.coefficients).reshape(-1, n_actions).shape[0],
            kernel_size=_kernel_size_of(decoder),
            mean=_frozen(mean),
            basis=None if basis is None else _frozen(basis),
            explained_variance_ratio=_frozen(ratio),
            xs=_frozen(xs),
            ys=_frozen(ys),
            extent=extent,
            q_images=_frozen(images),
            policy=_frozen(policy_image(images)),
            contours=contours,
            projected_states=_frozen(coords),
            targets=_frozen(targets),
            success=_frozen(success),
            markers=_frozen(failure_markers(targets, success)),
        )

    def preimages(self, points: Any) -> np.ndarray:
        """Pre-images in state space (k, d) of plane points (k, 2) under the last ready frame's projection.

        PCA: mean + W y; kernel PCA: the learned inverse transform. Raises before the first ready frame.
        """
        if self._preimage_of is None:
            raise ValueError("no ready frame yet: the projection is not formed")
        return self._preimage_of(np.atleast_2d(np.asarray(points, dtype=np.float64)))

    # ------------------------------------------------------------------ projections
    def _fit_pca(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Section III's PCA of X: mean, basis W (d, 2) aligned to the previous frame, variance ratios, Y."""
        pca = PCA(n_components=2, svd_solver="full").fit(x)
        basis, s = self._aligner.align(pca.components_.T)
        ratio = pca.explained_variance_ratio_ @ np.abs(s)
        coords = (x - pca.mean_) @ basis
        return pca.mean_, basis, ratio, coords

    def _fit_kernel_pca(self, x: np.ndarray, mean: np.ndarray):
        """Kernel PCA (RBF) of the standardised states, with its learned inverse transform for the pre-images.

        The states are centred and divided by their RMS distance to the mean first: scikit-learn's inverse
        transform reuses the forward kernel's gamma on the projected plane, and a unit scale lets one gamma fit
        both. Far from the states the learned pre-image then decays to the mean, not to the origin.
        """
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
        raw = kpca.fit_transform(z)
        coords, s = self._aligner.align(raw)
        kernel = rbf_kernel(z, gamma=self.kernel_gamma)
        trace = float(np.trace(kernel) - kernel.sum() / kernel.shape[0])  # trace(H K H), H the centring
        ratio = (kpca.eigenvalues_ / trace if trace > 0.0 else np.zeros(2)) @ np.abs(s)

        def preimage_of(points: np.ndarray) -> np.ndarray:
            # aligned = raw @ S with S orthogonal, so a plane point y is raw y @ S^T.
            return mean + scale * kpca.inverse_transform(np.asarray(points, dtype=np.float64) @ s.T)

        return ratio, coords, preimage_of

    def _not_ready(self, decoder: QDecoder, trial: int, status: str) -> AnalysisFrame:
        n_actions = int(decoder.n_actions)
        mean = np.stack(self._states).mean(axis=0) if self._states else np.empty(0)
        return AnalysisFrame(
            trial=trial,
            projection=self.projection,
            ready=False,
            status=status,
            n_states=len(self._states),
            n_actions=n_actions,
            n_centers=_as_numpy(decoder.coefficients).reshape(-1, n_actions).shape[0],
            kernel_size=_kernel_size_of(decoder),
            mean=_frozen(mean),
            basis=None,
            explained_variance_ratio=_frozen(np.zeros(2)),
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
        )
