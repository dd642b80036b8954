"""The simulated subject: rate statistics, lapses, co-adaptation, drift, reorganization, configuration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.subject import (
    CoadaptationConfig,
    DriftConfig,
    LapseConfig,
    PopulationConfig,
    ReorganizationConfig,
    Subject,
    SubjectConfig,
)

TWO_TARGETS = (math.pi, 0.0)
FOUR_TARGETS = (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)


def quiet(population: PopulationConfig | None = None, **sections: object) -> SubjectConfig:
    """A stationary subject: no lapses, no drift, constant gain 1 (unless overridden)."""
    base = {
        "population": population or PopulationConfig(),
        "coadaptation": CoadaptationConfig.constant(1.0),
        "lapses": LapseConfig(rate=0.0, mean_run_trials=1.0),
        "drift": DriftConfig(sd_hz_per_trial=0.0),
    }
    base.update(sections)
    return SubjectConfig(**base)  # type: ignore[arg-type]


# -- population and spike statistics ------------------------------------------------------------------------------


def test_population_draws_match_configured_distribution() -> None:
    pop = PopulationConfig(
        n_neurons=4000,
        baseline_rate_hz=10.0,
        baseline_spread_hz=3.0,
        modulation_depth_hz=14.0,
        depth_spread_hz=4.0,
        untuned_share=0.25,
    )
    subject = Subject(quiet(pop), target_angles_rad=TWO_TARGETS, rng=1)
    baseline, depth = subject.baseline_hz, subject.depth_hz
    n = pop.n_neurons
    assert abs(baseline.mean() - 10.0) < 5 * 3.0 / math.sqrt(n)
    assert abs(baseline.std() - 3.0) < 0.15
    tuned = depth > 0
    assert int((~tuned).sum()) == round(0.25 * n)
    assert abs(depth[tuned].mean() - 14.0) < 5 * 4.0 / math.sqrt(tuned.sum())
    assert abs(depth[tuned].std() - 4.0) < 0.2
    # Preferred directions uniform on the circle: the mean resultant length is ~1/sqrt(n).
    assert abs(np.exp(1j * subject.preferred_direction_rad).mean()) < 4 / math.sqrt(n)


def test_expected_rates_follow_cosine_tuning_with_floor() -> None:
    subject = Subject(quiet(), target_angles_rad=TWO_TARGETS, rng=2)
    b, d, phi = subject.baseline_hz, subject.depth_hz, subject.preferred_direction_rad
    for theta in (0.0, 1.0, math.pi):
        expected = np.maximum(0.0, b + d * np.cos(theta - phi))
        np.testing.assert_allclose(subject.expected_rates_hz(theta), expected)
    np.testing.assert_allclose(subject.expected_rates_hz(None), b)
    np.testing.assert_allclose(subject.tuning_hz(), d[:, None] * np.cos(np.array(TWO_TARGETS)[None, :] - phi[:, None]))
    # With depth 14 > baseline 10 some channel-direction pairs must hit the floor: check it is exercised.
    assert np.any(b + d * np.cos(0.0 - phi) < 0) or np.any(b + d * np.cos(math.pi - phi) < 0)


@pytest.mark.parametrize("fano", [1.0, 2.5])
def test_spike_counts_mean_and_fano_factor(fano: float) -> None:
    window = 2.0
    pop = PopulationConfig(n_neurons=30, fano_factor=fano)
    subject = Subject(quiet(pop), target_angles_rad=TWO_TARGETS, rng=3)
    n_trials = 4000
    for direction in (math.pi, 0.0, None):
        expected_counts = subject.expected_rates_hz(direction) * window
        rates = np.stack([subject.sample_rates_hz(direction, window_secs=window) for _ in range(n_trials)])
        assert rates.dtype == np.float64 and rates.shape == (n_trials, 30)
        counts = rates * window
        # The state is counts / window: integer counts, not normalized.
        np.testing.assert_allclose(counts, np.round(counts))
        se = np.sqrt(fano * expected_counts / n_trials)
        assert np.all(np.abs(counts.mean(0) - expected_counts) <= 5 * se + 1e-12)
        busy = expected_counts > 10
        assert busy.sum() >= 10
        observed_fano = counts[:, busy].var(0, ddof=1) / counts[:, busy].mean(0)
        assert abs(np.median(observed_fano) - fano) < 0.1 * fano
        assert np.all(np.abs(observed_fano - fano) < 0.35 * fano)
        silent = expected_counts == 0
        assert np.all(counts[:, silent] == 0)


def test_poisson_and_overdispersed_differ() -> None:
    rates = {}
    for fano in (1.0, 3.0):
        subject = Subject(quiet(PopulationConfig(fano_factor=fano)), target_angles_rad=TWO_TARGETS, rng=4)
        rates[fano] = np.stack([subject.sample_rates_hz(0.0, window_secs=2.0) for _ in range(2000)])
    assert rates[3.0].var(0).sum() > 2.0 * rates[1.0].var(0).sum()


def test_states_are_clipped_at_max_rate() -> None:
    pop = PopulationConfig(
        n_neurons=5, baseline_rate_hz=90.0, baseline_spread_hz=0.0, modulation_depth_hz=0.0, max_rate_hz=100.0
    )
    subject = Subject(quiet(pop), target_angles_rad=TWO_TARGETS, rng=5)
    rates = np.stack([subject.sample_rates_hz(None, window_secs=0.1) for _ in range(500)])
    assert rates.max() == 100.0


# -- lapses -------------------------------------------------------------------------------------------------------


def run_lengths(flags: np.ndarray) -> np.ndarray:
    padded = np.concatenate([[False], flags, [False]]).astype(np.int8)
    edges = np.diff(padded)
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_lapse_rate_and_mean_run_length_match_parameters() -> None:
    lapses = LapseConfig(rate=0.2, mean_run_trials=3.0, wrong_target_share=0.7)
    # Independent of the config's own properties: P(E->D) = p / (L (1 - p)), engaged runs last 1 / P(E->D).
    p_ed, p_de = 0.2 / (3.0 * 0.8), 1.0 / 3.0
    assert lapses.p_engaged_to_distracted == pytest.approx(p_ed)
    assert lapses.mean_engaged_run_trials == pytest.approx(1.0 / p_ed)
    subject = Subject(quiet(lapses=lapses), target_angles_rad=TWO_TARGETS, rng=6)
    n = 100_000
    trials = [subject.begin_trial(k % 2) for k in range(n)]
    flags = np.array([t.lapse for t in trials])
    # SE of the rate, inflated by the chain's autocorrelation (1 + rho) / (1 - rho).
    rho = 1.0 - p_ed - p_de
    se_rate = math.sqrt(0.2 * 0.8 / n * (1 + rho) / (1 - rho))
    assert abs(flags.mean() - 0.2) < 4 * se_rate
    lapse_runs = run_lengths(flags)
    se_run = math.sqrt(3.0 * 2.0) / math.sqrt(lapse_runs.size)  # geometric: var = L (L - 1)
    assert abs(lapse_runs.mean() - 3.0) < 4 * se_run
    engaged_runs = run_lengths(~flags)
    assert abs(engaged_runs.mean() - 1.0 / p_ed) < 0.04 / p_ed
    # Clustering: a lapse is far more likely right after a lapse than after an engaged trial.
    after_lapse = flags[1:][flags[:-1]].mean()
    after_engaged = flags[1:][~flags[:-1]].mean()
    assert abs(after_lapse - (1 - p_de)) < 0.015
    assert abs(after_engaged - p_ed) < 0.004
    kinds = np.array([t.lapse_kind for t in trials])
    assert set(kinds[~flags]) == {"none"}
    assert abs((kinds[flags] == "wrong_target").mean() - 0.7) < 0.02
    for t in trials[:2000]:
        if t.lapse_kind == "wrong_target":
            assert t.intended_target == 1 - t.target
        elif t.lapse_kind == "baseline":
            assert t.intended_target is None
        else:
            assert t.intended_target == t.target


def test_first_trial_lapses_at_the_stationary_rate() -> None:
    lapses = LapseConfig(rate=0.3, mean_run_trials=2.0)
    first = [
        Subject(quiet(lapses=lapses), target_angles_rad=TWO_TARGETS, rng=s).begin_trial(0).lapse for s in range(600)
    ]
    assert abs(np.mean(first) - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 600)


def test_wrong_target_lapse_picks_uniformly_among_wrong_targets() -> None:
    lapses = LapseConfig(rate=0.5, mean_run_trials=2.0, wrong_target_share=1.0)
    subject = Subject(quiet(lapses=lapses), target_angles_rad=FOUR_TARGETS, rng=7)
    picks = [subject.begin_trial(2).intended_target for _ in range(6000)]
    wrong = np.array([p for p in picks if p != 2])
    assert set(wrong.tolist()) == {0, 1, 3}
    shares = np.bincount(wrong, minlength=4)[[0, 1, 3]] / wrong.size
    assert np.all(np.abs(shares - 1 / 3) < 0.03)


def test_lapsed_states_resemble_wrong_target_or_baseline() -> None:
    subject = Subject(quiet(), target_angles_rad=TWO_TARGETS, rng=8)
    trial = subject.begin_trial(0, lapse_kind="wrong_target")
    assert trial.lapse and trial.intended_target == 1
    mean = np.mean([subject.trial_rates_hz(trial, window_secs=2.0) for _ in range(2000)], axis=0)
    np.testing.assert_allclose(mean, subject.expected_rates_hz(TWO_TARGETS[1]), atol=0.6)
    trial = subject.begin_trial(0, lapse_kind="baseline")
    assert trial.lapse and trial.intended_target is None
    mean = np.mean([subject.trial_rates_hz(trial, window_secs=2.0) for _ in range(2000)], axis=0)
    np.testing.assert_allclose(mean, subject.baseline_hz, atol=0.6)


def test_engaged_from_start_forces_the_first_trials() -> None:
    lapses = LapseConfig(rate=0.6, mean_run_trials=4.0, engaged_from_start=5)
    lapsed_at = np.zeros(8)
    for seed in range(200):
        subject = Subject(quiet(lapses=lapses), target_angles_rad=TWO_TARGETS, rng=seed)
        lapsed_at += [subject.begin_trial(0).lapse for _ in range(8)]
    assert np.all(lapsed_at[:5] == 0)
    # Trial 5 starts from "engaged": lapses with P(engaged -> distracted).
    assert abs(lapsed_at[5] / 200 - lapses.p_engaged_to_distracted) < 0.12
    assert lapsed_at[7] > lapsed_at[5]


def test_forcing_a_lapse_does_not_shift_later_draws() -> None:
    cfg = SubjectConfig(lapses=LapseConfig(rate=0.3, mean_run_trials=2.0))
    a = Subject(cfg, target_angles_rad=TWO_TARGETS, rng=9)
    b = Subject(cfg, target_angles_rad=TWO_TARGETS, rng=9)
    a.begin_trial(0)
    b.begin_trial(0, lapse_kind="baseline")
    a.begin_trial(1, lapse_kind="none")
    b.begin_trial(1, lapse_kind="none")
    # Same chain state (engaged) after trial 1, same lapse stream position: identical from here on.
    assert [a.begin_trial(k % 2) for k in range(50)] == [b.begin_trial(k % 2) for k in range(50)]


# -- co-adaptation ------------------------------------------------------------------------------------------------


def test_gain_grows_with_rewards_and_fades_after_failure_runs() -> None:
    coadapt = CoadaptationConfig(
        initial_gain=0.2, max_gain=1.0, learning_trials=50.0, fade_after_failures=3, fade_share=0.25
    )
    subject = Subject(SubjectConfig(coadaptation=coadapt), target_angles_rad=TWO_TARGETS, rng=10)
    assert subject.gain == pytest.approx(0.2)
    gains = []
    for _ in range(100):
        subject.feedback(True)
        gains.append(subject.gain)
    assert np.all(np.diff(gains) > 0)
    assert gains[49] == pytest.approx(1.0 - 0.8 * math.exp(-1.0))
    # Isolated failures between successes do not fade.
    subject.feedback(False)
    subject.feedback(False)
    assert subject.gain == pytest.approx(gains[-1])
    subject.feedback(True)
    assert subject.experience_trials == pytest.approx(101.0)
    # A run: the third failure and each one after it lose a quarter of the experience.
    for _ in range(2):
        subject.feedback(False)
    assert subject.experience_trials == pytest.approx(101.0)
    subject.feedback(False)
    assert subject.experience_trials == pytest.approx(101.0 * 0.75)
    subject.feedback(False)
    assert subject.experience_trials == pytest.approx(101.0 * 0.75**2)
    assert subject.gain < gains[-1]
    assert subject.gain == pytest.approx(coadapt.gain(101.0 * 0.75**2))
    # The anchor a(t) = a_base (1 - exp(-t / 50)) is the initial_gain = 0 case.
    anchor = CoadaptationConfig(initial_gain=0.0, max_gain=0.9)
    assert anchor.gain(50.0) == pytest.approx(0.9 * (1 - math.exp(-1.0)))


def test_gain_scales_the_modulation_depth() -> None:
    cfg = quiet(coadaptation=CoadaptationConfig(initial_gain=0.3, max_gain=1.0))
    subject = Subject(cfg, target_angles_rad=TWO_TARGETS, rng=11)
    low = subject.tuning_hz()
    for _ in range(200):
        subject.feedback(True)
    high = subject.tuning_hz()
    np.testing.assert_allclose(high * 0.3, low * subject.gain)
    trial = subject.begin_trial(1)
    assert trial.gain == subject.gain


def test_constant_coadaptation_never_changes() -> None:
    subject = Subject(SubjectConfig(coadaptation=CoadaptationConfig.constant(0.7)), target_angles_rad=TWO_TARGETS)
    for ok in [True] * 10 + [False] * 10:
        subject.feedback(ok)
    assert subject.gain == pytest.approx(0.7)


# -- drift --------------------------------------------------------------------------------------------------------


def test_random_walk_drift_steps_have_the_configured_sd() -> None:
    cfg = SubjectConfig(drift=DriftConfig(sd_hz_per_trial=0.2, reversion_trials=math.inf))
    subject = Subject(cfg, target_angles_rad=TWO_TARGETS, rng=12)
    baselines = []
    for k in range(2000):
        subject.begin_trial(k % 2)
        baselines.append(subject.baseline_hz)
    steps = np.diff(np.array(baselines), axis=0)
    assert abs(steps.std() - 0.2) < 0.01
    assert abs(steps.mean()) < 0.01


def test_mean_reverting_drift_stays_bounded() -> None:
    drift = DriftConfig(sd_hz_per_trial=0.3, reversion_trials=20.0)
    subject = Subject(SubjectConfig(drift=drift), target_angles_rad=TWO_TARGETS, rng=13)
    start = subject.baseline_hz
    offsets = []
    for k in range(6000):
        subject.begin_trial(k % 2)
        offsets.append(subject.baseline_hz - start)
    stationary_sd = 0.3 / math.sqrt(1 - drift.rho**2)
    assert abs(np.array(offsets[500:]).std() - stationary_sd) < 0.1 * stationary_sd


# -- reorganization -----------------------------------------------------------------------------------------------


def test_reorganization_changes_what_it_says() -> None:
    pop = PopulationConfig(n_neurons=20, silent_share=0.25)
    reorg = ReorganizationConfig(at_trial=10, drop_share=0.25, permute_share=0.3, appear_share=0.2)
    subject = Subject(quiet(pop, reorganization=reorg), target_angles_rad=TWO_TARGETS, rng=14)
    silent_before = ~subject.active
    assert silent_before.sum() == 5
    assert np.all(subject.depth_hz[silent_before] == 0) and np.all(subject.tuning_hz()[silent_before] == 0)
    for k in range(10):
        subject.begin_trial(k % 2)
        assert np.all(subject.sample_rates_hz(0.0, window_secs=2.0)[silent_before] == 0)
    assert subject.reorganization is None
    phi0, depth0, base0, active0 = (
        subject.preferred_direction_rad,
        subject.depth_hz,
        subject.baseline_hz,
        subject.active,
    )
    subject.begin_trial(0)
    event = subject.reorganization
    assert event is not None and event.trial == 10
    dropped, permuted, appeared = (np.array(x, dtype=int) for x in (event.dropped, event.permuted, event.appeared))
    assert (dropped.size, permuted.size, appeared.size) == (5, 6, 4)
    assert len({*event.dropped, *event.permuted, *event.appeared}) == 15
    assert np.all(active0[dropped]) and np.all(active0[permuted]) and np.all(~active0[appeared])

    samples = np.stack([subject.sample_rates_hz(d, window_secs=2.0) for d in np.linspace(0, 6, 300)])
    assert samples.shape[1] == 20
    # Dropped channels are silent.
    assert np.all(samples[:, dropped] == 0) and not np.any(subject.active[dropped])
    # Permuted channels carry another permuted channel's former tuning, none its own.
    source = np.array(event.permutation, dtype=int)
    assert sorted(source.tolist()) == sorted(permuted.tolist())
    assert np.all(source != permuted)
    np.testing.assert_array_equal(subject.preferred_direction_rad[permuted], phi0[source])
    np.testing.assert_array_equal(subject.depth_hz[permuted], depth0[source])
    np.testing.assert_array_equal(subject.baseline_hz[permuted], base0[permuted])
    # Appeared channels fire now.
    assert np.all(subject.active[appeared]) and np.all(samples[:, appeared].mean(0) > 0)
    # Everything else is untouched.
    others = np.setdiff1d(np.arange(20), np.concatenate([dropped, permuted, appeared]))
    for before, after in (
        (phi0, subject.preferred_direction_rad),
        (depth0, subject.depth_hz),
        (base0, subject.baseline_hz),
        (active0, subject.active),
    ):
        np.testing.assert_array_equal(after[others], before[others])


def test_permutation_is_always_a_derangement() -> None:
    reorg = ReorganizationConfig(at_trial=0, permute_share=0.3)
    for seed in range(40):
        subject = Subject(quiet(reorganization=reorg), target_angles_rad=TWO_TARGETS, rng=seed)
        phi0 = subject.preferred_direction_rad
        subject.begin_trial(0)
        event = subject.reorganization
        assert event is not None
        permuted, source = np.array(event.permuted), np.array(event.permutation)
        assert np.all(source != permuted) and sorted(source.tolist()) == sorted(permuted.tolist())
        np.testing.assert_array_equal(subject.preferred_direction_rad[permuted], phi0[source])


def test_reorganization_halving_inputs_like_pohlmeyer() -> None:
    reorg = ReorganizationConfig(at_trial=0, drop_share=0.5)
    subject = Subject(quiet(reorganization=reorg), target_angles_rad=TWO_TARGETS, rng=15)
    subject.begin_trial(0)
    assert subject.active.sum() == 7
    assert subject.sample_rates_hz(0.0, window_secs=2.0).shape == (14,)


# -- configuration ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("factory", "name"),
    [
        (lambda: PopulationConfig(n_neurons=0), "n_neurons"),
        (lambda: PopulationConfig(baseline_rate_hz=-1.0), "baseline_rate_hz"),
        (lambda: PopulationConfig(modulation_depth_hz=-2.0), "modulation_depth_hz"),
        (lambda: PopulationConfig(baseline_spread_hz=-0.1), "baseline_spread_hz"),
        (lambda: PopulationConfig(untuned_share=1.5), "untuned_share"),
        (lambda: PopulationConfig(silent_share=-0.1), "silent_share"),
        (lambda: PopulationConfig(fano_factor=0.5), "fano_factor"),
        (lambda: PopulationConfig(max_rate_hz=20.0), "max_rate_hz"),
        (lambda: CoadaptationConfig(initial_gain=2.0, max_gain=1.0), "initial_gain"),
        (lambda: CoadaptationConfig(max_gain=-1.0, initial_gain=0.0), "max_gain"),
        (lambda: CoadaptationConfig(learning_trials=0.0), "learning_trials"),
        (lambda: CoadaptationConfig(fade_after_failures=0), "fade_after_failures"),
        (lambda: CoadaptationConfig(fade_share=1.2), "fade_share"),
        (lambda: LapseConfig(rate=1.0), "rate"),
        (lambda: LapseConfig(rate=-0.1), "rate"),
        (lambda: LapseConfig(mean_run_trials=0.5), "mean_run_trials"),
        (lambda: LapseConfig(rate=0.9, mean_run_trials=2.0), "mean_run_trials"),
        (lambda: LapseConfig(wrong_target_share=2.0), "wrong_target_share"),
        (lambda: LapseConfig(engaged_from_start=-1), "engaged_from_start"),
        (lambda: DriftConfig(sd_hz_per_trial=-1.0), "sd_hz_per_trial"),
        (lambda: DriftConfig(reversion_trials=0.0), "reversion_trials"),
        (lambda: ReorganizationConfig(at_trial=-1), "at_trial"),
        (lambda: ReorganizationConfig(drop_share=-0.1), "drop_share"),
        (lambda: ReorganizationConfig(permute_share=1.1), "permute_share"),
        (lambda: SubjectConfig(reorganization=ReorganizationConfig(appear_share=0.5)), "appear_share"),
        (lambda: SubjectConfig(reorganization=ReorganizationConfig(drop_share=0.6, permute_share=0.6)), "drop_share"),
        (lambda: SubjectConfig(reorganization=ReorganizationConfig(permute_share=0.07)), "permute_share"),
    ],
)
def test_bad_configuration_raises_value_error_naming_the_parameter(factory, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        factory()


def test_subject_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="target_angles_rad"):
        Subject(target_angles_rad=[0.0])
    subject = Subject(target_angles_rad=TWO_TARGETS, rng=0)
    with pytest.raises(ValueError, match="target"):
        subject.begin_trial(2)
    with pytest.raises(ValueError, match="lapse_kind"):
        subject.begin_trial(0, lapse_kind="asleep")
    with pytest.raises(ValueError, match="window_secs"):
        subject.sample_rates_hz(0.0, window_secs=0.0)


def test_config_dict_round_trip_and_merge() -> None:
    cfg = SubjectConfig(lapses=LapseConfig(rate=0.2, mean_run_trials=3.0), drift=DriftConfig(reversion_trials=math.inf))
    assert SubjectConfig.from_dict(cfg.to_dict()) == cfg
    merged = cfg.merged({"lapses": {"rate": 0.05}, "population": {"n_neurons": 16}})
    assert merged.lapses == LapseConfig(rate=0.05, mean_run_trials=3.0)
    assert merged.population.n_neurons == 16 and merged.drift == cfg.drift
    with pytest.raises(ValueError, match="lapse"):
        cfg.merged({"lapse": {"rate": 0.1}})
    with pytest.raises(ValueError, match="speed"):
        SubjectConfig.from_dict({"lapses": {"speed": 1.0}})
    with pytest.raises(ValueError, match="rate"):
        cfg.merged({"lapses": {"rate": 1.5}})


def test_same_seed_same_subject_and_different_seed_differs() -> None:
    def run(seed: int) -> tuple[list, np.ndarray]:
        subject = Subject(SubjectConfig(), target_angles_rad=TWO_TARGETS, rng=seed)
        trials, states = [], []
        for k in range(40):
            trial = subject.begin_trial(k % 2)
            states.append(subject.trial_rates_hz(trial, window_secs=2.0))
            subject.feedback(k % 3 != 0)
            trials.append(trial)
        return trials, np.array(states)

    trials_a, states_a = run(5)
    trials_b, states_b = run(5)
    assert trials_a == trials_b
    np.testing.assert_array_equal(states_a, states_b)
    _, states_c = run(6)
    assert not np.array_equal(states_a, states_c)
