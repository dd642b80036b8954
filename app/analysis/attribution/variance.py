"""Spike counts' variance grows with their mean: a class-dependent per-unit variance.

A unit's state is a spike count over a window (divided by it): Poisson-like, its variance about proportional to
its mean, plus what shared gain fluctuations and a moving mean add. One covariance shared by every class then
misstates the spread of a unit that one target silences and another drives, the most informative units of close
targets (8 targets 45 degrees apart: a third of the classes put a unit near its floor). Here the covariance of
class j is

    Sigma_j = V_j^1/2 C V_j^1/2,     V_j = diag(level_d ((1 - beta) + beta mu_jd / m_d))

with m_d the unit's mean over the classes, level_d its mean squared residual and C the structured correlation of
the standardized residuals z = (x - mu_j) / sqrt(v_j) (``model.Covariance`` fitted to them, as before to the raw
residuals: its per-unit scale keeps level_d, its low-rank part the shared gain): the density of x under class j is
that of z less sum_d log sqrt(v_jd). beta, the share of a unit's variance that follows its class mean (1:
Poisson-like, 0: the same in every class), is one number for all units: the weighted least-squares fit of the
squared residuals (each divided by the predictive inflation 1 + 1 / n_j) relative to their unit's level on the
class means relative to m_d, pooled over the units, from five weighted sums per unit (``variance_statistics``);
beta <= 1 - ``FLOOR_SHARE`` (a unit silent in one class keeps a variance). One shared beta rather than one per unit:
a per-unit slope is estimated from a few states per class and overfits (docs/attribution.md). This is the
quasi-Poisson variance of count regression (McCullagh & Nelder 1989, Generalized Linear Models, ch. 9) with an
additive term.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FLOOR_SHARE", "CountVariance", "fit_count_variance", "variance_statistics"]

FLOOR_SHARE = 0.05
"""The least variance of a class, as a share of the unit's level (a unit one class silences keeps a variance)."""
MIN_WEIGHT = 10.0
"""The fewest states' weight (per unit) the fit needs; before, every class has the same variance."""


def variance_statistics(means: np.ndarray, squares: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(5, d): the weighted sums sum w, sum w mu, sum w mu^2, sum w r^2, sum w r^2 mu over the rows (..., d) of the
    class means ``means``, squared residuals ``squares`` (already divided by their inflation) and ``weights``
    (...,) (each residual's weight in its class): one product of the weights with the rows [mu, mu^2, r^2, r^2 mu],
    in the rows' precision."""
    d = means.shape[-1]
    mu, r2 = means.reshape(-1, d), squares.reshape(-1, d)
    w = weights.reshape(-1).astype(mu.dtype)
    rows = np.empty((len(w), 4, d), mu.dtype)
    rows[:, 0], rows[:, 2] = mu, r2
    np.multiply(mu, mu, out=rows[:, 1])
    np.multiply(mu, r2, out=rows[:, 3])
    out = np.empty((5, d))
    out[0] = w.sum(dtype=np.float64)
    out[1:] = (w @ rows.reshape(len(w), 4 * d)).reshape(4, d)
    return out


@dataclass(frozen=True, eq=False)
class CountVariance:
    """var_jd = level_d * ((1 - beta) + beta * mu_jd / m_d) (module docstring): m_d the unit's mean over the
    classes' rows, level_d its mean squared residual (kept by the structured covariance's per-unit scale, so this
    gives only the shape across classes, ``of``), one beta in [0, 1 - ``FLOOR_SHARE``] for every unit."""

    beta: float
    """The share of a unit's variance that follows its class mean (1: Poisson-like, 0: the same in every class)."""
    unit_mean: np.ndarray
    """(d,) m_d, the unit's weighted mean of the class means (inf where it never fires: no class dependence)."""

    @classmethod
    def uniform(cls, d: int) -> CountVariance:
        """Every class the same variance (the shared covariance): the model before enough residuals."""
        return cls(0.0, np.full(d, np.inf))

    @classmethod
    def fit(cls, statistics: np.ndarray) -> CountVariance:
        """beta by least squares of r^2 / level_d on mu / m_d pooled over the units (each unit's rows weighted as
        in ``variance_statistics``), from the five sums; ``uniform`` while they hold fewer than ``MIN_WEIGHT``
        states' weight."""
        s0, s1, s2, r0, r1 = (np.asarray(v, dtype=np.float64) for v in statistics)
        d = len(s0)
        fires = (s0 > 0.0) & (s1 > 1e-9 * np.maximum(s0, 1e-300)) & (r0 > 0.0)
        if float(s0.sum()) < MIN_WEIGHT * max(d, 1) or not fires.any():
            return cls.uniform(d)
        s0, s1, s2, r0, r1 = (v[fires] for v in (s0, s1, s2, r0, r1))
        mean, level = s1 / s0, r0 / s0
        total = float(s0.sum())  # = sum w u = sum w r^2 / level, u = mu / m_d
        spread = float((s2 / mean**2).sum()) - total  # sum w u^2 - (sum w u)^2 / sum w
        if spread <= 1e-12 * total:
            return cls.uniform(d)
        beta = (float((r1 / (mean * level)).sum()) - total) / spread
        unit_mean = np.full(d, np.inf)
        unit_mean[fires] = mean
        return cls(min(max(beta, 0.0), 1.0 - FLOOR_SHARE), unit_mean)

    def of(self, means: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray | None:
        """The variances (..., d) of classes with means (..., d), relative to each unit's level (None while
        ``beta`` is 0: every class the same); ``out``: where they go (a buffer of the means' shape)."""
        if self.beta == 0.0:
            return None
        variance = np.maximum(means, 0.0, out=out)
        variance *= (self.beta / self.unit_mean).astype(means.dtype, copy=False)
        variance += means.dtype.type(1.0 - self.beta)
        return variance

    def standardize(
        self, residuals: np.ndarray, variance: np.ndarray | None, *, out: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(residuals / sqrt(variance), sum_d log sqrt(variance)) of rows (..., d) -> (...,): the standardized
        residuals and the log-density's correction, ``variance`` the rows' ``of`` (overwritten; the residuals
        unchanged while ``beta`` is 0); ``out``: where the standardized residuals go (``residuals`` itself
        allowed)."""
        if variance is None:
            return residuals, np.zeros(residuals.shape[:-1])
        spread = np.sqrt(variance, out=variance)
        standardized = np.divide(residuals, spread, out=out)
        return standardized, np.log(spread, out=spread).sum(axis=-1, dtype=np.float64)


def fit_count_variance(
    states: np.ndarray, means: np.ndarray, inflation: np.ndarray, weights: np.ndarray
) -> CountVariance:
    """``CountVariance.fit`` of a session's class means (n, K, d), its states (n, d), the means' predictive
    inflation (n, K) and the states' weights in the classes (n, K), from the (state, class) pairs of weight above
    1e-2 (those of the scatter: a state's other classes add nothing but time)."""
    rows, classes = np.nonzero(weights > 1e-2)
    chosen = means[rows, classes]
    residuals = states[rows] - chosen
    squares = residuals * residuals / inflation[rows, classes][:, None].astype(residuals.dtype)
    return CountVariance.fit(variance_statistics(chosen, squares, weights[rows, classes]))
