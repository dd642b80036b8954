"""Q images through pre-images: Q^(t)(x_hat, a) on a grid of the projected plane (Section III of the paper).

Fast Q image (the identity in docs/references.md, "pre-image identity"): with W's columns orthonormal and
p_c = W^T (c - mean),

    ||mean + W y - c||^2 = ||y - p_c||^2 + (||c - mean||^2 - ||p_c||^2),

so Q_a(y) = sum_c alpha_{c,a} exp(-r_c / 2h^2) exp(-(y_1 - p_c1)^2 / 2h^2) exp(-(y_2 - p_c2)^2 / 2h^2), with
r_c = ||c - mean||^2 - ||p_c||^2: a 2-D Gaussian sum whose cost does not depend on d, and because it factorises
over the two grid axes, Q_a = Gy diag(alpha_a * exp(-r_c / 2h^2)) Gx^T, a matrix product; the actions' weighted
Gy stack into one operand (one GEMM for all), or, when each centre has one nonzero coefficient as eq. (3) makes
it, each action is contracted over its own centres only (half the work for two actions).

Pure numpy / scikit-image / torch (no Rerun).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from skimage.measure import find_contours

# Pre-image evaluations through the decoder go in blocks of about this many (points x centres) kernel values.
_PREIMAGE_BLOCK_ELEMENTS = 1 << 22
# The fast image contracts over blocks of centres whose temporaries (A*Gy + Gx + Gy rows) hold about this many
# values: 8 MiB in float64, under glibc's mmap threshold, so that the blocks reuse heap memory from one call
# to the next instead of page-faulting fresh pages each time (that cost as much as the GEMM).
_CHUNK_ELEMENTS = 1 << 20


class QDecoder(Protocol):
    """What the analysis reads from any decoder (``decoder.base.Decoder``): its Q function on a batch of states.

    A decoder that also has ``centers``, ``coefficients`` and ``kernel_size_`` (a Gaussian-kernel expansion, as
    ``decoder.QKTD``: ``GaussianQDecoder``) gets the fast, separable Q image; any other is evaluated through its
    own ``q_values`` at the pre-images.
    """

    n_actions: int

    def q_values(self, states: Any) -> Any: ...  # (n, d) -> (n, n_actions), side-effect free


class GaussianQDecoder(QDecoder, Protocol):
    """A decoder whose Q function is a Gaussian-kernel expansion (``decoder.QKTD``)."""

    @property
    def centers(self) -> Any: ...  # (n_centers, d)

    @property
    def coefficients(self) -> Any: ...  # (n_centers, n_actions)

    @property
    def kernel_size_(self) -> float: ...  # h, NaN while undefined


def has_gaussian_expansion(decoder: Any) -> bool:
    """True for a decoder with ``centers``, ``coefficients`` and ``kernel_size_`` (the fast image applies)."""
    return all(hasattr(decoder, name) for name in ("centers", "coefficients", "kernel_size_"))


def n_centers_of(decoder: Any) -> int | None:
    """The decoder's dictionary size; None for a decoder without centres."""
    if has_gaussian_expansion(decoder):
        return _as_numpy(decoder.coefficients).reshape(-1, int(decoder.n_actions)).shape[0]
    count = getattr(decoder, "n_centers", None)
    return None if count is None else int(count)


@dataclass(frozen=True, eq=False)
class ContourLine:
    """One connected contour line of one action's Q image at ``level``; ``points`` is (k, 2) plane (x, y)."""

    level: float
    points: np.ndarray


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
    value = getattr(decoder, "kernel_size_", math.nan)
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
    basis_np = _checked_basis(basis, centers, mean)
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
    p, weight = _plane_weights(c, alpha, m, w_basis, gx_nodes, gy_nodes, inv)
    if split_actions is None:
        nonzero = (weight != 0).sum(dim=0).tolist()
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


def _checked_basis(basis: Any, centers: Any, mean: Any) -> np.ndarray:
    """``basis`` as a (d, 2) float64 array with orthonormal columns, on the centres' and the mean's dimension d."""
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
    return basis_np


def _plane_weights(
    c: torch.Tensor,
    alpha: torch.Tensor,
    m: torch.Tensor,
    w_basis: torch.Tensor,
    gx_nodes: torch.Tensor,
    gy_nodes: torch.Tensor,
    inv: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The centres on the plane, p_c = W^T (c - mean) (n', 2), and their weights alpha_a exp(-r_c / 2h^2) (n', A).

    Centres whose whole contribution underflows over the grid's rectangle, or whose coefficients are all 0, are
    dropped first (exact: they add nothing).
    """
    offset = c - m  # (n, d)
    p = offset @ w_basis  # (n, 2): p_c = W^T (c - mean)
    residual = ((offset * offset).sum(dim=1) - (p * p).sum(dim=1)).clamp_min_(0.0)  # distance to the plane^2
    # Exact pruning: the smallest exponent a centre reaches over the grid's rectangle.
    out_x = (gx_nodes[0] - p[:, 0]).clamp_min(0.0) + (p[:, 0] - gx_nodes[-1]).clamp_min(0.0)
    out_y = (gy_nodes[0] - p[:, 1]).clamp_min(0.0) + (p[:, 1] - gy_nodes[-1]).clamp_min(0.0)
    keep = ((out_x * out_x + out_y * out_y + residual) * inv <= _underflow_exponent(c.dtype)) & (alpha != 0).any(dim=1)
    if not bool(keep.all()):
        p, residual, alpha = p[keep], residual[keep], alpha[keep]
    return p, alpha * torch.exp(residual * -inv)[:, None]  # (n, A): alpha_a * exp(-r_c / 2h^2)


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
    """Q^(t)(mean + W y, a) of ``decoder`` on the grid (ys x xs); (A, Gy, Gx).

    Equals ``decoder.q_values`` at the pre-images (Section III's x_hat = W y, with the mean put back). For a
    Gaussian-kernel decoder by the factorised identity, at a cost independent of the state dimension d (see
    ``gaussian_q_image``); for any other decoder through its own ``q_values`` in batches (``q_image_preimage``).
    """
    if not has_gaussian_expansion(decoder):
        return q_image_preimage(decoder, mean, basis, xs, ys)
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
    # A decoder's (points x centres) temporaries bound the block; one without centres works on 1024 at a time.
    n_centers = n_centers_of(decoder)
    block = max(256, _PREIMAGE_BLOCK_ELEMENTS // max(n_centers or 4096, 1))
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
