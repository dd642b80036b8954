"""Tests of app.analysis.attribution: who failed, the subject or the decoder (constructed cases and the simulator's
truth). The constructed cases of the pointing scores judge the reference method (``tests/reference_attribution.py``,
the app's method before the mixture); the mixture's have their own section."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import reference_attribution as reference
from reference_attribution import attribute_state, fit_target_model
from sklearn.covariance import ledoit_wolf

from app.analysis.attribution import (
    attribute_failures,
    attribute_forms,
    attribute_session,
    causal_attributor,
    session_arrays,
)
from app.analysis.attribution.scores import Posterior
from app.analysis.attribution.verdict import DECODER, USER
from app.analysis.separability import (
    ledoit_wolf_covariance,
    performance_series,
    separability,
    separability_series,
    session_performance,
)
from app.experiment.loop import run_session
from app.experiment.scenarios import PAPER_DECODER, SCENARIOS
from app.experiment.scoring import score_attributions
from app.experiment.validation import validate

D = 8


def clusters(n_per_target: int = 30, *, n_targets: int = 2, seed: int = 0, noise: float = 1.0):
    """States of ``n_targets`` well separated targets around a baseline: (states, targets, baseline, means).

    Each target's mean is the baseline plus a tuned modulation of 6 (a cosine-tuned population's picture:
    the untuned baseline lies between the targets)."""
    rng = np.random.default_rng(seed)
    baseline = rng.uniform(10.0, 20.0, size=D)
    angles = 2 * np.pi * np.arange(n_targets) / n_targets
    basis = np.linalg.qr(rng.normal(size=(D, 2)))[0]
    means = baseline + 6.0 * (np.stack([np.cos(angles), np.sin(angles)], axis=1) @ basis.T)
    targets = np.tile(np.arange(n_targets), n_per_target)
    states = means[targets] + noise * rng.normal(size=(targets.size, D))
    return states, targets, baseline, means


def judge(state, target, states, targets, **kwargs):
    return attribute_state(state, target, states, targets, trial=len(states) + 1, **kwargs)


# ------------------------------------------------------------------ constructed cases with a known answer
def test_a_failed_state_in_the_other_targets_cluster_is_the_users() -> None:
    states, targets, _, means = clusters()
    result = judge(means[1] + 0.3, 0, states, targets)
    assert result.attribution == USER and result.is_user
    assert result.evidence == "other_target" and result.competitor == 1
    assert result.p_user > 0.99 and result.confidence == result.p_user
    assert result.pointing == pytest.approx(-1.0, abs=0.3)
    assert result.determined and result.n_references == len(states)


def test_a_failed_typical_state_is_the_decoders() -> None:
    states, targets, _, means = clusters()
    result = judge(means[0] + 0.3, 0, states, targets)
    assert result.attribution == DECODER and result.evidence == "own_target"
    assert result.p_user < 0.01 and result.confidence == pytest.approx(1.0 - result.p_user)
    assert result.pointing == pytest.approx(1.0, abs=0.3)


def test_an_untuned_baseline_state_is_the_users() -> None:
    """A state that points to no target (the off-task baseline between the targets) is an outlier of its own."""
    states, targets, baseline, _ = clusters()
    for target in (0, 1):
        result = judge(baseline, target, states, targets)
        assert result.attribution == USER and result.evidence == "no_target"
        assert result.p_user > 0.99
        assert abs(result.pointing) < 0.3


def test_a_state_pointing_more_strongly_to_its_target_is_not_an_outlier() -> None:
    """Only pointing elsewhere blames the user: an extra-strong state and a deviation orthogonal to the
    discriminant directions (documented: they do not make the state point elsewhere) stay the decoder's."""
    states, targets, baseline, means = clusters()
    strong = baseline + 2.0 * (means[0] - baseline)
    assert judge(strong, 0, states, targets).attribution == DECODER
    direction = means[0] - means[1]
    orthogonal = np.linalg.qr(np.stack([direction, np.ones(D)], axis=1))[0][:, 1]
    assert judge(means[0] + 8.0 * orthogonal, 0, states, targets).attribution == DECODER


def test_three_targets_name_the_competitor_pointed_to() -> None:
    states, targets, baseline, means = clusters(20, n_targets=3)
    result = judge(means[2], 0, states, targets)
    assert result.attribution == USER and result.competitor == 2 and result.evidence == "other_target"
    assert judge(means[1], 1, states, targets).attribution == DECODER
    assert judge(baseline, 1, states, targets).attribution == USER


def test_lapses_in_the_labelled_data_do_not_contaminate_the_target_models() -> None:
    """~15% of the references are lapses labelled with their assigned target: the trimmed fit leaves them out."""
    states, targets, baseline, means = clusters(40, seed=3)
    rng = np.random.default_rng(1)
    lapsed = rng.choice(len(states), size=12, replace=False)
    wrong, off = lapsed[:6], lapsed[6:]
    states = states.copy()
    states[wrong] = means[1 - targets[wrong]] + rng.normal(size=(6, D))  # tuned to the other target
    states[off] = baseline + rng.normal(size=(6, D))  # untuned
    model = fit_target_model(states, targets)
    assert model is not None
    assert not model.kept[lapsed].any()
    assert model.kept.sum() == len(states) - lapsed.size
    np.testing.assert_allclose(model.means, means, atol=0.6)
    assert judge(means[0] + 0.2, 0, states, targets).attribution == DECODER
    assert judge(means[1] + 0.2, 0, states, targets).attribution == USER
    assert judge(baseline + 0.2, 0, states, targets).attribution == USER


def test_the_typical_pointing_follows_co_adaptation() -> None:
    """The subject's modulation grows over the session (co-adaptation). An early engaged state, weak next to
    the late ones, is typical of its time: the time-weighted typical pointing keeps it the decoder's, where a
    session-wide one would blame the user."""
    rng = np.random.default_rng(7)
    n = 120
    gain = np.linspace(0.2, 1.0, n)
    direction = np.linalg.qr(rng.normal(size=(D, 1)))[0][:, 0]
    targets = np.tile([0, 1], n // 2)
    sign = np.where(targets == 0, 1.0, -1.0)
    states = 15.0 + (6.0 * gain * sign)[:, None] * direction + 0.1 * rng.normal(size=(n, D))
    early = 15.0 + 6.0 * gain[1] * direction
    refs = np.delete(np.arange(n), 1)
    common = dict(trial=2, reference_trials=refs + 1)
    local = attribute_state(early, 0, states[refs], targets[refs], **common)
    session_wide = attribute_state(early, 0, states[refs], targets[refs], time_constant_trials=1e9, **common)
    assert local.attribution == DECODER and local.p_user < 0.3 and local.pointing > 0.5
    assert session_wide.attribution == USER and session_wide.p_user > 0.6 and session_wide.pointing < 0.4


def test_too_few_states_give_the_decoder_with_confidence_one_half() -> None:
    states, targets, _, means = clusters(2)  # two states of each target: fewer than 3
    for state in (means[0], means[1]):
        result = judge(state, 0, states, targets)
        assert result.attribution == DECODER and not result.determined
        assert result.p_user == 0.5 and result.confidence == 0.5 and result.evidence == "too_few_states"
        assert math.isnan(result.pointing) and result.competitor == -1
    # a target of which the references hold no state at all
    assert not judge(means[0], 2, *clusters()[:2]).determined
    assert not attribute_state(means[0], 0, np.empty((0, D)), [], trial=1).determined


def test_hindsight_is_leave_one_out_and_causal_uses_only_the_past() -> None:
    """The reference method's incremental forms against ``attribute_state`` on the same references."""
    states, targets, _, means = clusters(15)
    success = np.ones(len(states), dtype=bool)
    success[[1, 10, 25]] = False
    states[25] = means[1 - targets[25]]
    for form in ("hindsight", "causal"):
        results = reference.attribute_failures(states, targets, success, form=form)
        assert [r.trial for r in results] == [2, 11, 26] and all(r.form == form for r in results)
        for r in results:
            i = r.trial - 1
            refs = np.arange(i) if form == "causal" else np.delete(np.arange(len(states)), i)
            again = attribute_state(
                states[i], targets[i], states[refs], targets[refs], trial=r.trial, reference_trials=refs + 1, form=form
            )
            # The incremental form reads the model off running sums and follows a trend in the typical pointing
            # (module docstring): the same verdict on the same references, probabilities close.
            assert (again.attribution, again.evidence, again.competitor, again.n_references, again.determined) == (
                r.attribution,
                r.evidence,
                r.competitor,
                r.n_references,
                r.determined,
            )
            assert abs(again.p_user - r.p_user) < 0.05
    hindsight = {r.trial: r for r in reference.attribute_failures(states, targets, success)}
    causal = {r.trial: r for r in reference.attribute_failures(states, targets, success, form="causal")}
    assert hindsight[26].is_user and causal[26].is_user
    assert not causal[2].determined and hindsight[2].determined  # 1 state before trial 2, 29 others in hindsight
    # The future does not change a causal attribution.
    later = states.copy()
    later[20:] += 50.0
    assert reference.attribute_failures(later, targets, success, form="causal")[1] == causal[11]


@pytest.mark.parametrize("method", ["reference", "mixture"])
def test_the_live_attributor_equals_the_causal_form(method: str) -> None:
    """What a run logs as it goes (``causal_attributor``, one trial at a time) is, verdict for verdict and bit for
    bit, the causal form of the whole session (``attribute_session``); the same holds for the reference's."""
    session = run_session(SCENARIOS["lapses"], seed=1)
    if method == "reference":
        states, targets, success, numbers = session_arrays(session)
        causal = reference.attribute_failures(states, targets, success, form="causal", trials=numbers)
        expected = {a.trial: a for a in causal}
        live = reference.CausalAttributor()
    else:
        expected = attribute_session(session).causal
        live = causal_attributor(n_targets=len(session.target_labels))
    got = {}
    for record in session.trials:
        result = live.observe(record.state, target=record.target, success=record.success, trial=record.trial)
        assert (result is None) == record.success
        if result is not None:
            got[record.trial] = result
    assert got == expected
    assert sum(a.determined for a in got.values()) >= 6  # of 8 failures: judged, not only the undetermined start
    assert live.n_states == len(session.trials)


def test_a_live_sessions_hindsight_starts_from_its_own_causal_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    """At the end of a run the hindsight EM starts from the causal posteriors the run judged its failures with
    (``LiveAttribution.session_attribution``): the hindsight verdicts are ``attribute_session``'s bit for bit, and no
    second causal pass is made; a session other than the one observed gets a causal pass of its own."""
    from app.analysis.attribution import fits, forms
    from app.experiment.live_attribution import LiveAttribution

    session = run_session(SCENARIOS["cortex-center-out"], seed=1)
    expected = attribute_session(session).hindsight
    live = LiveAttribution(n_targets=len(session.target_labels))
    for record in session.trials:
        live.observe(record)
    passes = []
    original = fits.causal_posteriors
    for module in (fits, forms):  # wherever a causal pass may be asked for
        monkeypatch.setattr(module, "causal_posteriors", lambda *a, **k: passes.append(1) or original(*a, **k))
    got = live.session_attribution(session).hindsight
    assert got == expected and len(got) > 50 and not passes
    shorter = dataclasses.replace(session, trials=session.trials[:-10])
    assert live.session_attribution(shorter).hindsight == attribute_session(shorter).hindsight and passes
    flipped = next(i for i, r in enumerate(session.trials) if r.success)  # the same targets, one outcome other
    other = [dataclasses.replace(r, success=False) if i == flipped else r for i, r in enumerate(session.trials)]
    changed = dataclasses.replace(session, trials=other)
    passes.clear()
    assert live.session_attribution(changed).hindsight == attribute_session(changed).hindsight and passes


def _eight_target_session(planar: bool, seed: int = 0) -> tuple[np.ndarray, ...]:
    """600 trials, 30 Poisson units, 8 targets: cosine tuning to directions on a circle (``planar``), or rates drawn
    per target and unit (means in no plane); 15% wrong-target lapses (after trial 30), which fail, and 15% of the
    engaged trials failed (the decoder's)."""
    rng = np.random.default_rng(seed)
    n, d, k = 600, 30, 8
    if planar:
        angles = np.arange(k) * 2.0 * np.pi / k
        base, depth, preferred = rng.uniform(5, 9, d), rng.uniform(1, 4, d), rng.uniform(0, 2.0 * np.pi, d)
        rates = base + depth * np.cos(angles[:, None] - preferred[None, :])
    else:
        rates = rng.gamma(3.0, 2.0, (k, d))
    targets = rng.integers(0, k, n)
    lapse = (rng.random(n) < 0.15) & (np.arange(n) >= 30)
    shown = np.where(lapse, (targets + rng.integers(1, k, n)) % k, targets)
    states = rng.poisson(rates[shown] * 2.0) / 2.0
    return states, targets, ~lapse & (rng.random(n) >= 0.15), lapse


def test_the_reach_plane_is_kept_only_while_the_successes_labels_favour_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """With more than 3 targets the class means are projected on a plane (cosine tuning) unless the successes'
    labels favour free means by a Bayes factor of 100 (``fits.plane_label_scores``): on cosine-tuned targets the
    verdicts are those of the plane forced; on targets whose means lie in no plane the plane is dropped, and both
    forms judge better than with the plane forced."""
    from app.analysis.attribution import fits

    def balanced(forms: dict, lapse: np.ndarray) -> dict[str, float]:
        return {
            form: 0.5 * (np.mean(p[lapse] > 0.5) + np.mean(p[~lapse] <= 0.5))
            for form, p in ((f, np.array([a.p_user for a in found])) for f, found in forms.items())
        }

    results = {}
    for planar in (True, False):
        states, targets, success, lapse = _eight_target_session(planar)
        chosen = attribute_forms(states, targets, success)
        with monkeypatch.context() as patch:
            patch.setattr(fits, "PLANE_PRIOR_NATS", math.inf)
            forced = attribute_forms(states, targets, success)
        results[planar] = (chosen, forced, lapse[~success])
    chosen, forced, _ = results[True]
    assert chosen == forced  # cosine tuning: the plane kept throughout
    chosen, forced, lapse = results[False]
    free, plane = balanced(chosen, lapse), balanced(forced, lapse)
    for form in ("hindsight", "causal"):
        assert free[form] >= 0.97 and free[form] >= plane[form] + 0.02, (free, plane)


def test_ledoit_wolf_equals_scikit_learns() -> None:
    residuals = np.random.default_rng(0).normal(size=(25, 14)) * np.arange(1, 15)
    np.testing.assert_allclose(
        ledoit_wolf_covariance(residuals), ledoit_wolf(residuals, assume_centered=True)[0], rtol=1e-12
    )


# ------------------------------------------------------------------ the simulator's ground truth
def test_the_lapses_scenario_is_what_the_validation_needs() -> None:
    scenario = SCENARIOS["lapses"]
    assert scenario.n_trials == 100 and scenario.decoder == PAPER_DECODER
    lapses = scenario.subject.lapses
    assert lapses.rate == 0.15 and lapses.mean_run_trials == 2.0 and 0 < lapses.wrong_target_share < 1


def test_validation_on_three_seeds() -> None:
    """Pooled over 10 seeds the targets are >= 0.95 (hindsight) and >= 0.85 (causal); on 3 seeds a bit less
    (benchmarks/attribution.py prints the 10-seed figures)."""
    result = validate(SCENARIOS["lapses"], seeds=(0, 1, 2))
    for form in ("hindsight", "causal"):
        for score in result.per_seed[form]:
            assert score.n_lapse_failures > 0 and score.n_engaged_failures > 0  # both kinds of failure occur
    assert result.pooled["hindsight"].balanced_accuracy >= 0.93
    assert result.pooled["causal"].balanced_accuracy >= 0.83
    assert result.pooled["hindsight"].n_failures == sum(s.n_failures for s in result.per_seed["hindsight"])
    assert result.pooled["hindsight"].undetermined == 0
    table = result.table()
    assert "pooled" in table and table.count("\n") == 3 + 3


def test_the_sessions_lapses_are_both_kinds_and_cluster() -> None:
    kinds, runs = set(), []
    for seed in (0, 1, 2):
        session = run_session(SCENARIOS["lapses"], seed=seed)
        flags = [t.lapse for t in session.trials]
        kinds |= {t.lapse_kind for t in session.trials if t.lapse}
        run = 0
        for flag in [*flags, False]:
            if flag:
                run += 1
            elif run:
                runs.append(run)
                run = 0
    assert kinds == {"wrong_target", "baseline"}
    assert max(runs) >= 2


def test_session_attribution_fills_the_table_cells_on_failures_only() -> None:
    session = run_session(SCENARIOS["lapses"], seed=0)
    attribution = attribute_session(session)
    for record in session.trials:
        hindsight, causal = attribution.cells(record.trial)
        if record.success:
            assert (hindsight, causal) == ("", "")
        else:
            assert hindsight in (USER, DECODER) and causal in (USER, DECODER)
    labels = attribution.labels("hindsight")
    assert len(labels) == len(session.trials)
    p = attribution.p_user("causal")
    assert np.isnan(p[[r.success for r in session.trials]]).all()
    users, decoders = attribution.counts("hindsight")
    assert users + decoders == sum(not r.success for r in session.trials)


def test_performance_series() -> None:
    session = run_session(SCENARIOS["lapses"], seed=0)
    attribution = attribute_session(session)
    series = session_performance(session, attribution=attribution)
    n = len(session.trials)
    for name in ("success_rate", "separability", "decoder_success", "decoder_success_recent"):
        values = getattr(series, name)
        assert values.shape == (n,)
        finite = values[np.isfinite(values)]
        assert ((finite >= 0) & (finite <= 1)).all()
    assert np.isnan(series.separability[:4]).all() and np.isfinite(series.separability[10:]).all()
    assert series.separability[-1] > 0.8
    # Leaving out the failures blamed on the user can only raise the success rate.
    assert (series.decoder_success >= series.success_rate - 1e-12).all()
    users, decoders = attribution.counts("causal")
    assert (series.user_failures[-1], series.decoder_failures[-1]) == (users, decoders)
    np.testing.assert_array_equal(series.trial, np.arange(1, n + 1))
    # The array form, computing its own (causal) attribution, agrees.
    states = np.stack([r.state for r in session.trials])
    targets = np.array([r.target for r in session.trials])
    success = np.array([r.success for r in session.trials])
    again = performance_series(states, targets, success)
    np.testing.assert_array_equal(again.decoder_success, series.decoder_success)
    np.testing.assert_array_equal(again.separability, series.separability)


def test_separability_of_separable_and_of_random_states() -> None:
    states, targets, _, _ = clusters(20)
    assert separability_series(states, targets)[-1] == 1.0
    noise = np.random.default_rng(0).normal(size=states.shape)
    assert separability_series(noise, targets)[-1] < 0.8
    windowed = separability_series(states, targets, window_trials=10)
    assert np.isfinite(windowed[10:]).all()
    assert separability(noise[:25], targets[:25]) == separability_series(noise[:25], targets[:25])[-1]
    assert math.isnan(separability(states[:5], targets[:5]))  # fewer than 3 states of a target
    with pytest.raises(ValueError, match="folds"):
        separability(states, targets, folds=1)


def test_bad_input_is_a_value_error_naming_the_problem() -> None:
    states, targets, _, means = clusters(5)
    success = np.ones(len(states), dtype=bool)
    with pytest.raises(ValueError, match="form"):
        attribute_failures(states, targets, success, form="later")
    with pytest.raises(ValueError, match="targets"):
        attribute_failures(states, targets[:-1], success)
    with pytest.raises(ValueError, match="success"):
        attribute_failures(states, targets, success[:-1])
    with pytest.raises(ValueError, match="NaN"):
        attribute_failures(np.full_like(states, np.nan), targets, success)
    with pytest.raises(ValueError, match="dimension"):
        judge(means[0][:3], 0, states, targets)
    with pytest.raises(ValueError, match="min_states_per_target"):
        judge(means[0], 0, states, targets, min_states_per_target=1)
    with pytest.raises(ValueError, match="time_constant_trials"):
        judge(means[0], 0, states, targets, time_constant_trials=0.0)
    with pytest.raises(ValueError, match="target"):
        judge(means[0], -1, states, targets)
    with pytest.raises(ValueError, match="ground-truth lapse"):
        score_attributions(attribute_failures(states, targets, ~success), {}, form="hindsight")
    with pytest.raises(ValueError, match="seed"):
        validate(SCENARIOS["lapses"], seeds=())
    with pytest.raises(ValueError, match="attribute"):
        validate(SCENARIOS["lapses"], seeds=(0,), attribute=None)


# ------------------------------------------------------------------ the label-noise mixture (the app's method)
def test_the_posterior_of_a_1d_two_class_example_is_the_hand_computed_one() -> None:
    """One unit, targets at 0 and 2, unit variance, eps = 0.2 split evenly (omega = 0.5) between the other target
    and no target (whose densities are 0 here): a state at 0.5 assigned target 0 has
    P(own) = 0.8 phi(0.5) / (0.8 phi(0.5) + 0.1 phi(1.5)) = 0.281652 / 0.294604 = 0.956037."""
    from app.analysis.attribution.fits import _log_prior, _normalize
    from app.analysis.attribution.model import Covariance, component_logpdf

    unit = Covariance(np.ones(1), np.zeros((1, 0)), np.zeros(0), 1.0, 0.0)
    residuals = np.array([[[0.5 - 0.0], [0.5 - 2.0]]])  # (1 state, 2 targets, 1 unit)
    log_likelihood, weights = component_logpdf(unit, residuals, np.ones((1, 2)))
    np.testing.assert_allclose(log_likelihood, [[-0.5 * 0.25 - 0.5 * math.log(2 * math.pi), -0.5 * 2.25 - 0.9189385]])
    assert (weights == 1.0).all()  # the Gaussian (dof = inf) weighs every state alike
    none = np.array([[-np.inf, -np.inf]])  # no target (at baseline, elsewhere): density 0 at this state
    log_prior = _log_prior(np.array([0]), np.array([False]), 2, (np.array([0.2, 0.0]), 0.5, 0.5))
    np.testing.assert_allclose(np.exp(log_prior), [[0.8, 0.1, 0.05, 0.05]])
    post = _normalize(np.concatenate([log_likelihood, none], axis=1) + log_prior)
    assert post[0, 0] == pytest.approx(0.956037, abs=1e-6)
    assert (post[0, 2:] == 0.0).all()


def test_the_student_t_density_is_scipys() -> None:
    from scipy.stats import multivariate_t

    from app.analysis.attribution.model import component_logpdf, fit_covariance

    rng = np.random.default_rng(0)
    residuals = rng.normal(size=(200, 5)) @ rng.normal(size=(5, 5))
    scatter = residuals.T @ residuals
    covariance = fit_covariance(scatter, 200.0, rank=4)  # rank d - 1 of 5: the full sample covariance
    sigma = scatter / 200.0
    points = rng.normal(size=(7, 5))
    got, weights = component_logpdf(covariance, points, np.array(1.5), dof=10.0)
    expected = multivariate_t(loc=np.zeros(5), shape=1.5 * sigma, df=10.0).logpdf(points)
    np.testing.assert_allclose(got, expected, rtol=1e-8)
    m = np.einsum("ij,jk,ik->i", points, np.linalg.inv(1.5 * sigma), points)
    np.testing.assert_allclose(weights, 15.0 / (10.0 + m))


def test_the_structured_covariance_is_the_dense_one_it_states() -> None:
    """Sigma = S^1/2 (U diag(l) U' + noise (I - U U')) S^1/2: its Mahalanobis distances and log-determinant equal
    numpy's on the dense matrix, at each rank."""
    from app.analysis.attribution.model import fit_covariance

    rng = np.random.default_rng(1)
    residuals = rng.normal(size=(60, 12)) * rng.uniform(0.5, 3.0, 12) + rng.normal(size=(60, 1)) * np.arange(12)
    scatter = residuals.T @ residuals
    points = rng.normal(size=(4, 12))
    for rank in (0, 1, 3, 11):
        c = fit_covariance(scatter, 60.0, rank)
        correlation = c.basis @ np.diag(1.0 - c.shrink) @ c.basis.T  # noise / l_i on the basis
        values = c.noise / (1.0 - c.shrink)
        dense = np.diag(c.scale) @ (
            c.basis @ np.diag(values) @ c.basis.T + c.noise * (np.eye(12) - c.basis @ c.basis.T)
        )
        dense = dense @ np.diag(c.scale)
        assert correlation.shape == (12, 12)
        np.testing.assert_allclose(c.logdet, np.linalg.slogdet(dense)[1], rtol=1e-9)
        np.testing.assert_allclose(
            c.mahalanobis(points), np.einsum("ij,jk,ik->i", points, np.linalg.inv(dense), points), rtol=1e-8
        )


def test_the_rank_is_chosen_by_held_out_likelihood() -> None:
    """Independent units: the diagonal model (rank 0); a gain shared by every unit: a factor part (rank >= 1)."""
    from app.analysis.attribution.model import Scatter, select_rank

    rng = np.random.default_rng(2)
    folds = np.arange(400) % 2
    independent = rng.normal(size=(400, 20)) * rng.uniform(0.5, 2.0, 20)
    shared = independent + 1.5 * rng.normal(size=(400, 1)) * rng.uniform(0.5, 1.5, 20)
    assert select_rank(Scatter.of(independent, np.ones(400), folds)) == 0
    assert select_rank(Scatter.of(shared, np.ones(400), folds)) >= 1


def test_every_ranks_held_out_score_is_the_dense_fits() -> None:
    """``rank_scores`` scores all candidate ranks at once; each equals the held-out Gaussian log-likelihood of one
    fold's scatter under the other fold's rank-q covariance built dense (``fit_covariance``), up to a constant."""
    from app.analysis.attribution.model import Scatter, candidate_ranks, fit_covariance, rank_scores

    rng = np.random.default_rng(7)
    residuals = rng.normal(size=(300, 12)) + rng.normal(size=(300, 1)) * rng.uniform(0.5, 1.5, 12)
    scatter = Scatter.of(residuals, rng.uniform(0.5, 1.0, 300), np.arange(300) % 2)
    ranks = np.array(candidate_ranks(12))
    for fold in (0, 1):
        got = rank_scores(scatter, fold, ranks)
        for q, value in zip(ranks, got, strict=True):
            c = fit_covariance(scatter.scatter[1 - fold], float(scatter.weight[1 - fold]), int(q))
            dense = c.scale[:, None] * (c.basis * (c.noise / (1.0 - c.shrink)) @ c.basis.T + c.noise * (
                np.eye(12) - c.basis @ c.basis.T)) * c.scale[None, :]  # fmt: skip
            expected = -0.5 * (
                scatter.weight[fold] * np.linalg.slogdet(dense)[1]
                + np.trace(np.linalg.solve(dense, scatter.scatter[fold]))
            )
            assert value == pytest.approx(expected, rel=1e-9)


def observed_one_by_one(live, states, targets, success) -> Posterior:
    """Every state's posterior from ``CausalMixture.observe``, one trial at a time (a waiting success's with a later
    call, the last ones by ``waiting``), as one ``Posterior`` in trial order."""
    parts = [live.observe(states[i], int(targets[i]), bool(success[i])) for i in range(len(states))]
    parts.append(live.waiting())
    return Posterior.concatenate([part for part in parts if part is not None])


def simulated_session(n: int = 400, d: int = 10, *, seed: int = 0):
    """A session drawn from the mixture itself: two targets, 15% lapses (half toward the other target, half toward
    a third mean), a lapse fails, an engaged trial fails 20% of the time. (states, targets, success, lapse)."""
    rng = np.random.default_rng(seed)
    means = rng.normal(scale=1.2, size=(3, d))  # targets 0, 1 and the disengaged mean
    targets = rng.integers(0, 2, n)
    lapse = rng.random(n) < 0.15
    intended = np.where(lapse, np.where(rng.random(n) < 0.5, 1 - targets, 2), targets)
    states = means[intended] + rng.normal(size=(n, d))
    success = ~lapse & (rng.random(n) >= 0.2)
    return states, targets, success, lapse


def test_the_mixture_is_calibrated_on_sessions_of_its_own_model() -> None:
    """On sessions drawn from the model, both forms' posteriors are calibrated (ECE <= 0.05) and accurate, at the
    temperature the labels' predictive score chooses (``fits.label_scores``); here, where the model is right, that
    is T = 1 or near it."""
    from app.analysis.attribution import fits
    from app.experiment.scoring import expected_calibration_error

    states, targets, success, _ = simulated_session(seed=0)
    causal = fits.causal_posteriors(states, targets, success, tau=30.0, min_states=3, n_targets=2)
    hindsight = fits.hindsight_posteriors(states, targets, success, tau=30.0, min_states=3, start=causal)
    assert hindsight.temperature[0] <= 1.5 and np.median(causal.temperature[causal.enough]) <= 1.5
    for form in ("hindsight", "causal"):
        p, truth = [], []
        for seed in range(3):
            states, targets, success, lapse = simulated_session(seed=seed)
            results = attribute_failures(states, targets, success, form=form)
            p += [r.p_user for r in results if r.determined]
            truth += [bool(lapse[r.trial - 1]) for r in results if r.determined]
        p, truth = np.array(p), np.array(truth)
        assert len(p) > 250
        assert expected_calibration_error(p, truth) <= 0.05
        assert 0.5 * (np.mean(p[truth] > 0.5) + np.mean(p[~truth] <= 0.5)) >= 0.95


def test_the_causal_mixture_is_a_fit_of_the_trials_before_t_within_its_bound() -> None:
    """The online fit against a from-scratch EM of the trials up to t (t left out of its own means exactly): the
    same verdict on nearly every failure and p_user within CAUSAL_BOUND on most (the online fit never revises a
    past posterior)."""
    from app.analysis.attribution.fits import CAUSAL_BOUND, CausalMixture, hindsight_posteriors

    states, targets, success, _ = simulated_session(160, seed=4)
    live = CausalMixture(tau=30.0, min_states=3)
    differences, agree = [], []
    for i in range(len(states)):
        resolved = live.observe(states[i], int(targets[i]), bool(success[i]))
        if success[i] or not resolved.enough[-1]:  # a failure is resolved at once, last
            continue
        batch = hindsight_posteriors(states[: i + 1], targets[: i + 1], success[: i + 1], tau=30.0, min_states=3)
        p_online, p_batch = 1.0 - resolved.post[-1, targets[i]], 1.0 - batch.post[i, targets[i]]
        differences.append(abs(p_online - p_batch))
        agree.append((p_online > 0.5) == (p_batch > 0.5))
    assert len(differences) > 20
    assert np.mean(np.array(differences) < CAUSAL_BOUND) >= 0.85
    assert np.mean(agree) >= 0.95


def test_the_causal_mixture_uses_only_the_past() -> None:
    states, targets, success, _ = simulated_session(120, seed=5)
    first = attribute_failures(states, targets, success, form="causal")
    later = states.copy()
    later[80:] += 20.0
    again = attribute_failures(later, targets, success, form="causal")
    assert [a for a in first if a.trial <= 80] == [a for a in again if a.trial <= 80]


def test_the_undetermined_rule_and_the_calibration_error() -> None:
    from app.analysis.attribution.verdict import PRIOR_P_USER, is_undetermined, verdict
    from app.experiment.scoring import expected_calibration_error, reliability_figure

    assert is_undetermined(0.55, enough_data=True) and is_undetermined(0.99, enough_data=False)
    assert not is_undetermined(0.7, enough_data=True)
    few = verdict(3, 0, "causal", 0.9, enough_data=False)
    assert (few.attribution, few.p_user, few.determined, few.evidence) == (
        DECODER,
        PRIOR_P_USER,
        False,
        "too_few_states",
    )
    near = verdict(9, 1, "hindsight", 0.55)
    assert near.attribution == USER and not near.determined and near.confidence == pytest.approx(0.55)
    # Two bins: [0.1: 2 failures, 1 lapse] -> |0.1 - 0.5| * 2/4; [0.9: 2 failures, 2 lapses] -> |0.9 - 1| * 2/4.
    assert expected_calibration_error([0.1, 0.1, 0.9, 0.9], [True, False, True, True]) == pytest.approx(0.25)
    figure = reliability_figure({"hindsight": ([0.1, 0.9], [False, True])}, title="t")
    assert type(figure).__name__ == "Figure" and figure.canvas.get_width_height()[0] > 0


def test_the_mixture_through_the_public_api_on_a_simulated_session() -> None:
    session = run_session(SCENARIOS["lapses"], seed=1)
    states, targets, success, numbers = session_arrays(session)
    lapse = {r.trial: r.lapse for r in session.trials}
    for form in ("hindsight", "causal"):
        results = attribute_failures(states, targets, success, form=form, trials=numbers)
        assert [r.trial for r in results] == [int(t) for t in numbers[~success]]
        assert all(r.form == form and 0.0 <= r.p_user <= 1.0 for r in results)
        assert all(r.evidence in ("own_target", "no_target", "other_target", "too_few_states") for r in results)
        assert score_attributions(results, lapse, form=form).balanced_accuracy >= 0.9
    with pytest.raises(ValueError, match="forms"):
        attribute_forms(states, targets, success, forms=("later",))
    with pytest.raises(ValueError, match="forms"):
        attribute_forms(states, targets, success, forms=())


def test_the_two_sided_time_weighted_sums_are_the_brute_force_ones() -> None:
    from app.analysis.attribution.fits import _two_sided

    rng = np.random.default_rng(3)
    for n in (1, 31, 32, 100):
        values = rng.normal(size=(n, 3, 2))
        kernel = 0.9 ** np.abs(np.arange(n)[:, None] - np.arange(n)[None, :]) - np.eye(n)
        np.testing.assert_allclose(_two_sided(values, 0.9), np.einsum("ts,skd->tkd", kernel, values), atol=1e-12)
        single = _two_sided(values.astype(np.float32), 0.9)  # the hindsight's (n, K, d) sums: single precision
        assert single.dtype == np.float32
        np.testing.assert_allclose(single, np.einsum("ts,skd->tkd", kernel, values), rtol=1e-4, atol=1e-5)
        # the class sums of weights (n, K) times states (n, d), formed in kept buffers: a second call on other values
        # of the same shape reuses them and owes nothing to the first
        work = {}
        for _ in range(2):
            weights, states = rng.random((n, 3)), rng.normal(size=(n, 4))
            expected = np.einsum("ts,sk,sd->tkd", kernel, weights, states)
            np.testing.assert_allclose(_two_sided(weights, 0.9, states=states, work=work), expected, atol=1e-12)
        assert work["stacked"].shape[2:] == (3, 4)


def test_a_warm_started_covariance_update_is_the_eigendecomposition() -> None:
    """Block power iterations from the basis of a nearby scatter give the same leading eigenvectors (within the
    eigengap's contraction) as a fresh eigendecomposition."""
    from app.analysis.attribution.model import fit_covariance

    rng = np.random.default_rng(4)
    loadings = rng.normal(size=(40, 2)) * 2.0
    residuals = rng.normal(size=(500, 2)) @ loadings.T + rng.normal(size=(500, 40))
    earlier, scatter = residuals[:450].T @ residuals[:450], residuals.T @ residuals
    start = fit_covariance(earlier, 450.0, 2).basis
    fresh, warm = fit_covariance(scatter, 500.0, 2), fit_covariance(scatter, 500.0, 2, start=start)
    np.testing.assert_allclose(np.abs(fresh.basis.T @ warm.basis), np.eye(2), atol=1e-4)
    assert warm.logdet == pytest.approx(fresh.logdet, rel=1e-6)
    points = rng.normal(size=(5, 40))
    np.testing.assert_allclose(warm.mahalanobis(points), fresh.mahalanobis(points), rtol=1e-4)


def test_the_causal_pass_in_blocks_is_the_trial_by_trial_fit(monkeypatch: pytest.MonkeyPatch) -> None:
    """``causal_posteriors`` takes the states in blocks (the covariance and rates of the trials before the block);
    ``CausalMixture.observe``, one trial at a time, judges its pending block the same way: the same posterior of
    every state, bit for bit, and the same temperature."""
    from app.analysis.attribution import fits
    from app.analysis.attribution.fits import CausalMixture, causal_posteriors
    from app.analysis.attribution.model import planar_means

    states, targets, success, _ = simulated_session(600, seed=6)
    blocks = causal_posteriors(states, targets, success, tau=30.0, min_states=3, n_targets=2)
    live = CausalMixture(tau=30.0, min_states=3, n_targets=2)
    single = observed_one_by_one(live, states, targets, success)
    judged = np.flatnonzero(single.enough)
    assert len(single.enough) == len(states) and len(judged) > 500
    np.testing.assert_array_equal(single.enough, blocks.enough)
    np.testing.assert_array_equal(single.post[judged], blocks.post[judged])
    np.testing.assert_array_equal(single.p_user[judged], blocks.p_user[judged])
    np.testing.assert_array_equal(single.temperature[judged], blocks.temperature[judged])
    assert live.block_size() > 1  # the blocks were longer than one trial: the pending block was judged unlearnt

    # 8 targets: the class means on the plane, its projection kept for the block's re-judgings (the batch pass
    # here computes it afresh at every call), 30 units
    def fresh_plane(means, scale, plane, *, out=None, projection=None):
        return planar_means(means, scale, plane, out=out)

    for planar in (True, False):
        states8, targets8, success8, _ = _eight_target_session(planar, seed=3)
        with monkeypatch.context() as patch:
            patch.setattr(fits, "planar_means", fresh_plane)
            blocks8 = causal_posteriors(states8, targets8, success8, tau=30.0, min_states=3, n_targets=8)
        single8 = observed_one_by_one(CausalMixture(tau=30.0, min_states=3, n_targets=8), states8, targets8, success8)
        np.testing.assert_array_equal(single8.enough, blocks8.enough)
        np.testing.assert_array_equal(single8.post, blocks8.post)
        np.testing.assert_array_equal(single8.temperature, blocks8.temperature)
    # the trials before the first judged one form one block: exactly the blocks of one there
    first = judged[0]
    assert blocks.enough[first] and not blocks.enough[:first].any() and first > 1
    early = CausalMixture(tau=30.0, min_states=3, n_targets=2)
    for i in range(first):
        early.observe_block(states[i : i + 1], targets[i : i + 1], success[i : i + 1])
    merged = CausalMixture(tau=30.0, min_states=3, n_targets=2)
    merged.observe_block(states[:first], targets[:first], success[:first])
    np.testing.assert_allclose(merged.sums, early.sums, rtol=1e-12)
    np.testing.assert_allclose(merged.scatter.scatter, early.scatter.scatter, rtol=1e-10, atol=1e-12)
    # live, the leading block stays pending (nothing learnt) until the first judgeable trial, then is learnt whole
    leading = CausalMixture(tau=30.0, min_states=3, n_targets=2)
    for i in range(first):
        resolved = leading.observe(states[i], int(targets[i]), bool(success[i]))
        assert resolved is None or not resolved.enough.any()
    assert leading.n == 0 and not leading.label_scores.any()
    assert merged.block_size() == 1  # so the first judged trial is then a block of its own, learnt at once
    merged.observe_block(states[first : first + 1], targets[first : first + 1], success[first : first + 1])
    leading.observe(states[first], int(targets[first]), bool(success[first]))
    assert leading.n == first + 1
    np.testing.assert_array_equal(leading.sums, merged.sums)


def test_the_temperature_is_the_one_that_best_predicts_the_labels() -> None:
    """``label_scores`` is log P_T(y | x, s) of the label-noise model, worked by hand for one state: two targets,
    no-target densities 0, eps = 0.2 of which omega = 0.5 to the other target: P(y = 0 | x) is proportional to
    0.8 L0 + 0.1 L1 and P(y = 1 | x) to 0.8 L1 + 0.1 L0, L_j = p(x | j)^(1/T)."""
    from app.analysis.attribution.fits import TEMPERATURES, label_scores

    log_likelihood = np.array([[-1.0, -3.0, -np.inf, -np.inf]])
    got = label_scores(log_likelihood, np.array([0]), np.array([False]), (np.array([0.2, 0.0]), 0.5, 0.5))
    for t, value in zip(TEMPERATURES, got[0], strict=True):
        l0, l1 = math.exp(-1.0 / t), math.exp(-3.0 / t)
        assert value == pytest.approx(math.log((0.8 * l0 + 0.1 * l1) / (0.9 * l0 + 0.9 * l1)), rel=1e-9)


def test_the_causal_temperature_is_chosen_by_the_earlier_successes_labels_only() -> None:
    """The causal pass scores the labels once per session (``CausalMixture.temperatures``); each trial's temperature
    is the best by the label scores of the judged successes before it, each under the rates it was judged with:
    recomputed here trial by trial from the pass's own log-likelihoods and ``label_scores``."""
    from app.analysis.attribution.fits import TEMPERATURES, CausalMixture, label_scores

    states, targets, success, _ = simulated_session(300, seed=8)
    live = CausalMixture(tau=30.0, min_states=3, n_targets=2)
    parts, at = [], 0
    while at < len(states):
        stop = min(len(states), at + live.block_size())
        parts.append(live.observe_block(states[at:stop], targets[at:stop], success[at:stop]))
        at = stop
    _, log_likelihood, _, enough, rate_rows = (np.concatenate(p) for p in zip(*parts, strict=True))
    got = live.temperatures(log_likelihood, targets, success, enough, rate_rows)
    total = np.zeros(len(TEMPERATURES))
    for i in range(len(states)):
        assert got[i] == TEMPERATURES[total.argmax()]
        if enough[i] and success[i]:
            eps, omega, rho = rate_rows[i]
            rates = (np.array([0.0, eps]), float(omega), float(rho))
            total += label_scores(log_likelihood[i : i + 1], targets[i : i + 1], success[i : i + 1], rates)[0]
    assert enough.sum() > 250


def test_a_long_leading_block_is_capped_live_and_in_batch_alike() -> None:
    """A session whose first half is of one target has no judgeable trial until the second target has enough
    states: the leading block stops at ``LEADING_BLOCK_MAX_TRIALS`` in both paths (bounded work per trial, also for a
    single-target session that never has enough data), and the live posteriors still equal the batch ones."""
    from app.analysis.attribution.fits import LEADING_BLOCK_MAX_TRIALS, CausalMixture, causal_posteriors

    states, targets, success, _ = simulated_session(700, seed=4)
    order = np.argsort(targets != 0, kind="stable")  # target 0's trials first, then target 1's
    states, targets, success = states[order], targets[order], success[order]
    assert (targets[: LEADING_BLOCK_MAX_TRIALS + 1] == 0).all()
    blocks = causal_posteriors(states, targets, success, tau=30.0, min_states=3, n_targets=2)
    live = CausalMixture(tau=30.0, min_states=3, n_targets=2)
    longest = 0
    parts = []
    for i in range(len(states)):
        parts.append(live.observe(states[i], int(targets[i]), bool(success[i])))
        longest = max(longest, len(live._pending))
    parts.append(live.waiting())
    single = Posterior.concatenate([part for part in parts if part is not None])
    assert longest <= LEADING_BLOCK_MAX_TRIALS and len(single.enough) == len(states)
    judged = np.flatnonzero(single.enough)
    assert judged.size and (single.enough == blocks.enough).all()
    np.testing.assert_array_equal(single.p_user[judged], blocks.p_user[judged])
    np.testing.assert_array_equal(single.temperature[judged], blocks.temperature[judged])


def test_the_folds_added_at_once_are_the_folds_added_one_by_one() -> None:
    """``Scatter.add_folds`` (one batched product of rows already scaled by their weights' roots) against
    ``add_rows`` per fold (the weights applied there), dense and diagonal."""
    from app.analysis.attribution.model import Scatter

    rng = np.random.default_rng(8)
    rows, weights, folds = rng.normal(size=(9, 6)), rng.random(9), rng.integers(0, 2, 9)
    for wide in (False, True):
        at_once, by_fold = Scatter.empty(6), Scatter.empty(6)
        if wide:  # the diagonal alone, as for states wider than DENSE_MAX_UNITS
            at_once, by_fold = (Scatter(np.zeros((2, 6)), np.zeros(2)) for _ in range(2))
        at_once.add_folds(rows, weights, folds)
        for f in (0, 1):
            w = weights[folds == f]
            by_fold.add_rows(rows[folds == f] / np.sqrt(w)[:, None], w, f)
        np.testing.assert_allclose(at_once.scatter, by_fold.scatter, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(at_once.weight, by_fold.weight, rtol=1e-12)


def test_the_planar_means_in_place_are_the_planar_means() -> None:
    """``planar_means`` with ``out`` the means themselves (the plane a view of them) gives the allocated result;
    with 3 classes or fewer the means are left as they are."""
    from app.analysis.attribution.model import planar_means

    rng = np.random.default_rng(9)
    means, scale = rng.normal(size=(5, 8, 12)), rng.uniform(0.5, 2.0, 12)
    expected = planar_means(means, scale, means[0])
    in_place = means.copy()
    assert planar_means(in_place, scale, in_place[0], out=in_place) is in_place
    np.testing.assert_array_equal(in_place, expected)
    few = rng.normal(size=(5, 3, 12))
    np.testing.assert_array_equal(planar_means(few, scale, few[0], out=np.empty_like(few)), few)
    with pytest.raises(ValueError, match="C-contiguous"):
        planar_means(means, scale, means[0], out=np.empty((12, 8, 5)).T)
