"""The lab-protocol options of QKTD, each against hand-worked values; the defaults stay the paper's."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from app.experiment.epochs import LAB2022
from decoder import QKTD


def test_the_lab_kernel_size_is_the_factor_times_the_rms_distance_to_the_dictionary() -> None:
    dec = QKTD(n_actions=2, step_size=1.0, kernel_size_rule="lab", kernel_size_factor=0.5)
    dec.update([0.0, 0.0], 0, 1.0)  # the first error is zero: a centre with coefficient 0
    assert dec.q_of([3.0, 4.0]) == pytest.approx([0.0, 0.0])
    assert dec.kernel_size_ == pytest.approx(0.5 * 5.0)  # one centre at distance 5
    dec.update([3.0, 4.0], 0, 1.0)  # e = 1 - 0: coefficient eta * e = 1 on action 0
    # x = (0, 4): squared distances 16 and 9, mean 12.5, h = 0.5 sqrt(12.5); Q_0 = exp(-9 / (2 h^2)).
    h = 0.5 * math.sqrt(12.5)
    q = dec.q_of([0.0, 4.0])
    assert dec.kernel_size_ == pytest.approx(h)
    assert q[0] == pytest.approx(math.exp(-9.0 / (2.0 * h * h)))  # exp(-1.44) = 0.2369
    assert q[0] == pytest.approx(0.236928, abs=1e-6)
    assert q[1] == 0.0
    batch = dec.q_values([[0.0, 4.0], [3.0, 4.0], [1.0, 1.0]])
    assert batch[0] == pytest.approx(q)
    assert batch[2] == pytest.approx(dec.q_of([1.0, 1.0]))
    assert dec.kernel_size_history == pytest.approx([2.5])  # the size the second state was decoded with


def test_the_lab_rule_needs_the_adaptive_kernel_size_and_names_are_checked() -> None:
    with pytest.raises(ValueError, match="kernel_size_rule 'lab'"):
        QKTD(n_actions=2, kernel_size=3.0, kernel_size_rule="lab")
    for kwargs, word in (
        ({"kernel_size_rule": "median"}, "kernel_size_rule"),
        ({"tie_breaking": "first"}, "tie_breaking"),
        ({"normalization": "zscore"}, "normalization"),
        ({"epsilon_decay": 0.0}, "epsilon_decay"),
        ({"epsilon_decay_every": -1}, "epsilon_decay_every"),
        ({"kernel_size_factor": 0.0}, "kernel_size_factor"),
    ):
        with pytest.raises(ValueError, match=word):
            QKTD(n_actions=2, **kwargs)


def test_random_ties_are_drawn_among_the_tied_actions_from_the_seeded_generator() -> None:
    dec = QKTD(n_actions=4, tie_breaking="random", seed=7)
    expected = np.random.Generator(np.random.PCG64(7))
    # Nothing learned: every Q is 0, all four actions tie; epsilon 0 draws nothing else.
    assert [dec.act([1.0, 2.0]) for _ in range(20)] == [int(expected.integers(4)) for _ in range(20)]
    assert QKTD(n_actions=4).act([1.0, 2.0]) == 0  # the default: the lowest index

    dec = QKTD(n_actions=3, tie_breaking="random", seed=3)
    dec.update([1.0, 0.0], 1, -1.0)  # first error zero
    dec.update([1.0, 0.0], 1, -1.0)  # e = -1: Q(x) = (0, -0.5, 0), a tie between 0 and 2
    expected = np.random.Generator(np.random.PCG64(3))
    actions = [dec.act([1.0, 0.0]) for _ in range(40)]
    assert actions == [(0, 2)[int(expected.integers(2))] for _ in range(40)]
    assert set(actions) == {0, 2}


def test_epsilon_decays_by_its_factor_every_n_trials_and_on_demand() -> None:
    dec = QKTD(n_actions=2, epsilon=0.4, epsilon_decay=0.5, epsilon_decay_every=3, seed=0)
    seen = []
    for k in range(7):
        dec.update([float(k), 1.0], 0, 1.0)
        seen.append(dec.epsilon_)
    assert seen == [0.4, 0.4, 0.2, 0.2, 0.2, 0.1, 0.1]
    assert dec.n_trials_learned == 7
    assert dec.decay_epsilon() == pytest.approx(0.05)
    assert dec.epsilon == 0.4  # the hyperparameter is kept as given
    restored = QKTD(**{**dec.get_params(), "dtype": torch.float64}).load_state_dict(dec.state_dict())
    assert restored.epsilon_ == dec.epsilon_ and restored.n_trials_learned == 7
    constant = QKTD(n_actions=2, epsilon=0.4)
    constant.update([1.0, 1.0], 0, 1.0)
    assert constant.decay_epsilon() == 0.4  # factor 1: no decay


def test_minmax_normalization_maps_each_state_to_minus_one_one_as_the_lab_code() -> None:
    dec = QKTD(n_actions=2, normalization="minmax")
    dec.update([2.0, 4.0, 6.0, 10.0], 0, 1.0)
    assert dec.centers[0] == pytest.approx([-1.0, -0.5, 0.0, 1.0])
    # The lab's ns_amp = 2 / (max - min), ns_off = 1 - ns_amp * max, on a second state.
    x = np.array([5.0, 1.0, 3.0, 9.0])
    amp = 2.0 / (x.max() - x.min())
    dec.update(x, 1, 1.0)
    assert dec.centers[1] == pytest.approx(amp * x + (1.0 - amp * x.max()))
    dec.update([3.0, 3.0, 3.0, 3.0], 1, 1.0)  # constant: the zero vector
    assert dec.centers[2] == pytest.approx([0.0, 0.0, 0.0, 0.0])
    # A state and any positive affine image of it are the same input after normalization.
    assert dec.q_of([1.0, 2.0, 3.0, 5.0]) == pytest.approx(dec.q_of([12.0, 14.0, 16.0, 20.0]))


def test_the_quantization_threshold_is_in_normalized_units() -> None:
    dec = QKTD(n_actions=2, normalization="minmax", quantization=math.sqrt(0.1), step_size=1.0)
    dec.update([0.0, 10.0, 20.0], 0, 1.0)  # (-1, 0, 1)
    dec.update([0.0, 11.0, 20.0], 0, 1.0)  # (-1, 0.1, 1): squared distance 0.01 < 0.1, merged
    assert dec.n_centers == 1
    dec.update([0.0, 15.0, 20.0], 0, 1.0)  # (-1, 0.5, 1): squared distance 0.25 > 0.1, a new centre
    assert dec.n_centers == 2
    raw = QKTD(n_actions=2, quantization=math.sqrt(0.1))  # the same threshold on raw rates merges nothing here
    for x in ([0.0, 10.0, 20.0], [0.0, 11.0, 20.0]):
        raw.update(x, 0, 1.0)
    assert raw.n_centers == 2


def test_the_lab2022_preset_holds_the_numbers_of_the_lab_code() -> None:
    settings = LAB2022.decoder
    assert (LAB2022.epochs, LAB2022.runs, LAB2022.epsilon_decay_epochs, LAB2022.order) == (100, 10, 50, "run")
    assert settings["epsilon"] == 0.01 and settings["epsilon_decay"] == 0.5
    assert settings["kernel_size_rule"] == "lab" and settings["kernel_size_factor"] == 0.3
    assert settings["quantization"] ** 2 == pytest.approx(0.1)
    assert (settings["normalization"], settings["tie_breaking"], settings["step_size"]) == ("minmax", "random", 0.5)
    assert LAB2022.rewards(8) == (7.0, -1.0)
    dec = QKTD(n_actions=8, seed=0, **settings)
    assert dec.get_params()["kernel_size_rule"] == "lab"


def test_default_options_leave_the_paper_decoder_unchanged() -> None:
    rng = np.random.default_rng(5)
    states = rng.poisson(10.0, size=(30, 6)).astype(float)
    a = QKTD(n_actions=3, epsilon=0.2, seed=1)
    b = QKTD(
        n_actions=3,
        epsilon=0.2,
        seed=1,
        kernel_size_rule="paper",
        tie_breaking="lowest",
        epsilon_decay=1.0,
        epsilon_decay_every=0,
        normalization="none",
    )
    for k, x in enumerate(states):
        assert a.act(x) == b.act(x)
        assert a.update(x, k % 3, 1.0) == b.update(x, k % 3, 1.0)
    assert np.array_equal(a.coefficients, b.coefficients) and a.kernel_size_ == b.kernel_size_


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--kernel-size-factor", "0.5"], "--kernel-size-factor scales the lab rule only: add --kernel-size-rule lab"),
        (["--epsilon-decay", "0.9"], "--epsilon-decay decays epsilon, which is 0 here (greedy): add --epsilon"),
        (["--epsilon-decay-every", "5", "--epsilon-decay", "0.5"], "decay epsilon, which is 0 here"),
    ],
)
def test_a_flag_the_other_settings_make_inert_is_refused_not_ignored(flags, message, tmp_path, capsys) -> None:
    from app.cli.main import main

    metrics = tmp_path / "m.csv"
    assert main(["run", "--trials", "3", "--headless", "--metrics", str(metrics), *flags]) == 2
    assert message in capsys.readouterr().err and not metrics.exists()
    # With the setting that gives the flag its effect, the same flags run.
    fix = ["--epsilon", "0.1"] if "epsilon" in message else ["--kernel-size-rule", "lab"]
    assert main(["run", "--trials", "3", "--headless", "--metrics", str(metrics), *flags, *fix]) == 0
    assert metrics.exists()


def test_epoch_replays_refuse_an_epsilon_decay_with_no_epsilon_but_the_lab_protocol_has_one(tmp_path, capsys) -> None:
    from app.cli.main import main

    rng = np.random.default_rng(0)
    targets = np.resize(["left", "right"], 12)
    data = tmp_path / "s.npz"
    np.savez(data, states=rng.poisson(10.0, (12, 6)) + 5.0 * (targets == "left")[:, None], targets=targets)
    flags = ["--epochs", "2", "--runs", "1", "--epsilon-decay-epochs", "1", "--headless"]
    assert main(["replay", str(data), *flags]) == 2
    assert "--epsilon-decay-epochs decays epsilon, which is 0 here" in capsys.readouterr().err
    assert main(["replay", str(data), "--protocol", "lab2022", *flags]) == 0  # the lab's epsilon is 0.01
