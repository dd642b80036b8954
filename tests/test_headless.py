"""The headless path: incremental attribution against its batch reference, bounded memory and cost, sessions
reusing built objects, the thread policy, and the near-targets scenario."""

from __future__ import annotations

import math
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest
import reference_attribution as reference
import torch
from reference_attribution import REFERENCE_WINDOW_TRIALS, CausalAttributor, reference_attribute_failures
from threadpoolctl import threadpool_info

from app.analysis.attribution import FORMS, attribute_failures, session_arrays
from app.analysis.attribution.inputs import DENSE_MAX_UNITS
from app.analysis.separability import separability
from app.experiment.loop import SessionCache, make_decoder, run_session, trials
from app.experiment.scenarios import SCENARIOS
from app.experiment.scoring import score_attributions
from app.experiment.threads import PARALLEL_WORK, apply_thread_policy, available_cores, choose_thread_policy
from app.experiment.validation import validate
from decoder import QKTD
from sim import LapseConfig, PopulationConfig, Subject, SubjectConfig


# ------------------------------------------------------------------ item 1: incremental == today's verdicts
@pytest.mark.parametrize("name", ["lapses", "near-targets"])
def test_incremental_attribution_keeps_the_batch_forms_verdicts(name: str) -> None:
    """On seeded sessions of the validation scenarios the reference method's incremental form's balanced accuracy is
    within 0.01 of its batch form's (or above), in both forms, and most verdicts are the same (near-targets: the
    off-axis test of step 5 changes some, on purpose)."""
    pooled: dict[tuple[str, str], object] = {}
    same = total = 0
    for seed in (0, 1, 2):
        session = run_session(SCENARIOS[name], seed=seed)
        states, targets, success, numbers = session_arrays(session)
        lapse = {r.trial: r.lapse for r in session.trials}
        for form in FORMS:
            new = reference.attribute_failures(states, targets, success, form=form, trials=numbers)
            old = reference_attribute_failures(states, targets, success, form=form, trials=numbers)
            assert [a.trial for a in new] == [a.trial for a in old]
            same += sum(a.attribution == b.attribution for a, b in zip(new, old, strict=True))
            total += len(new)
            for kind, chosen in (("new", new), ("old", old)):
                score = score_attributions(chosen, lapse, form=form)
                key = (form, kind)
                pooled[key] = score if key not in pooled else pooled[key] + score
    assert same >= (0.95 if name == "lapses" else 0.8) * total
    for form in FORMS:
        assert pooled[(form, "new")].balanced_accuracy >= pooled[(form, "old")].balanced_accuracy - 0.01


def test_the_live_attributor_holds_only_its_window() -> None:
    """A replay's causal attribution costs the same per trial at trial 2,000 as at 300: it keeps at most the
    window's states (linear total cost), and every reference set stays within the window."""
    rng = np.random.default_rng(0)
    n = 2_000
    targets = np.arange(n) % 2
    states = rng.normal(size=(n, 3)) + 3.0 * targets[:, None]
    success = rng.random(n) > 0.3
    live = CausalAttributor()
    held = []
    for i in range(n):
        live.observe(states[i], target=int(targets[i]), success=bool(success[i]), trial=i + 1)
        held.append(live.n_references)
    assert max(held) == REFERENCE_WINDOW_TRIALS + 1  # the window: trials t-300..t
    assert live.n_states == n
    assert live._engine.states.shape[0] <= 4 * (REFERENCE_WINDOW_TRIALS + 1)  # the buffer does not grow with n
    hindsight = reference.attribute_failures(states, targets, success, form="hindsight")
    assert max(a.n_references for a in hindsight) == 2 * REFERENCE_WINDOW_TRIALS
    assert all(a.determined for a in hindsight)


def test_attribution_of_many_units_stays_in_bounded_memory() -> None:
    """10 trials x 100,000 units: the diagonal model beyond DENSE_MAX_UNITS, never a units x units matrix
    (which alone would be 80 GB); both forms well under 2 GB of Python-side allocations."""
    rng = np.random.default_rng(1)
    n, d = 10, 100_000
    assert d > DENSE_MAX_UNITS
    targets = np.arange(n) % 2
    tuning = rng.normal(size=d)
    states = rng.poisson(10.0, size=(n, d)).astype(np.float64) + np.outer(2.0 * targets - 1.0, tuning)
    success = np.ones(n, dtype=bool)
    success[[7, 8]] = False
    states[8] = states[8] - 2.0 * np.outer(2.0 * targets[8] - 1.0, tuning)[0]  # points to the other target
    tracemalloc.start()
    try:
        results = {form: attribute_failures(states, targets, success, form=form) for form in FORMS}
        accuracy = separability(states, targets)  # the live separability series a recording shows, too
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 300e6
    assert accuracy >= 0.8  # the tuned units separate the two targets (chance 0.5)
    assert [a.trial for a in results["hindsight"]] == [8, 9]
    assert all(a.determined for a in results["hindsight"])
    assert results["hindsight"][1].is_user and results["hindsight"][1].evidence == "other_target"


# ------------------------------------------------------------------ item 3: reuse across sessions
def _records(session) -> list[tuple]:
    out = []
    for r in session.trials:
        infos = [
            {k: (v.tobytes() if isinstance(v, np.ndarray) else v) for k, v in info.items() if k != "trajectory"}
            for info in r.infos
        ]
        motions = [info.get("trajectory") for info in r.infos]
        out.append(
            (
                r.trial, r.target, r.action, r.reward, r.success, r.td_error, r.q.tobytes(), r.kernel_size,
                r.n_centers, r.lapse, r.lapse_kind, r.states.tobytes(), r.actions.tobytes(), r.td_errors.tobytes(),
                repr(infos), motions,
            )
        )  # fmt: skip
    return out


def test_a_session_cache_gives_the_same_sessions_bit_for_bit() -> None:
    center_out = SCENARIOS["center-out-4"].with_overrides(n_trials=12)
    plan = [(SCENARIOS["paper-exp2"], 0), (center_out, 3), (SCENARIOS["paper-exp2"], 1), (SCENARIOS["lapses"], 2)]
    with SessionCache() as cache:
        for scenario, seed in plan:
            fresh = run_session(scenario, seed=seed)
            cached = run_session(scenario, seed=seed, cache=cache)
            assert _records(cached) == _records(fresh)
            assert cached.decoder.state_dict().keys() == fresh.decoder.state_dict().keys()
            assert np.array_equal(cached.decoder.centers, fresh.decoder.centers)
        # paper-exp2 and lapses share the two-target arm; center-out has its own: 2 arms, 3 envs, 2 decoders.
        assert cache.builds == 2 + 3 + 2
        assert cache.hits > 0
        # the generator form takes the cache too, and the cached env stays open after the session
        first = next(trials(SCENARIOS["paper-exp2"], 0, cache=cache))[0]
        assert first.states.tobytes() == run_session(SCENARIOS["paper-exp2"], seed=0).trials[0].states.tobytes()
        env = cache.env(SCENARIOS["paper-exp2"])
        assert not env.arm.closed
    assert env._arm is None  # closed with the cache


def test_qktd_reset_equals_a_fresh_decoder() -> None:
    scenario = SCENARIOS["center-out-4"]
    rng = np.random.default_rng(0)
    used = make_decoder(scenario, 5, 4)
    for _ in range(20):
        used.update(rng.normal(size=14), int(rng.integers(4)), 1.0)
    used.reset(seed=make_decoder(scenario, 9, 4).seed)
    fresh = make_decoder(scenario, 9, 4)
    assert used.n_centers == 0 and used.get_params() == fresh.get_params()
    for _ in range(30):
        x = rng.normal(size=14)
        assert used.act(x) == fresh.act(x)  # epsilon-greedy draws from the same seeded stream
        assert used.update(x, 1, -1.0) == fresh.update(x, 1, -1.0)
    with pytest.raises(ValueError):
        QKTD(n_actions=2).reset(seed=-1)


# ------------------------------------------------------------------ item 2: the thread policy
def test_the_thread_policy_is_chosen_by_size_and_put_in_force() -> None:
    assert choose_thread_policy(n_units=14, n_centers=10_000).torch_threads == 1
    assert choose_thread_policy(n_units=98, n_centers=PARALLEL_WORK // 98 + 1).torch_threads == available_cores()
    assert choose_thread_policy(n_units=98, n_centers=800).blas_threads == 1
    with pytest.raises(ValueError):
        choose_thread_policy(n_units=-1, n_centers=1)
    policy = apply_thread_policy(n_units=98, n_centers=800)
    assert torch.get_num_threads() == policy.torch_threads == 1
    assert all(pool["num_threads"] == 1 for pool in threadpool_info() if pool["user_api"] == "blas")
    assert apply_thread_policy(n_units=98, n_centers=800) == policy  # in force already: a no-op


# ------------------------------------------------------------------ item 5: near targets
def test_subject_tuning_directions_and_disengaged_lapses() -> None:
    angles = (math.radians(110.0), math.radians(70.0))
    config = SubjectConfig(
        population=PopulationConfig(target_angles_rad=angles),
        lapses=LapseConfig(rate=0.5, mean_run_trials=2.0, wrong_target_share=0.0, disengaged_tuned=True),
    )
    subject = Subject(config, target_angles_rad=(math.pi, 0.0), rng=3)
    assert np.allclose(subject.target_angles_rad, angles)
    directions = []
    for t in range(400):
        trial = subject.begin_trial(t % 2)
        if trial.lapse_kind == "baseline":
            directions.append(trial.intended_direction_rad)
        else:
            assert trial.intended_direction_rad is None
        subject.feedback(True)
    assert len(directions) > 50
    gaps = np.abs(np.angle(np.exp(1j * (np.asarray(directions)[:, None] - np.asarray(angles)[None, :]))))
    assert gaps.min() >= math.pi / 4 - 1e-12  # at least the margin from every target
    assert np.ptp(directions) > math.pi  # spread over the free arc, not one direction
    # the option changes nothing before the first disengaged lapse: the other streams are independent of it
    plain = Subject(SubjectConfig(), target_angles_rad=(math.pi, 0.0), rng=3)
    with_option = Subject(
        SubjectConfig(lapses=LapseConfig(disengaged_tuned=True)), target_angles_rad=(math.pi, 0.0), rng=3
    )
    compared = 0
    for t in range(200):
        a, b = plain.begin_trial(t % 2), with_option.begin_trial(t % 2)
        assert a.lapse_kind == b.lapse_kind
        if a.lapse_kind == "baseline":
            assert b.intended_direction_rad is not None
            break
        rates = plain.trial_rates_hz(a, window_secs=2.0), with_option.trial_rates_hz(b, window_secs=2.0)
        assert np.array_equal(*rates)
        compared += 1
    assert compared > 3
    with pytest.raises(ValueError, match="target_angles_rad"):
        Subject(SubjectConfig(population=PopulationConfig(target_angles_rad=(0.0, 1.0, 2.0))), target_angles_rad=(0, 1))
    with pytest.raises(ValueError, match="disengaged_margin_rad"):
        LapseConfig(disengaged_margin_rad=4.0)


def test_near_targets_validation_on_three_seeds() -> None:
    """benchmarks/attribution.py prints the 10-seed figures; on 3 seeds both kinds of failure occur and the
    attribution is far above chance in both forms."""
    scenario = SCENARIOS["near-targets"]
    angles = scenario.subject.population.target_angles_rad
    assert angles is not None and math.isclose(abs(angles[0] - angles[1]), math.radians(40.0))
    assert scenario.subject.lapses.disengaged_tuned
    result = validate(scenario, seeds=(0, 1, 2))
    for form in FORMS:
        pooled = result.pooled[form]
        assert pooled.n_lapse_failures > 0 and pooled.n_engaged_failures > 0
        assert pooled.balanced_accuracy >= 0.8
    # Early hindsight failures are judged by fits whose late lapses are trimmed too (every state is judged when it
    # first falls in a failure's window): 0.972 on these seeds; 0.944 when only the states near a failure were.
    assert result.pooled["hindsight"].balanced_accuracy >= 0.95


def test_a_headless_replay_starts_without_the_recording_modules(tmp_path) -> None:
    """The headless path imports neither Rerun nor scikit-learn nor scikit-image (start-up time), and its table
    is whole."""
    rng = np.random.default_rng(0)
    npz = tmp_path / "r.npz"
    np.savez(npz, states=rng.poisson(10.0, size=(30, 6)) / 2.0, targets=np.array(["a", "b"] * 15))
    table = tmp_path / "t.csv"
    code = (
        "import sys; from app.cli.main import main; "
        f"code = main(['replay', {str(npz)!r}, '--headless', '--metrics', {str(table)!r}]); "
        "heavy = sorted(m for m in ('rerun', 'sklearn', 'skimage', 'scipy.stats') if m in sys.modules); "
        "print('HEAVY', heavy); sys.exit(code)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "HEAVY []" in result.stdout
    assert len(table.read_text().splitlines()) == 31
