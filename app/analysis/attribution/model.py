"""The generative model of a session's states: a time-varying mixture with label noise.

Trial t has an assigned target y_t, an outcome s_t (success or failure) and a state x_t (d units). A latent
class c_t says what the subject did: its assigned target (engaged), another target j (a wrong-target lapse) or
no target (disengaged):

    P(c_t = y_t | s_t)      = 1 - eps(s_t)
    P(c_t = j   | s_t)      = eps(s_t) * omega / (K - 1)        j != y_t
    P(c_t = none | s_t)     = eps(s_t) * (1 - omega) * rho       (disengaged at baseline)
    P(c_t = away | s_t)     = eps(s_t) * (1 - omega) * (1 - rho) (disengaged elsewhere)
    x_t | c_t = j           ~ t_10(mu_j(t), Sigma_j(t) * (1 + 1 / n_j(t)))
    x_t | c_t = none        ~ t_10(mu_none, Sigma_none * (1 + 1 / n_none))
    x_t | c_t = away        ~ t_10(mu_none, lam * Sigma_none * (1 + 1 / n_none))     lam >= 1
    Sigma_c = V_c^1/2 Sigma V_c^1/2,  V_c = diag of the class's count variance (``variance``)

This is classification with label noise (the assigned target is a noisy label of the class: Lawrence & Schoelkopf
2001, ICML; Frenay & Verleysen 2014, IEEE TNNLS) with an extra class for states of no target, as the robust
mixture discriminant analysis of Bouveyron & Girard (2009, Pattern Recognition) models label noise by a mixture
fitted by EM. The lapse rate depends on the outcome (a lapse mostly fails: eps(failure) >> eps(success)), fitted.
``p_user`` of a failed trial is the posterior P(c_t != y_t | x_t, y_t, s_t).

Moving targets (co-adaptation, drift, reorganization): mu_j(t) is the responsibility-weighted mean of the states
of class j with time weights exp(-|t' - t| / tau_K), tau_K = tau K / 2 (``fits.class_time_constant``: a class sees
one trial in K, so its mean holds as many of its own states with 8 targets as with 2; a local-likelihood M-step),
never counting x_t itself (leave-one-out, exact); n_j(t) is the effective number of those states, and the factor
(1 + 1 / n_j(t)) makes the density of x_t the predictive one of a state not in the mean (the disengaged mean's
likewise, n_none its weight). With more than 3 targets the class means are projected on the reach plane
(``planar_means``: cosine tuning puts the targets' means in a plane of the states' space), which keeps 2 of the
K - 1 dimensions of their estimation noise; the disengaged mean's prior is then the plane's centre
(``fits.CENTRE_PRIOR_STATES``: cosine tuning averages to the untuned baseline over targets spread around the
circle), with fewer targets the states' mean. The within-class covariance Sigma is fitted to those leave-one-out
residuals, each divided by sqrt(1 + 1 / n_j): the covariance of a new state about an estimated mean.

Covariance structure (``Covariance``): Sigma = S^1/2 C S^1/2, S the per-unit variances and C their correlation
modelled as a rank-q factor part plus an isotropic rest (probabilistic PCA of the correlation: the q largest
eigenvalues kept, the others replaced by their mean). q = 0 is the diagonal model; q = d - 1 is (nearly) the full
sample covariance. q is chosen by the model, not by a constant: the held-out log-likelihood of the residuals of
odd trials under the fit of even ones and vice versa (``select_rank``), from the two folds' scatter matrices
alone (sufficient statistics: no residual is kept). States wider than ``DENSE_MAX_UNITS`` (many units) take the
diagonal model q = 0 and keep only the scatter's diagonal: memory O(d), never a units x units matrix.

Two kinds of disengagement share one mean mu_none: the untuned baseline (as tight as a target's states: the
``lapses`` scenario's midway states) and a state tuned elsewhere (lam times as wide: ``near-targets``, the cortex-like
two-target task); one width cannot serve both (docs/attribution.md has the figures).

Assumptions: Student t states (10 degrees of freedom) given the class (Poisson counts over 2 s are near Gaussian at
rates of a few Hz and up; the heavier tails take gain fluctuations and moving targets); one correlation shared by
all classes and by the session (shared gain fluctuations are its low-rank part), each class's per-unit variances
following its means (``variance``); targets move slowly against tau_K; with more than 3 targets, directional
(cosine) tuning in a plane, kept while the successes' labels do not favour free means (``fits.plane_label_scores``);
lapses in runs (``runs``: the chain on top of these per-trial likelihoods).
Validation: ``benchmarks/attribution.py`` (docs/attribution.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.analysis.attribution.inputs import DENSE_MAX_UNITS

__all__ = [
    "DOF",
    "TUNING_RANK",
    "Covariance",
    "Scatter",
    "component_logpdf",
    "planar_means",
    "plane_projection",
    "select_rank",
]

DOF = 10.0
"""Degrees of freedom of the Student t emissions (Poisson counts, gain fluctuations and a moving target make far
states commoner than a Gaussian says)."""
_LOG_2PI = math.log(2.0 * math.pi)
_VARIANCE_FLOOR = 1e-6
"""Per-unit variance floor, relative to the mean variance (a silent unit has none)."""


@dataclass(frozen=True, eq=False)
class Covariance:
    """Sigma = S^1/2 (U diag(l) U' + noise (I - U U')) S^1/2, l the q largest eigenvalues of the correlation."""

    scale: np.ndarray
    """(d,) per-unit standard deviations, S^1/2."""
    basis: np.ndarray
    """(d, q) the leading eigenvectors U of the correlation."""
    shrink: np.ndarray
    """(q,) 1 - noise / l_i: the inverse is (I - U diag(shrink) U') / noise in the standardized units."""
    noise: float
    """The isotropic rest: the mean of the other d - q eigenvalues."""
    logdet: float
    """log det Sigma."""

    @property
    def rank(self) -> int:
        return len(self.shrink)

    def mahalanobis(self, residuals: np.ndarray) -> np.ndarray:
        """r' Sigma^-1 r of each row of ``residuals`` (..., d): O(d q) per row (Woodbury), as
        (sum_i r_i^2 / S_i - (r S^-1/2 U)^2 shrink) / noise: one weighted sum of squares (einsum, no temporary of
        the rows' size) and one matrix product on the rows themselves; float32 rows stay float32 up to the sums."""
        precision = (1.0 / self.scale**2).astype(residuals.dtype)
        squares = np.einsum("...i,...i,i->...", residuals, residuals, precision).astype(np.float64)
        if self.rank == 0:
            return squares / self.noise
        p = residuals @ (self.basis / self.scale[:, None]).astype(residuals.dtype)
        return (squares - (p * p).astype(np.float64) @ self.shrink) / self.noise


def fit_covariance(scatter: np.ndarray, weight: float, rank: int, *, start: np.ndarray | None = None) -> Covariance:
    """The rank-``rank`` structured covariance of a weighted scatter matrix (sum of w r r', total weight ``weight``).

    Rank 0 needs no eigendecomposition (the isotropic rest of a correlation is its mean diagonal). With ``start``, a
    basis of the same rank from an earlier fit of a scatter that has changed little since, the q leading
    eigenvectors are updated by ``SUBSPACE_ITERATIONS`` block power iterations from it (O(d^2 q) instead of the
    O(d^3) eigendecomposition); the error is the eigengap ratio to that power times the start's."""
    if scatter.ndim == 1 or rank == 0:
        return _diagonal(np.diagonal(scatter) if scatter.ndim == 2 else scatter, weight)
    d = scatter.shape[0]
    rank = min(rank, d - 1)
    variance, scale = _variances(scatter, weight)
    trace = float(np.sum(np.diagonal(scatter) / weight / variance))
    if start is None or start.shape != (d, rank) or rank > d // 4:
        values, vectors = np.linalg.eigh(scatter / weight / np.outer(scale, scale))
        return _covariance(variance, values[::-1][:rank], vectors[:, ::-1][:, :rank], trace)

    # C M = F (scatter (F M)), F = diag(1 / (scale sqrt(weight))): products of the scatter with d x q matrices, the
    # d x d correlation itself never formed
    factor = (1.0 / (scale * math.sqrt(weight)))[:, None]
    basis = start
    for _ in range(SUBSPACE_ITERATIONS):  # the span of C^k B: one orthonormalization at the end is enough
        basis = factor * (scatter @ (factor * basis))
    gram, axes = np.linalg.eigh(basis.T @ basis)  # an orthonormal basis of that span: B V diag(g)^-1/2
    basis = basis @ (axes / np.sqrt(gram))
    values, rotation = np.linalg.eigh(basis.T @ (factor * (scatter @ (factor * basis))))  # Rayleigh-Ritz on it
    return _covariance(variance, values[::-1], basis @ rotation[:, ::-1], trace)


def _diagonal(diagonal: np.ndarray, weight: float) -> Covariance:
    """The rank-0 (diagonal) covariance: the per-unit variances of the scatter's diagonal alone."""
    variance = np.maximum(diagonal / weight, _VARIANCE_FLOOR * max(float((diagonal / weight).mean()), 1e-12))
    trace = float(np.sum(diagonal / weight / variance))
    return _covariance(variance, np.zeros(0), np.zeros((len(diagonal), 0)), trace)


SUBSPACE_ITERATIONS = 2
"""Block power iterations of a warm-started covariance update (``fit_covariance``'s ``start``)."""


def _variances(scatter: np.ndarray, weight: float) -> tuple[np.ndarray, np.ndarray]:
    variance = np.diagonal(scatter) / weight
    variance = np.maximum(variance, _VARIANCE_FLOOR * max(float(variance.mean()), 1e-12))
    return variance, np.sqrt(variance)


def _covariance(variance: np.ndarray, top: np.ndarray, basis: np.ndarray, trace: float) -> Covariance:
    """The covariance from the q leading eigenpairs of the correlation and its trace (the rest's mean is the
    isotropic part)."""
    d, rank = basis.shape
    noise = max((trace - float(top.sum())) / (d - rank), 1e-6)
    top = np.maximum(top, noise)
    logdet_c = float(np.log(top).sum()) + (d - rank) * math.log(noise)
    return Covariance(np.sqrt(variance), basis, 1.0 - noise / top, noise, float(np.log(variance).sum()) + logdet_c)


def _spectrum(scatter: np.ndarray, weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(per-unit variances, eigenvalues descending, eigenvectors) of the scatter's correlation: one
    eigendecomposition serves every rank."""
    variance, scale = _variances(scatter, weight)
    values, vectors = np.linalg.eigh(scatter / weight / np.outer(scale, scale))
    return variance, values[::-1], vectors[:, ::-1]


def candidate_ranks(d: int) -> list[int]:
    """0 (diagonal), then 1, 2, 4, ... below d: the structures ``select_rank`` compares."""
    ranks, q = [0], 1
    while q < d:
        ranks.append(q)
        q *= 2
    if d > 1 and ranks[-1] != d - 1:
        ranks.append(d - 1)
    return ranks


@dataclass
class Scatter:
    """The weighted scatter of residuals in two folds (trials of even and odd index): enough for the fit of any
    rank and for the held-out likelihood of each fold under the other's fit. States wider than ``DENSE_MAX_UNITS``
    keep the diagonal alone (``dense`` False): the diagonal model is then the only one fitted."""

    scatter: np.ndarray
    """(2, d, d) sum of w r r' per fold; (2, d) its diagonal, sum of w r * r, when not ``dense``."""
    weight: np.ndarray
    """(2,) sum of w per fold."""

    @property
    def dense(self) -> bool:
        return self.scatter.ndim == 3

    @classmethod
    def empty(cls, d: int) -> Scatter:
        return cls(np.zeros((2, d, d) if d <= DENSE_MAX_UNITS else (2, d)), np.zeros(2))

    @classmethod
    def of(cls, residuals: np.ndarray, weights: np.ndarray, folds: np.ndarray) -> Scatter:
        out = cls.empty(residuals.shape[1])
        for f in (0, 1):
            rows = folds == f
            out.add_rows(residuals[rows], weights[rows], f)
        return out

    def decay(self, factor: float) -> None:
        self.scatter *= factor
        self.weight *= factor

    def add_rows(self, residuals: np.ndarray, weights: np.ndarray, fold: int) -> None:
        """Add sum of w r r' over the rows (n, d) with weights (n,) to ``fold``."""
        weighted = residuals * weights[:, None]
        self.scatter[fold] += weighted.T @ residuals if self.dense else (weighted * residuals).sum(axis=0)
        self.weight[fold] += weights.sum()

    def add_folds(self, rows: np.ndarray, weights: np.ndarray, folds: np.ndarray) -> None:
        """Add sum of s s' over each fold's rows s = sqrt(w) r (n, d), already scaled by their weights' roots
        (``folds`` (n,) 0 or 1, ``weights`` their weights), at once:
        one batched product, each fold's rows beside zeros in the other's."""
        n, d = rows.shape
        stacked = np.zeros((2, n, d))
        stacked[folds, np.arange(n)] = rows
        if self.dense:
            self.scatter += np.matmul(stacked.transpose(0, 2, 1), stacked)
        else:
            self.scatter += np.einsum("fij,fij->fj", stacked, stacked)
        self.weight += np.bincount(folds, weights, minlength=2)

    def fit(self, rank: int, *, start: np.ndarray | None = None) -> Covariance:
        return fit_covariance(self.scatter.sum(axis=0), float(self.weight.sum()), rank, start=start)


def select_rank(scatter: Scatter) -> int:
    """The rank of the correlation's factor part with the largest held-out log-likelihood (two folds, each fitted
    on the other); 0 (diagonal) while a fold has too little weight to fit anything. Every candidate rank is scored
    from one eigendecomposition per fold, all ranks in one array operation (``rank_scores``)."""
    d = scatter.scatter.shape[1]
    if scatter.weight.min() < 4.0 or not scatter.dense:
        return 0
    ranks = np.array(candidate_ranks(d))
    scores = sum(rank_scores(scatter, f, ranks) for f in (0, 1))
    return int(ranks[int(np.argmax(scores))])


def rank_scores(scatter: Scatter, fold: int, ranks: np.ndarray) -> np.ndarray:
    """The log-likelihood of fold ``fold``'s residuals (up to a constant) under the rank-q fit of the other fold,
    for each q of ``ranks``: -(w logdet Sigma_q + tr(Sigma_q^-1 M)) / 2, M the fold's scatter, w its weight (the
    same covariance ``fit_covariance`` builds, rank by rank)."""
    variance, values, vectors = _spectrum(scatter.scatter[1 - fold], float(scatter.weight[1 - fold]))
    d = len(variance)
    z = scatter.scatter[fold] / np.outer(np.sqrt(variance), np.sqrt(variance))
    projected = ((z @ vectors) * vectors).sum(axis=0)  # u_i' Z u_i for every eigenvector
    ranks = np.minimum(ranks, d - 1)
    tail = np.concatenate([np.cumsum(values[::-1])[::-1], [0.0]])  # sum of values[q:]
    noise = np.maximum(tail[ranks] / (d - ranks), 1e-6)
    kept = np.arange(d)[None, :] < ranks[:, None]  # (R, d): the eigenvalues of the factor part
    top = np.maximum(values[None, :], noise[:, None])
    shrink = np.where(kept, 1.0 - noise[:, None] / top, 0.0)
    logdet = float(np.log(variance).sum()) + np.where(kept, np.log(top), 0.0).sum(axis=1) + (d - ranks) * np.log(noise)
    trace = (np.trace(z) - shrink @ projected) / noise
    return -0.5 * (scatter.weight[fold] * logdet + trace)


def component_logpdf(
    covariance: Covariance, residuals: np.ndarray, inflation: np.ndarray, dof: float = math.inf
) -> tuple[np.ndarray, np.ndarray]:
    """(log density, EM weight) of residuals (..., d) under the multivariate Student t with ``dof`` degrees of
    freedom and scale ``inflation * Sigma`` (per row, broadcast); dof = inf is the Gaussian. The weight
    (dof + d) / (dof + m), m the Mahalanobis distance, is the t's latent precision: a state far from the mean
    counts less in the M-step (Peel & McLachlan 2000, robust mixtures)."""
    d = residuals.shape[-1]
    m = covariance.mahalanobis(residuals) / inflation
    log_scale = covariance.logdet + d * np.log(inflation)
    if math.isinf(dof):
        return -0.5 * (m + log_scale + d * _LOG_2PI), np.ones_like(m)
    constant = math.lgamma(0.5 * (dof + d)) - math.lgamma(0.5 * dof) - 0.5 * d * math.log(dof * math.pi)
    return constant - 0.5 * log_scale - 0.5 * (dof + d) * np.log1p(m / dof), (dof + d) / (dof + m)


TUNING_RANK = 2
"""The dimension of the plane the targets' means lie in: the reach directions' plane (``planar_means``)."""


def plane_projection(plane: np.ndarray, scale: np.ndarray | None, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """(into (d, q), back (q, d)) of ``planar_means``: the projection P = into @ back on the plane of ``plane``'s
    class means (K, d), in units of ``scale`` (None: 1), in ``dtype``: what a caller that projects several arrays on
    one plane computes once."""
    unit = (np.ones(plane.shape[-1]) if scale is None else scale).astype(dtype, copy=False)
    deviations = (plane - plane.mean(axis=0)) / unit
    values, vectors = np.linalg.eigh(deviations @ deviations.T)  # right singular vectors from the K x K Gram
    top = vectors[:, ::-1][:, :TUNING_RANK] / np.sqrt(np.maximum(values[::-1][:TUNING_RANK], 1e-300))
    basis = (deviations.T @ top).astype(dtype)  # (d, q) orthonormal
    return basis / unit[:, None], (basis * unit[:, None]).T  # the projection in the states' units


def planar_means(
    means: np.ndarray, scale: np.ndarray | None, plane: np.ndarray, *, out: np.ndarray | None = None,
    projection: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:  # fmt: skip
    """The class means (..., K, d) projected on a plane: their mean over the classes plus their deviations'
    projection on the ``TUNING_RANK`` leading right singular vectors of ``plane``'s deviations from its mean over
    the classes ((K, d): the class means whose plane is taken), in units of ``scale`` (the per-unit standard
    deviations; None: 1). With K <= TUNING_RANK + 1 classes the means are returned as they are.

    Cosine tuning (Georgopoulos et al. 1982): a unit's rate is b + a cos(theta - p) = b + (a cos p) cos theta +
    (a sin p) sin theta, so the means of targets at directions theta_j lie in a plane of the states' space, the
    same for every unit's b, a, p; with 8 targets, the class means estimated from a few states each have their
    estimation noise in K - 1 = 7 dimensions, of which the projection keeps 2. The rectification of rates at 0
    bends the plane a little (the residual of that bend is left in the covariance). ``out``: where the projected
    means go (``means`` itself allowed: the projection is formed from (..., K, 2) coordinates, no copy of the
    means); ``projection``: ``plane_projection(plane, scale, means.dtype)`` when the caller has it."""
    k, d = means.shape[-2:]
    if out is not None and not out.flags.c_contiguous:
        raise ValueError("planar_means: out must be C-contiguous")
    if k <= TUNING_RANK + 1:
        if out is None or out is means:
            return means
        out[...] = means
        return out
    into, back = plane_projection(plane, scale, means.dtype) if projection is None else projection
    # centre + (means - centre) P = means P + (centre - centre P), P = into @ back, in one product over the rows
    centre = means.mean(axis=-2, keepdims=True)
    offset = centre - (centre @ into) @ back
    coordinates = means.reshape(-1, d) @ into
    projected = np.matmul(coordinates, back, out=None if out is None else out.reshape(-1, d)).reshape(means.shape)
    projected += offset
    return projected if out is None else out
