"""The oracle of the attribution's validation (app.experiment.oracle), against computations done independently."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import integrate, stats

from app.experiment.loop import SessionCache
from app.experiment.oracle import (
    SessionTruth,
    count_log_likelihoods,
    lapse_likelihoods,
    oracle_posteriors,
    run_with_truth,
)
from app.experiment.scenarios import SCENARIOS
from sim import Subject, SubjectConfig
from sim.truth import TuningSnapshot, disengaged_directions


def _truth(snapshots, directions, **changes) -> SessionTruth:
    settings = dict(
        snapshots=tuple(snapshots),
        target_directions_rad=np.asarray(directions, dtype=np.float64),
        disengaged_directions_rad=None,
        window_secs=1.0,
        fano_factor=1.0,
        shared_gain_sd=0.0,
        lapse_rate=0.2,
        p_engaged_to_distracted=0.1,
        p_distracted_to_engaged=0.4,
        wrong_target_share=1.0,
        engaged_from_start=0,
    )
    settings.update(changes)
    return SessionTruth(**settings)


def test_snapshot_rates_are_the_subjects_expected_rates():
    subject = Subject(SubjectConfig(), target_angles_rad=[0.0, math.pi], rng=3)
    subject.begin_trial(0)
    snapshot = TuningSnapshot.of(subject)
    rates = snapshot.mean_rates_hz([0.3, None])
    np.testing.assert_array_equal(rates[0], subject.expected_rates_hz(0.3))
    np.testing.assert_array_equal(rates[1], subject.expected_rates_hz(None))


def test_disengaged_directions_keep_the_margin_and_cover_the_arcs():
    grid = disengaged_directions([0.0, math.pi / 2], math.pi / 4, 40)
    # the free arc runs from 3 pi / 4 to 7 pi / 4 (length pi): midpoints pi / 80 apart
    np.testing.assert_allclose(np.sort(grid), 3 * math.pi / 4 + (np.arange(40) + 0.5) * math.pi / 40)


def test_poisson_likelihood_is_scipys():
    counts, means = np.array([0.0, 3.0, 7.0]), np.array([[1.0, 2.5, 6.0], [0.5, 4.0, 9.0]])
    expected = stats.poisson.logpmf(counts[None, :], means).sum(axis=1)
    np.testing.assert_allclose(count_log_likelihoods(counts, means, fano_factor=1.0, gain_sd=0.0), expected)


def test_gamma_poisson_likelihood_is_the_negative_binomial():
    counts, means, fano = np.array([0.0, 2.0, 11.0]), np.array([[1.0, 2.5, 6.0]]), 1.5
    # NumPy's Poisson(Gamma(shape m / e, scale e)) is the negative binomial with n = m / e, p = 1 / (1 + e)
    expected = stats.nbinom.logpmf(counts, means[0] / (fano - 1.0), 1.0 / fano).sum()
    got = count_log_likelihoods(counts, means, fano_factor=fano, gain_sd=0.0)
    np.testing.assert_allclose(got, [expected])


def test_shared_gain_is_integrated_out():
    counts, means, sd = np.array([4.0, 9.0]), np.array([[3.0, 6.0]]), 0.3

    def integrand(z: float) -> float:
        gain = math.exp(sd * z - sd * sd / 2)
        return float(np.prod(stats.poisson.pmf(counts, gain * means[0])) * stats.norm.pdf(z))

    expected = integrate.quad(integrand, -10, 10)[0]
    got = count_log_likelihoods(counts, means, fano_factor=1.0, gain_sd=sd)
    np.testing.assert_allclose(np.exp(got), [expected], rtol=1e-6)


def test_a_hand_worked_two_target_case():
    """One unit, two targets with mean counts 2 and 8: the engaged and lapse likelihoods are Poisson pmfs, and the
    per-trial posterior is Bayes' rule with the chain's marginal prior (the stationary rate from trial 0)."""
    snapshot = TuningSnapshot(np.array([5.0]), np.array([3.0]), np.array([0.0]), np.array([True]), 1.0)
    truth = _truth([snapshot] * 2, [math.pi, 0.0])  # target 0 at pi: 5 - 3 = 2 Hz; target 1 at 0: 8 Hz
    states, targets = np.array([[2.0], [7.0]]), np.array([0, 0])
    ll = lapse_likelihoods(states, targets, truth)
    np.testing.assert_allclose(ll[:, 0], stats.poisson.logpmf([2, 7], 2.0))
    np.testing.assert_allclose(ll[:, 1], stats.poisson.logpmf([2, 7], 8.0))
    p = oracle_posteriors(ll, truth)["per-trial"]
    engaged, lapse = stats.poisson.pmf(7, 2.0), stats.poisson.pmf(7, 8.0)
    assert p[1] == pytest.approx(0.2 * lapse / (0.2 * lapse + 0.8 * engaged), rel=1e-6)  # the marginal is 0.2


def test_runs_posteriors_are_the_enumerated_chain():
    """Forward filter and forward-backward against the sum over all 2^n engaged/lapse paths."""
    rng = np.random.default_rng(5)
    n = 7
    ll = rng.normal(size=(n, 2)) * 2.0
    truth = _truth([], [0.0, 1.0], engaged_from_start=2)
    a, b = truth.p_engaged_to_distracted, truth.p_distracted_to_engaged
    transition = np.array([[1 - a, a], [b, 1 - b]])

    def path_weights(length: int) -> dict[tuple[int, ...], float]:
        weights = {}
        for path in itertools.product((0, 1), repeat=length):
            if any(path[:2]):
                continue  # forced engaged
            w = 1.0
            for t, c in enumerate(path):
                w *= (1.0 if t == 0 else transition[path[t - 1], c]) * math.exp(ll[t, c])
            weights[path] = w
        return weights

    full = path_weights(n)
    smoothed = [sum(w for p, w in full.items() if p[t]) / sum(full.values()) for t in range(n)]
    filtered = []
    for t in range(n):
        part = path_weights(t + 1)
        filtered.append(sum(w for p, w in part.items() if p[t]) / sum(part.values()))
    got = oracle_posteriors(ll, truth)
    np.testing.assert_allclose(got["hindsight"], smoothed, atol=1e-12)
    np.testing.assert_allclose(got["causal"], filtered, atol=1e-12)


def test_the_oracle_separates_a_simulated_sessions_lapses():
    """On a simulated session the oracle's per-trial posterior is sure of every trial's class (the truth it is given
    is the simulator's), and its run of the session is the one ``run_session`` gives."""
    from app.experiment.loop import run_session

    scenario = SCENARIOS["lapses"]
    with SessionCache() as cache:
        session, truth = run_with_truth(scenario, 1, cache)
        again = run_session(scenario, seed=1, cache=cache)
    states = np.stack([r.state for r in session.trials])
    np.testing.assert_array_equal(states, np.stack([r.state for r in again.trials]))
    targets = np.array([r.target for r in session.trials])
    lapse = np.array([r.lapse for r in session.trials])
    p = oracle_posteriors(lapse_likelihoods(states, targets, truth), truth)["per-trial"]
    assert lapse.any() and (~lapse).any()
    assert p[lapse].min() > 0.99 > 0.01 > p[~lapse].max()  # 14 well-tuned units: every lapse is plain
