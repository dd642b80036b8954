"""QKTD against hand-worked examples and independent computations of the paper's equations."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from decoder import QKTD


def direct_q(x: np.ndarray, centers: np.ndarray, coefs: np.ndarray, h: float) -> np.ndarray:
    """Eq. (3) evaluated term by term: sum_j alpha_j exp(-||x - c_j||^2 / 2h^2), no norm expansion."""
    out = np.zeros((len(x), coefs.shape[1]))
    for i, xi in enumerate(x):
        for c, alpha in zip(centers, coefs, strict=True):
            out[i] += alpha * math.exp(-float(np.sum((xi - c) ** 2)) / (2 * h * h))
    return out


def brute_force_kernel_sizes(states: np.ndarray) -> list[float]:
    """The adaptive rule by its words: mean over all pairs of squared distances, sqrt, averaged with past sizes."""
    sizes: list[float] = []
    for n in range(2, len(states) + 1):
        pairs = [float(np.sum((a - b) ** 2)) for a, b in itertools.combinations(states[:n], 2)]
        mean_distance = math.sqrt(sum(pairs) / len(pairs))
        sizes.append((sum(sizes) + mean_distance) / (len(sizes) + 1))
    return sizes


def snapshot(dec: QKTD) -> dict:
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in dec.state_dict().items()}


def assert_same_snapshot(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key] or (a[key] != a[key] and b[key] != b[key]), key  # NaN == NaN here


# ---------------------------------------------------------------- eq. (3)
def test_hand_worked_three_single_step_trials() -> None:
    dec = QKTD(n_actions=2, step_size=0.5, kernel_size=1.0)
    x1, x2, x3 = np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0])

    # Trial 1: no centres, Q = 0, tie -> action 0; the initial error is zero, x1 is the first centre.
    assert dec.act(x1) == 0
    assert dec.update(x1, 0, 1.0) == 0.0
    np.testing.assert_array_equal(dec.centers, [x1])
    np.testing.assert_array_equal(dec.coefficients, [[0.0, 0.0]])

    # Trial 2: Q(x2) = 0 * kappa = 0 -> action 0, reward -1 -> e = -1 - 0, alpha = 0.5 * -1 on action 0.
    np.testing.assert_array_equal(dec.q_values(x2[None]), [[0.0, 0.0]])
    assert dec.act(x2) == 0
    assert dec.update(x2, 0, -1.0) == -1.0
    np.testing.assert_array_equal(dec.coefficients, [[0.0, 0.0], [-0.5, 0.0]])

    # Trial 3: ||x3 - x2||^2 = 2 -> Q_0 = -0.5 e^-1, Q_1 = 0 -> action 1; reward +1 -> e = 1.
    np.testing.assert_allclose(dec.q_values(x3[None]), [[-0.5 * math.exp(-1.0), 0.0]], rtol=1e-15)
    assert dec.act(x3) == 1
    assert dec.update(x3, 1, 1.0) == 1.0
    np.testing.assert_array_equal(dec.coefficients, [[0.0, 0.0], [-0.5, 0.0], [0.0, 0.5]])

    # At (1, 1): squared distances 2, 1, 1 to x1, x2, x3.
    np.testing.assert_allclose(dec.q_values([[1.0, 1.0]]), [[-0.5 * math.exp(-0.5), 0.5 * math.exp(-0.5)]], rtol=1e-15)
    assert dec.n_centers == 3


def test_hand_worked_two_trials_with_the_adaptive_kernel_size() -> None:
    dec = QKTD(n_actions=2)  # the paper's settings: eta 0.5, gamma 1, lambda 0, adaptive h
    x1, x2, x3 = np.array([0.0, 0.0]), np.array([3.0, 4.0]), np.array([0.0, 4.0])
    assert dec.update(x1, 1, -1.0) == 0.0
    assert math.isnan(dec.kernel_size_)  # one state: no pair to measure yet
    assert dec.update(x2, 1, -1.0) == -1.0  # Q(x2) = 0: the only centre has a zero coefficient
    assert dec.kernel_size_ == pytest.approx(5.0, rel=1e-15)  # the one pair is 5 apart
    # Trial 3 decodes with h = 5: Q_1(x3) = -0.5 exp(-9 / 50) (||x3 - x2||^2 = 9).
    q = dec.q_values(x3[None])
    np.testing.assert_allclose(q, [[0.0, -0.5 * math.exp(-9.0 / 50.0)]], rtol=1e-15)
    assert dec.act(x3) == 0
    assert dec.update(x3, 0, 1.0) == 1.0
    # Pairs 25, 16, 9 -> mean distance sqrt(50/3), averaged with h_2 = 5.
    assert dec.kernel_size_ == pytest.approx((5.0 + math.sqrt(50.0 / 3.0)) / 2.0, rel=1e-14)
    np.testing.assert_allclose(dec.kernel_size_history, [5.0, (5.0 + math.sqrt(50.0 / 3.0)) / 2.0], rtol=1e-14)


def test_adaptive_kernel_size_matches_the_brute_force_rule() -> None:
    rng = np.random.default_rng(1)
    states = rng.normal(20.0, 6.0, size=(60, 14))
    dec = QKTD(n_actions=2)
    for x in states:
        dec.update(x, dec.act(x), rng.choice([-1.0, 1.0]))
    np.testing.assert_allclose(dec.kernel_size_history, brute_force_kernel_sizes(states), rtol=1e-12)
    assert dec.kernel_size_ == dec.kernel_size_history[-1]


def test_q_values_match_a_direct_kernel_sum() -> None:
    rng = np.random.default_rng(2)
    dec = QKTD(n_actions=3, step_size=0.7)
    for _ in range(40):
        x = rng.normal(10.0, 4.0, size=14)
        dec.update(x, int(rng.integers(3)), float(rng.normal()))
    probe = rng.normal(10.0, 4.0, size=(25, 14))
    expected = direct_q(probe, dec.centers, dec.coefficients, dec.kernel_size_)
    np.testing.assert_allclose(dec.q_values(probe), expected, rtol=1e-10, atol=1e-13)
    # Side-effect free, and the torch input gives the same as numpy.
    before = snapshot(dec)
    np.testing.assert_array_equal(dec.q_values(torch.from_numpy(probe)), dec.q_values(probe))
    assert_same_snapshot(before, snapshot(dec))


def test_float32_agrees_with_float64() -> None:
    rng = np.random.default_rng(3)
    states = rng.normal(15.0, 5.0, size=(50, 14))
    d64, d32 = QKTD(n_actions=2), QKTD(n_actions=2, dtype=torch.float32)
    for x in states:
        r = 1.0 if x[0] > 15 else -1.0
        a64 = d64.act(x)
        d32.act(x)
        d64.update(x, a64, r)
        d32.update(x, a64, r)  # same action, so the dictionaries stay comparable
    np.testing.assert_allclose(d32.q_values(states), d64.q_values(states), atol=1e-5)


# ---------------------------------------------------------------- eq. (2)
def test_hand_worked_three_step_trial_with_traces_and_discount() -> None:
    gamma, lam, eta = 0.9, 0.5, 0.5
    dec = QKTD(n_actions=2, step_size=eta, discount=gamma, trace_decay=lam, kernel_size=1.0)
    # Two single-step trials lay a dictionary: x=0 (initial error zero), then x=2 rewarded on action 1.
    dec.update([0.0], 0, 1.0)
    assert dec.update([2.0], 1, 1.0) == 1.0  # alpha = 0.5 at c = 2 on action 1
    # Before the trial: Q_1(s) = 0.5 exp(-(s - 2)^2 / 2), Q_0 = 0.
    q1 = {s: 0.5 * math.exp(-((s - 2.0) ** 2) / 2.0) for s in (0.0, 1.0, 2.0)}
    e1 = 0.0 + gamma * q1[1.0] - q1[0.0]  # step 1: s=0, action 1, r=0, bootstrap on s=1
    e2 = 0.0 + gamma * q1[2.0] - q1[1.0]  # step 2: s=1, action 1, r=0, bootstrap on s=2
    e3 = 1.0 - 0.0  # step 3: s=2, action 0, r=1, terminal
    td = dec.fit_trial([[0.0], [1.0], [2.0]], [1, 1, 0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(td, [e1, e2, e3], rtol=1e-14)
    expected_coefs = [
        [0.0, 0.0],
        [0.0, 0.5],
        [0.0, eta * (e1 + lam * e2 + lam**2 * e3)],
        [0.0, eta * (e2 + lam * e3)],
        [eta * e3, 0.0],
    ]
    np.testing.assert_allclose(dec.coefficients, expected_coefs, rtol=1e-14)
    np.testing.assert_array_equal(dec.centers, [[0.0], [2.0], [0.0], [1.0], [2.0]])


def test_truncated_trial_bootstraps_on_its_final_state() -> None:
    dec = QKTD(n_actions=2, discount=0.5, kernel_size=1.0)
    dec.update([0.0], 0, 0.0)
    dec.update([1.0], 1, 2.0)  # alpha 1.0 at c = 1 on action 1
    td = dec.fit_trial([[5.0]], [0], [-1.0], final_state=[1.0])
    np.testing.assert_allclose(td, [-1.0 + 0.5 * 1.0 - 0.0], rtol=1e-15)


@pytest.mark.parametrize("quantization", [0.0, 1.5])
@pytest.mark.parametrize("kernel_size", ["adaptive", 3.0])
def test_whole_trial_and_step_by_step_agree(quantization: float, kernel_size: float | str) -> None:
    rng = np.random.default_rng(4)
    kwargs = dict(n_actions=4, step_size=0.3, discount=0.8, trace_decay=0.7)
    whole = QKTD(kernel_size=kernel_size, quantization=quantization, **kwargs)
    steps = QKTD(kernel_size=kernel_size, quantization=quantization, **kwargs)
    for trial in range(25):
        m = int(rng.integers(1, 7))
        states = rng.normal(8.0, 2.0, size=(m + 1, 6))
        actions = rng.integers(4, size=m)
        rewards = rng.normal(size=m)
        truncated = trial % 3 == 0
        final = states[m] if truncated else None
        td_whole = whole.fit_trial(states[:m], actions, rewards, final_state=final)
        td_steps = []
        for t in range(m):
            assert steps.act(states[t]) in range(4)
            last = t == m - 1
            nxt = states[t + 1] if (not last or truncated) else None
            td_steps.append(
                steps.learn_step(states[t], int(actions[t]), float(rewards[t]), next_state=nxt, terminal=last)
            )
            assert steps.in_trial == (not last)
        np.testing.assert_allclose(td_steps, td_whole, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(steps.centers, whole.centers)
    np.testing.assert_allclose(steps.coefficients, whole.coefficients, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(steps.kernel_size_history, whole.kernel_size_history, rtol=1e-14)
    if quantization:
        assert whole.n_centers < whole.n_states_seen


def test_a_single_step_trial_is_update() -> None:
    rng = np.random.default_rng(5)
    a, b = QKTD(n_actions=2), QKTD(n_actions=2)
    for _ in range(20):
        x, act, r = rng.normal(size=5), int(rng.integers(2)), float(rng.choice([-1, 1]))
        assert a.update(x, act, r) == pytest.approx(b.fit_trial([x], [act], [r])[0], abs=1e-15)
    np.testing.assert_allclose(a.coefficients, b.coefficients, atol=1e-15)


# ------------------------------------------------------------ quantization
def test_quantization_merges_into_the_nearest_centre_and_bounds_the_dictionary() -> None:
    dec = QKTD(n_actions=2, step_size=0.5, kernel_size=1.0, quantization=0.5)
    dec.update([0.0, 0.0], 0, 1.0)  # first centre, zero coefficient
    dec.update([3.0, 0.0], 1, 1.0)  # far: a new centre, alpha_1 = 0.5 * (1 - 0) = 0.5
    q_before = dec.q_values([[3.2, 0.0]])[0, 1]
    e = dec.update([3.2, 0.0], 1, 1.0)  # 0.2 from c=3: merges, c stays at 3
    assert e == pytest.approx(1.0 - q_before, rel=1e-15)
    assert dec.n_centers == 2
    np.testing.assert_array_equal(dec.centers, [[0.0, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(dec.coefficients, [[0.0, 0.0], [0.0, 0.5 + 0.5 * e]], rtol=1e-15)
    dec.update([3.0, 0.6], 0, -1.0)  # 0.6 > 0.5: a new centre
    assert dec.n_centers == 3

    rng = np.random.default_rng(6)
    clusters = rng.normal(0.0, 10.0, size=(5, 14))
    bounded = QKTD(n_actions=2, quantization=0.5)
    for i in range(2000):
        x = clusters[i % 5] + rng.normal(0.0, 0.05, size=14)
        bounded.update(x, bounded.act(x), 1.0 if i % 2 else -1.0)
    assert bounded.n_centers == 5
    assert bounded.n_states_seen == 2000


def test_the_dictionary_grows_by_doubling() -> None:
    dec = QKTD(n_actions=2, kernel_size=1.0)
    capacities = set()
    rng = np.random.default_rng(7)
    for _ in range(1000):
        dec.update(rng.normal(size=3), 0, 1.0)
        capacities.add(dec._centers.shape[0])
    assert capacities == {64, 128, 256, 512, 1024}


def _two_trained_alike(states: np.ndarray) -> tuple[QKTD, QKTD]:
    """Two Q-KTD decoders (quantized) that learned the same ``states``: one to exercise a cache, one fresh."""
    pair = QKTD(n_actions=2, quantization=0.3), QKTD(n_actions=2, quantization=0.3)
    for dec in pair:
        for x in states:
            dec.update(x, int(x[0] > 0), 1.0)
    return pair


def test_the_kernel_sum_act_keeps_is_never_stale() -> None:
    # act caches the state's kernel sum for the update that follows; the results must be those of an update
    # computed afresh, whether the update is on the same state, on another one, or after an update in between.
    rng = np.random.default_rng(8)
    warm = rng.normal(size=(10, 4))
    cached, fresh = _two_trained_alike(warm)
    x, y = rng.normal(size=4), rng.normal(size=4)
    action = cached.act(x)
    assert cached.update(x, action, 1.0) == fresh.update(x, action, 1.0)  # same state: the cached sum
    cached.act(x)
    assert cached.update(y, 0, -1.0) == fresh.update(y, 0, -1.0)  # another state: evaluated afresh
    cached.act(y)
    cached.update(y, 1, 1.0)
    fresh.update(y, 1, 1.0)
    assert cached.update(y, 1, 1.0) == fresh.update(y, 1, 1.0)  # after an update the cache is gone
    np.testing.assert_array_equal(cached.coefficients, fresh.coefficients)
    np.testing.assert_array_equal(cached.q_values(warm), fresh.q_values(warm))


def test_a_state_changed_in_place_is_validated_and_evaluated_again() -> None:
    # q_of, act and update reuse the validation of an array equal to the last one; one changed in place (values,
    # shape or dtype) between the calls is checked and evaluated afresh, with the same errors as a new array.
    rng = np.random.default_rng(9)
    warm = rng.normal(size=(6, 4))
    dec, fresh = _two_trained_alike(warm)
    x = rng.normal(size=4)
    dec.q_of(x)
    x[1] += 1.0
    np.testing.assert_array_equal(dec.q_of(x), fresh.q_of(x.copy()))
    assert dec.act(x) == fresh.act(x.copy())
    x[2] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        dec.act(x)
    y = np.ones(4)
    dec.q_of(y)
    y.shape = (2, 2)
    with pytest.raises(ValueError, match="1-D"):
        dec.update(y, 0, 1.0)
    z = np.arange(4, dtype=np.float64)
    dec.q_of(z)
    np.testing.assert_array_equal(dec.q_of(z.view(np.int64)), fresh.q_of(z.view(np.int64).copy()))


# ------------------------------------------------------- exploration, determinism
def test_greedy_ties_go_to_the_lowest_action() -> None:
    dec = QKTD(n_actions=3, kernel_size=1.0)
    assert dec.act([1.0, 2.0]) == 0


def test_epsilon_greedy_is_seeded() -> None:
    rng = np.random.default_rng(9)
    states = rng.normal(size=(200, 4))

    def run(seed: int) -> list[int]:
        dec = QKTD(n_actions=4, epsilon=0.3, seed=seed)
        out = []
        for x in states:
            a = dec.act(x)
            dec.update(x, a, 1.0 if a == 2 else -1.0)
            out.append(a)
        return out

    first, again, other = run(1), run(1), run(2)
    assert first == again
    assert first != other
    assert len(set(first)) == 4  # exploration reaches every action


def test_same_inputs_give_bit_identical_outputs() -> None:
    rng = np.random.default_rng(10)
    states = rng.normal(12.0, 3.0, size=(80, 14))
    runs = []
    for _ in range(2):
        dec = QKTD(n_actions=2, quantization=0.1)
        td = [dec.update(x, dec.act(x), 1.0 if x[0] > 12 else -1.0) for x in states]
        runs.append((td, dec.centers, dec.coefficients, dec.kernel_size_history))
    assert runs[0][0] == runs[1][0]
    for a, b in zip(runs[0][1:], runs[1][1:], strict=True):
        np.testing.assert_array_equal(a, b)


def test_checkpoint_round_trip_resumes_identically(tmp_path) -> None:
    rng = np.random.default_rng(11)
    states = rng.normal(10.0, 3.0, size=(60, 14))
    original = QKTD(n_actions=2, epsilon=0.2, seed=3, quantization=0.5)
    for x in states[:30]:
        original.update(x, original.act(x), 1.0 if x[1] > 10 else -1.0)
    path = tmp_path / "decoder.pt"
    original.save(path)
    restored = QKTD.load(path)
    in_memory = QKTD(**{**original.get_params(), "dtype": torch.float64}).load_state_dict(original.state_dict())
    results = []
    for dec in (original, restored, in_memory):
        trace = []
        for x in states[30:]:
            a = dec.act(x)
            trace.append((a, dec.update(x, a, 1.0 if x[1] > 10 else -1.0)))
        results.append((trace, dec.centers, dec.coefficients, dec.kernel_size_history))
    for other in results[1:]:
        assert other[0] == results[0][0]
        for a, b in zip(other[1:], results[0][1:], strict=True):
            np.testing.assert_array_equal(a, b)


def test_loading_a_mismatched_or_missing_checkpoint_is_a_clear_error(tmp_path) -> None:
    dec = QKTD(n_actions=2)
    dec.update([1.0, 2.0], 0, 1.0)
    with pytest.raises(ValueError, match="n_actions"):
        QKTD(n_actions=3).load_state_dict(dec.state_dict())
    with pytest.raises(ValueError, match="does not exist"):
        QKTD.load(tmp_path / "missing.pt")
    (tmp_path / "corrupt.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="could not be read"):
        QKTD.load(tmp_path / "corrupt.pt")


# --------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"step_size": 0.0}, "step_size"),
        ({"step_size": -0.1}, "step_size"),
        ({"kernel_size": 0.0}, "kernel_size"),
        ({"kernel_size": -2.0}, "kernel_size"),
        ({"kernel_size": "wide"}, "kernel_size"),
        ({"kernel_size": float("nan")}, "kernel_size"),
        ({"discount": 1.5}, "discount"),
        ({"trace_decay": -0.1}, "trace_decay"),
        ({"quantization": -1.0}, "quantization"),
        ({"epsilon": 2.0}, "epsilon"),
        ({"n_actions": 0}, "n_actions"),
        ({"dtype": torch.int64}, "dtype"),
    ],
)
def test_bad_hyperparameters_are_named(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        QKTD(**{"n_actions": 2, **kwargs})


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda d: d.update(np.ones(3), 0, 1.0), "dimension 3"),
        (lambda d: d.update([1.0, np.nan, 0, 0], 0, 1.0), "NaN or infinite"),
        (lambda d: d.update([1.0, np.inf, 0, 0], 0, 1.0), "NaN or infinite"),
        (lambda d: d.update(np.ones(4), 2, 1.0), "out of range"),
        (lambda d: d.update(np.ones(4), -1, 1.0), "out of range"),
        (lambda d: d.update(np.ones(4), 0.5, 1.0), "action"),
        (lambda d: d.update(np.ones(4), 0, np.nan), "reward"),
        (lambda d: d.update(np.ones(4), 0, np.inf), "reward"),
        (lambda d: d.update(np.ones(4), 0, "good"), "reward"),
        (lambda d: d.act(np.ones((2, 4))), "1-D"),
        (lambda d: d.act(["a", "b", "c", "d"]), "array of numbers"),
        (lambda d: d.q_values(np.ones((2, 5))), "dimension 5"),
        (lambda d: d.q_values([[np.nan] * 4]), "NaN or infinite"),
        (lambda d: d.fit_trial(np.ones((2, 4)), [0], [1.0, 1.0]), "one action and one reward"),
        (lambda d: d.fit_trial(np.ones((2, 4)), [0, 1], [1.0, np.nan]), r"rewards\[1\]"),
        (lambda d: d.fit_trial(np.ones((2, 4)), [0, 7], [1.0, 1.0]), r"actions\[1\]"),
        (lambda d: d.learn_step(np.ones(4), 0, 1.0, terminal=False), "next_state is required"),
        (lambda d: d.learn_step(np.ones(4), 0, 1.0, next_state=np.ones(3), terminal=False), "dimension 3"),
    ],
)
def test_bad_input_is_named_and_leaves_the_decoder_as_it_was(call, match: str) -> None:
    dec = QKTD(n_actions=2, epsilon=0.5, seed=0)
    rng = np.random.default_rng(12)
    for _ in range(5):
        x = rng.normal(size=4)
        dec.update(x, dec.act(x), 1.0)
    before = snapshot(dec)
    with pytest.raises(ValueError, match=match):
        call(dec)
    assert_same_snapshot(before, snapshot(dec))


def test_a_multi_step_trial_in_progress_refuses_single_step_updates_and_checkpoints() -> None:
    dec = QKTD(n_actions=2, kernel_size=1.0)
    dec.learn_step([0.0], 0, 0.0, next_state=[1.0], terminal=False)
    with pytest.raises(ValueError, match="in progress"):
        dec.update([1.0], 0, 1.0)
    with pytest.raises(ValueError, match="middle of a multi-step trial"):
        dec.state_dict()
    dec.learn_step([1.0], 1, 1.0, terminal=True)
    assert dec.n_centers == 2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_cuda_matches_cpu() -> None:
    rng = np.random.default_rng(13)
    states = rng.normal(10.0, 3.0, size=(100, 14))
    cpu, gpu = QKTD(n_actions=2), QKTD(n_actions=2, device="cuda")
    for x in states:
        a, r = cpu.act(x), 1.0 if x[0] > 10 else -1.0
        assert gpu.act(x) == a
        assert gpu.update(x, a, r) == pytest.approx(cpu.update(x, a, r))
    np.testing.assert_allclose(gpu.q_values(states), cpu.q_values(states), rtol=1e-9)


def test_q_of_one_state_is_the_decoder_before_the_update() -> None:
    dec = QKTD(n_actions=2)
    rng = np.random.default_rng(14)
    for _ in range(10):
        x = rng.normal(size=4)
        dec.update(x, dec.act(x), 1.0)
    x = rng.normal(size=4)
    q = dec.q_of(x)
    np.testing.assert_array_equal(q, dec.q_values(x[None])[0])
    dec.update(x, dec.act(x), -1.0)
    np.testing.assert_allclose(q, QKTD(n_actions=2).load_state_dict(_before_last(dec)).q_values(x[None])[0])


# ------------------------------------------------------------ get_params / set_params
@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_actions": 2},
        {"n_actions": 4, "step_size": 1, "discount": 0.9, "trace_decay": 0.5, "kernel_size": 3, "seed": 7},
        {"n_actions": 3, "quantization": 2.0, "epsilon": 0.1, "seed": 2, "dtype": torch.float32},
        {"n_actions": 2, "dtype": "float64", "device": "cpu"},
    ],
)
def test_get_params_round_trips_through_the_constructor(kwargs: dict) -> None:
    dec = QKTD(**kwargs)
    params = dec.get_params()
    twin = QKTD(**params)
    assert twin.get_params() == params
    assert (twin.dtype, twin.device) == (dec.dtype, dec.device)
    assert {name: params[name] for name in ("step_size", "discount", "trace_decay")} == {
        "step_size": float(kwargs.get("step_size", 0.5)),
        "discount": float(kwargs.get("discount", 1.0)),
        "trace_decay": float(kwargs.get("trace_decay", 0.0)),
    }
    # The twin is untrained and learns exactly as the original would from the start.
    rng = np.random.default_rng(3)
    for x in rng.normal(size=(20, 3)):
        a = dec.act(x)
        assert twin.act(x) == a
        assert twin.update(x, a, 1.0) == dec.update(x, a, 1.0)


def test_set_params_before_learning_is_a_new_decoder() -> None:
    dec = QKTD(n_actions=2).set_params(n_actions=3, kernel_size=2.0, epsilon=0.5, seed=4)
    assert dec.get_params() == QKTD(n_actions=3, kernel_size=2.0, epsilon=0.5, seed=4).get_params()
    states = np.random.default_rng(5).normal(size=(30, 2))
    twin = QKTD(n_actions=3, kernel_size=2.0, epsilon=0.5, seed=4)
    assert [dec.act(x) for x in states] == [twin.act(x) for x in states]  # the generator restarted from seed 4


def test_set_params_after_learning_changes_only_per_step_hyperparameters() -> None:
    dec, twin = QKTD(n_actions=2, kernel_size=1.0), QKTD(n_actions=2, kernel_size=1.0)
    x = np.array([1.0, 2.0])
    dec.update(x, 0, 1.0)
    twin.update(x, 0, 1.0)
    dec.set_params(step_size=0.25)
    twin.step_size = 0.25  # the same change, by hand
    assert dec.update(x, 1, -1.0) == twin.update(x, 1, -1.0)
    np.testing.assert_array_equal(dec.coefficients, twin.coefficients)
    with pytest.raises(ValueError, match="cannot change kernel_size once the decoder has learned"):
        dec.set_params(kernel_size=2.0)
    assert dec.set_params(kernel_size=1.0).kernel_size == 1.0  # no change is no error
    with pytest.raises(ValueError, match=r"epsilon must be in \[0, 1\], got 2"):
        dec.set_params(epsilon=2)
    with pytest.raises(ValueError, match=r"unknown hyperparameter\(s\) \['eta'\]"):
        dec.set_params(eta=0.1)
    assert dec.get_params()["epsilon"] == 0.0  # a refused change leaves the decoder as it was


def _before_last(dec: QKTD) -> dict:
    """The checkpoint of ``dec`` without its last centre (to evaluate as it was before the last update)."""
    state = dec.state_dict()
    n = dec.n_centers - 1
    h_before = state["kernel_sizes"][-2]
    return {
        **state,
        "centers": state["centers"][:n],
        "coefficients": state["coefficients"][:, :n],
        "sqnorms": state["sqnorms"][:n],
        "h": h_before,
    }
