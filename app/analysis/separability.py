"""The subject's separability and the performance series of a session (what a recording's ``trial`` timeline shows).

The subject's separability is the cross-validated accuracy (stratified 5-fold) of a shrinkage LDA on the states
seen up to t against their assigned targets (``separability``, ``separability_series``); the decoder's success is its
success rate on the trials not blamed on the user (successes and ``decoder`` failures; the attribution,
``app.analysis.attribution``, decides which), both cumulative and over the last ``window_trials`` trials
(``performance_series``, ``session_performance``). The shrinkage is Ledoit-Wolf's (``ledoit_wolf_covariance``,
``shrunk_precision``): 14 channels and a few dozen states would make the sample covariance noisy or singular.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.analysis.attribution import TrialAttribution, attribute_failures
from app.analysis.attribution.inputs import (
    DENSE_MAX_UNITS,
    Session,
    SessionAttribution,
    as_states,
    as_success,
    as_targets,
    check_form,
    session_arrays,
)

__all__ = [
    "PerformanceSeries",
    "ledoit_wolf_covariance",
    "performance_series",
    "separability",
    "separability_series",
    "session_performance",
    "shrunk_precision",
]


def ledoit_wolf_covariance(residuals: np.ndarray) -> np.ndarray:
    """Ledoit-Wolf shrinkage of the covariance of centred ``residuals`` (n, d) toward a scaled identity.

    The same estimate as ``sklearn.covariance.ledoit_wolf(residuals, assume_centered=True)`` (tested equal),
    written out because scikit-learn spends ~2 ms per call validating its input, and a session's attribution
    and separability series fit several hundred.
    """
    n, d = residuals.shape
    empirical = residuals.T @ residuals / n
    mu = float(np.trace(empirical)) / d
    squared = residuals**2
    beta = (float(np.sum(squared.T @ squared)) / n - float(np.sum(empirical**2))) / n
    delta = float(np.sum((empirical - mu * np.eye(d)) ** 2))
    shrinkage = 0.0 if delta == 0.0 else min(beta, delta) / delta
    return (1.0 - shrinkage) * empirical + shrinkage * mu * np.eye(d)


def _pooled_covariance(residuals: np.ndarray) -> np.ndarray:
    covariance = ledoit_wolf_covariance(residuals)
    # A tiny ridge keeps the precision finite when a channel never varies (a silent electrode).
    ridge = 1e-9 * max(float(np.trace(covariance)) / covariance.shape[0], 1e-12)
    return covariance + ridge * np.eye(covariance.shape[0])


def shrunk_precision(residuals: np.ndarray, *, dense: bool) -> tuple[np.ndarray, float]:
    """(precision, shrinkage) of the Ledoit-Wolf pooled covariance of centred ``residuals`` (n, d), plus a
    1e-9 relative ridge (a silent unit): dense, the (d, d) inverse of (1 - s) S + s mu I; diagonal (many units),
    the (d,) inverse of the per-unit variances shrunk toward their mean by the diagonal form of the same estimate
    (O(n d): no d x d matrix)."""
    n, d = residuals.shape
    if dense:
        empirical = residuals.T @ residuals / n
        trace = float(empirical.trace())
        frobenius = float(np.vdot(empirical, empirical))
        fourth = float((np.einsum("ij,ij->i", residuals, residuals) ** 2).sum())
    else:
        squares = residuals * residuals
        empirical = squares.sum(axis=0) / n
        trace = float(empirical.sum())
        frobenius = float(empirical @ empirical)
        fourth = float(np.vdot(squares, squares))
    mu = trace / d
    delta = frobenius - 2.0 * mu * trace + d * mu * mu
    beta = (fourth / n - frobenius) / n
    shrinkage = 0.0 if delta <= 0.0 else min(max(beta, 0.0), delta) / delta
    ridge = 1e-9 * max(trace / d, 1e-12)
    if dense:
        covariance = (1.0 - shrinkage) * empirical
        covariance.flat[:: d + 1] += shrinkage * mu + ridge  # the diagonal
        return np.linalg.inv(covariance), shrinkage
    return 1.0 / ((1.0 - shrinkage) * empirical + shrinkage * mu + ridge), shrinkage


def _lda_accuracy(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray) -> int:
    classes = np.unique(y_train)
    means = np.stack([x_train[y_train == k].mean(axis=0) for k in classes])
    residuals = x_train - means[np.searchsorted(classes, y_train)]
    if residuals.shape[1] > DENSE_MAX_UNITS:  # many units: the diagonal model (no units x units matrix)
        weights = means.T * shrunk_precision(residuals, dense=False)[0][:, None]
    else:
        weights = np.linalg.solve(_pooled_covariance(residuals), means.T)  # (d, K)
    priors = np.log(np.bincount(np.searchsorted(classes, y_train)) / len(y_train))
    scores = x_test @ weights - 0.5 * np.sum(means.T * weights, axis=0) + priors
    return int(np.count_nonzero(classes[np.argmax(scores, axis=1)] == y_test))


def separability(states: Any, targets: Any, *, folds: int = 5) -> float:
    """How separable ``states`` are against their assigned ``targets``: the stratified ``folds``-fold
    cross-validated accuracy of a shrinkage LDA (NaN while fewer than 2 targets have 3 states each; targets
    with fewer are left out). One value, for a live view; ``separability_series`` gives every trial's.

    The LDA (class means, Ledoit-Wolf pooled covariance, as scikit-learn's
    LinearDiscriminantAnalysis(solver="lsqr", shrinkage="auto")) is fitted directly: scikit-learn's ~10 ms
    per-fit overhead would make a cross-validation at every trial cost seconds per session. States wider than
    ``DENSE_MAX_UNITS`` use the diagonal model of the attribution (per-unit shrunk variances): 100,000 units fit
    in memory.
    """
    x = as_states(states)
    y = as_targets(targets, len(x))
    if isinstance(folds, bool) or not isinstance(folds, int | np.integer) or folds < 2:
        raise ValueError(f"folds must be an integer >= 2, got {folds!r}")
    counts = np.bincount(y, minlength=1)
    present = np.flatnonzero(counts >= 3)
    if present.size < 2:
        return math.nan
    use = np.isin(y, present)
    x, y = x[use], y[use]
    # Imported on first use: the attribution alone (a headless run's) starts without scikit-learn (~1 s).
    from sklearn.model_selection import StratifiedKFold

    splitter = StratifiedKFold(n_splits=int(min(folds, counts[present].min())))
    hits = sum(_lda_accuracy(x[a], y[a], x[b], y[b]) for a, b in splitter.split(x, y))
    return hits / len(y)


def separability_series(states: Any, targets: Any, *, folds: int = 5, window_trials: int | None = None) -> np.ndarray:
    """(n,) ``separability`` at each trial t of the states up to t (or of the last ``window_trials``)."""
    x = as_states(states)
    y = as_targets(targets, len(x))
    if window_trials is not None and (not isinstance(window_trials, int | np.integer) or window_trials < 6):
        raise ValueError(f"window_trials must be None or an integer >= 6, got {window_trials!r}")
    out = np.full(len(x), np.nan)
    for t in range(len(x)):
        start = 0 if window_trials is None else max(0, t + 1 - int(window_trials))
        out[t] = separability(x[start : t + 1], y[start : t + 1], folds=folds)
    return out


@dataclass(frozen=True, eq=False)
class PerformanceSeries:
    """Subject and decoder performance per trial (arrays of the session's length, for the ``trial`` timeline)."""

    trial: np.ndarray
    """(n,) trial numbers."""
    form: str
    """Which attribution decides which failures are the user's ("causal" for a live view)."""
    window_trials: int
    """Length of the ``*_recent`` windows."""
    success_rate: np.ndarray
    """(n,) the overall success rate up to t."""
    separability: np.ndarray
    """(n,) the subject: cross-validated accuracy of the states up to t against their targets (NaN early)."""
    decoder_success: np.ndarray
    """(n,) the decoder: success rate up to t over the trials not blamed on the user (NaN while none)."""
    decoder_success_recent: np.ndarray
    """(n,) the same over the last ``window_trials`` trials."""
    user_failures: np.ndarray
    """(n,) int, failures attributed to the user up to t."""
    decoder_failures: np.ndarray
    """(n,) int, failures attributed to the decoder up to t."""


def performance_series(
    states: Any,
    targets: Any,
    success: Any,
    *,
    attributions: Mapping[int, TrialAttribution] | None = None,
    form: str = "causal",
    trials: Any = None,
    window_trials: int = 10,
    folds: int = 5,
) -> PerformanceSeries:
    """Per-trial subject separability and decoder success (module docstring).

    ``attributions`` (by trial number) decide which failures are the user's; by default they are computed in
    ``form`` ("causal": what the experiment knew at each trial).
    """
    x = as_states(states)
    y = as_targets(targets, len(x))
    ok = as_success(success, len(x))
    form = check_form(form)
    if not isinstance(window_trials, int | np.integer) or window_trials < 1:
        raise ValueError(f"window_trials must be an integer >= 1, got {window_trials!r}")
    numbers = np.arange(1, len(x) + 1) if trials is None else np.asarray(trials, dtype=np.int64)
    if attributions is None:
        attributions = {a.trial: a for a in attribute_failures(x, y, ok, form=form, trials=numbers)}
    missing = [int(t) for t, s in zip(numbers, ok, strict=True) if not s and int(t) not in attributions]
    if missing:
        raise ValueError(f"attributions lack failed trial(s) {missing[:5]}")
    blamed_user = np.array([(not s) and attributions[int(t)].is_user for t, s in zip(numbers, ok, strict=True)])
    blamed_decoder = ~ok & ~blamed_user
    counted = ok | blamed_decoder
    n = np.arange(1, len(x) + 1)
    wins, counted_sum = np.cumsum(ok), np.cumsum(counted)
    with np.errstate(invalid="ignore", divide="ignore"):
        decoder_success = np.where(counted_sum > 0, wins / np.maximum(counted_sum, 1), np.nan)
    recent = np.full(len(x), np.nan)
    for t in range(len(x)):
        window = slice(max(0, t + 1 - window_trials), t + 1)
        c = np.count_nonzero(counted[window])
        if c:
            recent[t] = np.count_nonzero(ok[window]) / c
    return PerformanceSeries(
        trial=numbers.copy(),
        form=form,
        window_trials=int(window_trials),
        success_rate=wins / n,
        separability=separability_series(x, y, folds=folds),
        decoder_success=decoder_success,
        decoder_success_recent=recent,
        user_failures=np.cumsum(blamed_user),
        decoder_failures=np.cumsum(blamed_decoder),
    )


def session_performance(
    session: Session, *, attribution: SessionAttribution | None = None, form: str = "causal", window_trials: int = 10
) -> PerformanceSeries:
    """``performance_series`` of a ``Session`` (its attribution in ``form``, the app's unless one is given)."""
    states, targets, success, numbers = session_arrays(session)
    chosen = None if attribution is None else attribution.of(form)
    return performance_series(
        states, targets, success, attributions=chosen, form=form, trials=numbers, window_trials=window_trials
    )
