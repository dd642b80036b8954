"""The lapses' runs (app.analysis.attribution.runs) and the count variance (app.analysis.attribution.variance),
against computations done independently."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from app.analysis.attribution import runs
from app.analysis.attribution.fits import Posterior, _log_prior
from app.analysis.attribution.variance import FLOOR_SHARE, CountVariance, fit_count_variance


def _prior_means() -> tuple[float, float, float, float]:
    return tuple(a / (a + b) for a, b in (runs.RUN_PRIORS[key] for key in ("a", "b", "f1", "f0")))


def test_the_evidence_is_the_posteriors_odds_less_the_priors():
    """A trial's per-trial posterior is sigmoid(evidence + logit eps(s)): the evidence is the state's likelihood
    ratio of lapse against engaged, the label-noise prior taken out."""
    rng = np.random.default_rng(0)
    n, k = 12, 3
    targets = rng.integers(0, k, n)
    success = rng.random(n) < 0.5
    log_likelihood = rng.normal(size=(n, k + 2)) * 2.0
    log_prior = _log_prior(targets, success, k, (np.array([0.4, 0.1]), 0.6, 0.3))
    temperature = rng.choice([1.0, 2.0], n)
    posterior = Posterior(
        np.zeros((n, k + 2)), log_likelihood, log_prior, targets, np.ones(n, bool), temperature=temperature
    )
    evidence = runs.posterior_evidence(posterior)
    eps = np.where(success, 0.1, 0.4)
    free = np.abs(evidence) < runs.EVIDENCE_BOUND  # the bound aside
    assert free.sum() >= 4 and np.abs(evidence).max() <= runs.EVIDENCE_BOUND
    per_trial = 1.0 / (1.0 + np.exp(-(evidence + np.log(eps / (1 - eps)))))
    np.testing.assert_allclose(per_trial[free], posterior.p_user[free])
    bounded = ~free
    assert np.all(np.abs(evidence[bounded]) == runs.EVIDENCE_BOUND)
    assert runs.lapse_log_evidence(log_likelihood, log_prior, targets, temperature, np.zeros(n, bool)).max() == 0.0


def test_smoothed_lapses_are_the_enumerated_chain(monkeypatch):
    """One forward-backward pass (the priors' mean parameters) against the sum over all 2^n paths."""
    monkeypatch.setattr(runs, "BAUM_WELCH_ITERATIONS", 1)
    rng = np.random.default_rng(1)
    n = 8
    evidence, failed = rng.normal(size=n) * 2.0, rng.random(n) < 0.5
    a, b, f1, f0 = _prior_means()
    transition = np.array([[1 - a, a], [b, 1 - b]])
    outcome = np.array([[1 - f0, f0], [1 - f1, f1]])  # P(s | z), s: 0 success, 1 failure
    total, lapsed = 0.0, np.zeros(n)
    for path in itertools.product((0, 1), repeat=n):
        w = (a / (a + b)) if path[0] else (b / (a + b))
        for t, z in enumerate(path):
            if t:
                w *= transition[path[t - 1], z]
            w *= outcome[z, int(failed[t])] * (math.exp(evidence[t]) if z else 1.0)
        total += w
        lapsed += w * np.array(path)
    np.testing.assert_allclose(runs.smoothed_lapses(evidence, failed), lapsed / total, atol=1e-12)


def test_the_runs_filter_is_the_forward_recursion():
    """Each filtered posterior from the previous one and the parameters in force (the two-state forward recursion
    in probabilities), and a lapse's neighbour is likelier one than a lone trial."""
    rng = np.random.default_rng(2)
    evidence, failed = rng.normal(size=30) * 3.0, rng.random(30) < 0.4
    live, previous = runs.RunsFilter(), None
    for e, f in zip(evidence, failed, strict=True):
        a, b, f1, f0 = live.parameters()
        prior = a / (a + b) if previous is None else previous * (1 - b) + (1 - previous) * a
        lapse = prior * (f1 if f else 1 - f1) * math.exp(e)
        engaged = (1 - prior) * (f0 if f else 1 - f0)
        previous = live.observe(e, bool(f))
        assert previous == pytest.approx(lapse / (lapse + engaged), rel=1e-9)
    after_lapse, alone = runs.RunsFilter(), runs.RunsFilter()
    after_lapse.observe(8.0, True)
    alone.observe(-8.0, False)
    assert after_lapse.observe(0.0, True) > alone.observe(0.0, True)


def test_count_variance_finds_poisson_and_constant_spreads():
    """States of classes with known means: Poisson counts give the largest beta (variance following the mean),
    equal-variance Gaussian states a beta near 0; before enough states every class has the same variance."""
    rng = np.random.default_rng(3)
    n, k, d = 600, 4, 30
    class_means = rng.uniform(0.5, 20.0, size=(k, d))
    targets = rng.integers(0, k, n)
    means = np.broadcast_to(class_means[None], (n, k, d)).copy()
    weights = np.zeros((n, k))
    weights[np.arange(n), targets] = 1.0
    inflation = np.ones((n, k))
    poisson = rng.poisson(class_means[targets]).astype(np.float64)
    gaussian = class_means[targets] + rng.normal(size=(n, d)) * 3.0
    assert fit_count_variance(poisson, means, inflation, weights).beta == pytest.approx(1 - FLOOR_SHARE)
    assert fit_count_variance(gaussian, means, inflation, weights).beta < 0.1
    assert fit_count_variance(poisson[:2], means[:2], inflation[:2], weights[:2]).beta == 0.0
    fitted = fit_count_variance(poisson, means, inflation, weights)
    variance = fitted.of(class_means)
    # relative to the unit's level: the classes' variances average to about 1 and follow the means
    np.testing.assert_allclose(variance.mean(axis=0), 1.0, atol=0.05)
    assert np.all(np.diff(variance[np.argsort(class_means[:, 0]), 0]) > 0)
    assert isinstance(CountVariance.uniform(d).standardize(poisson, None)[0], np.ndarray)


def test_the_variance_statistics_are_the_weighted_sums():
    """``variance_statistics``' one product against the five sums written out (and no rows: zeros)."""
    from app.analysis.attribution.variance import variance_statistics

    rng = np.random.default_rng(3)
    means, squares, weights = rng.random((6, 4, 5)), rng.random((6, 4, 5)), rng.random((6, 4))
    mu, r2, w = means.reshape(-1, 5), squares.reshape(-1, 5), weights.reshape(-1)
    expected = [np.full(5, w.sum()), w @ mu, w @ mu**2, w @ r2, w @ (r2 * mu)]
    np.testing.assert_allclose(variance_statistics(means, squares, weights), expected, rtol=1e-12)
    np.testing.assert_array_equal(variance_statistics(np.zeros((0, 5)), np.zeros((0, 5)), np.zeros(0)), 0.0)


def test_the_buffers_variants_are_the_allocating_ones():
    """``CountVariance.of`` / ``standardize`` into given buffers (in place) give the arrays they allocate."""
    rng = np.random.default_rng(4)
    fitted = CountVariance(0.6, rng.uniform(1.0, 3.0, 5))
    means, residuals = rng.uniform(0.0, 4.0, (7, 3, 5)), rng.normal(size=(7, 3, 5))
    expected, expected_scale = fitted.standardize(residuals, fitted.of(means))
    buffer, rows = np.empty_like(means), residuals.copy()
    standardized, log_scale = fitted.standardize(rows, fitted.of(means, out=buffer), out=rows)
    assert standardized is rows
    np.testing.assert_array_equal(standardized, expected)
    np.testing.assert_array_equal(log_scale, expected_scale)
