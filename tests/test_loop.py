"""The closed loop, the scenario presets and the ``rlbmi run`` / ``rlbmi scenarios`` commands."""

from __future__ import annotations

import statistics
import subprocess
import sys

import numpy as np
import pytest
from conftest import read_table, verdict_cells

from app.cli.main import main
from app.experiment.loop import run_session
from app.experiment.metrics import metrics_columns
from app.experiment.scenarios import SCENARIOS, get_scenario
from decoder import QKTD


def test_the_loop_couples_env_and_decoder_as_the_paper_says() -> None:
    """Replaying the session's states into a fresh decoder reproduces every decision and TD error."""
    session = run_session(get_scenario("paper-exp2"), seed=3)
    fresh = QKTD(n_actions=2)
    for record in session.trials:
        x = record.state
        np.testing.assert_array_equal(fresh.q_of(x), record.q)
        np.testing.assert_allclose(fresh.q_values(x[None])[0], record.q, rtol=1e-12, atol=1e-15)
        action = fresh.act(x)
        assert action == record.action
        # Reward +1 exactly when the arm went to the assigned target (left = A, right = B).
        assert record.success == (action == record.target)
        assert record.reward == (1.0 if record.success else -1.0)
        assert fresh.update(x, action, record.reward) == record.td_error
        assert fresh.n_centers == record.n_centers
    np.testing.assert_array_equal(fresh.coefficients, session.decoder.coefficients)


def test_paper_exp1_is_calibrated() -> None:
    """Paper: 90% success, only the first trial of each target wrong. Median over 20 seeds >= 0.85."""
    scenario = get_scenario("paper-exp1")
    rates = []
    for seed in range(20):
        session = run_session(scenario, seed=seed)
        assert [sum(t.target == k for t in session.trials) for k in (0, 1)] == [10, 10]
        rates.append(session.success_rate)
        # An engaged subject: every failure is the decoder's, while it is still learning (first half).
        assert all(t.trial <= 10 for t in session.trials if not t.success)
    assert statistics.median(rates) >= 0.85


def test_paper_exp2_is_calibrated_and_its_failures_are_mostly_lapses() -> None:
    """Paper: 41/53 = 77%. Median over 20 seeds in [0.70, 0.85], most failures on ground-truth lapses."""
    scenario = get_scenario("paper-exp2")
    rates, lapse_share = [], []
    for seed in range(20):
        session = run_session(scenario, seed=seed)
        assert [sum(t.target == k for t in session.trials) for k in (0, 1)] == [27, 26]
        rates.append(session.success_rate)
        failures = [t for t in session.trials if not t.success]
        lapse_share.append(sum(t.lapse for t in failures) / len(failures))
    assert 0.70 <= statistics.median(rates) <= 0.85
    assert statistics.median(lapse_share) > 0.5


def test_center_out_exercises_multi_step_kt_d() -> None:
    scenario = get_scenario("center-out-4").with_overrides(n_trials=40)
    assert scenario.decoder["discount"] < 1 and scenario.decoder["trace_decay"] > 0
    session = run_session(scenario, seed=0)
    steps = [t.steps for t in session.trials]
    assert max(steps) > 1
    assert session.decoder.n_states_seen == sum(steps)
    for record in session.trials:
        assert record.success == (record.reward == 1.0)
        assert len(record.td_errors) == record.steps == len(record.states)


def test_reorganization_scenario_changes_the_population_mid_session() -> None:
    scenario = get_scenario("reorganization")
    session = run_session(scenario, seed=0)
    at = scenario.subject.reorganization.at_trial
    before = np.stack([t.state for t in session.trials[:at]])
    after = np.stack([t.state for t in session.trials[at:]])
    silent_after = np.flatnonzero(after.max(axis=0) == 0)
    assert len(silent_after) == round(scenario.subject.reorganization.drop_share * 14)
    assert np.all(before[:, silent_after].max(axis=0) > 0)


# -------------------------------------------------------------------- CLI
def test_scenarios_lists_every_preset_on_one_line(capsys) -> None:
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(SCENARIOS)
    for name in ("paper-exp1", "paper-exp2", "reorganization", "center-out-4"):
        assert name in SCENARIOS


def test_run_writes_the_metrics_table(tmp_path) -> None:
    path = tmp_path / "m.csv"
    assert main(["run", "--scenario", "paper-exp1", "--seed", "4", "--metrics", str(path), "--headless"]) == 0
    rows = read_table(path)
    assert list(rows[0]) == metrics_columns(("left", "right"))
    for column in ("trial", "target", "action", "reward", "success", "td_error", "q_left", "q_right"):
        assert column in rows[0]
    for column in ("kernel_size", "n_centers", "lapse"):
        assert column in rows[0]
    assert [int(r["trial"]) for r in rows] == list(range(1, 21))
    session = run_session(get_scenario("paper-exp1"), seed=4)
    for row, record in zip(rows, session.trials, strict=True):
        assert row["target"] in ("left", "right") and row["action"] in ("left", "right")
        assert int(row["success"]) == (row["target"] == row["action"]) == record.success
        assert float(row["td_error"]) == record.td_error
        assert float(row["q_left"]) == record.q[0] and float(row["q_right"]) == record.q[1]
        assert int(row["n_centers"]) == record.n_centers
    assert rows[0]["kernel_size"] == ""  # undefined before two states
    assert float(rows[-1]["kernel_size"]) == session.decoder.kernel_size_


def test_decoder_flags_reach_the_decoder(tmp_path) -> None:
    path = tmp_path / "m.csv"
    args = ["run", "--scenario", "paper-exp1", "--trials", "30", "--kernel-size", "7.5", "--step-size", "0.2"]
    assert main([*args, "--quantization", "1e9", "--metrics", str(path), "--headless"]) == 0
    rows = read_table(path)
    assert len(rows) == 30
    assert {float(r["kernel_size"]) for r in rows} == {7.5}
    assert {int(r["n_centers"]) for r in rows} == {1}  # everything merges into the first centre


def test_same_seed_same_table_different_seed_different_table(tmp_path) -> None:
    paths = [tmp_path / f"{k}.csv" for k in range(3)]
    for path, seed in zip(paths, ("5", "5", "6"), strict=True):
        assert main(["run", "--scenario", "paper-exp2", "--seed", seed, "--metrics", str(path), "--headless"]) == 0
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", "--scenario", "nope"], "unknown scenario 'nope'"),
        (["run", "--trials", "0"], "must be > 0"),
        (["run", "--trials", "-3"], "must be > 0"),
        (["run", "--trials", "many"], "expected a whole number"),
        (["run", "--step-size", "0"], "must be > 0"),
        (["run", "--step-size", "nan"], "must be finite"),
        (["run", "--kernel-size", "-1"], "'adaptive'"),
        (["run", "--quantization", "-1"], "must be >= 0"),
        (["run", "--seed", "-1"], "must be >= 0"),
        (["run", "--metrics", "/nonexistent-folder/m.csv"], "does not exist"),
        (["fly"], "invalid choice"),
    ],
)
def test_usage_errors_exit_2_with_one_line_and_write_nothing(args, message, tmp_path, capsys) -> None:
    if args[0] == "run" and "--metrics" not in args:
        args = [*args, "--metrics", str(tmp_path / "m.csv")]
    try:
        code = main(args)
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / "m.csv").exists()


@pytest.mark.slow
def test_the_entry_point_reports_a_usage_error_without_a_traceback() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "app", "run", "--scenario", "paper-exp1", "--step-size", "-2"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].endswith("(see rlbmi run --help)")


def test_the_table_attributes_every_failed_trial_and_no_successful_one(tmp_path) -> None:
    from app.analysis.attribution import attribute_session

    path = tmp_path / "m.csv"
    assert main(["run", "--scenario", "lapses", "--seed", "3", "--metrics", str(path), "--headless"]) == 0
    rows = read_table(path)
    expected = attribute_session(run_session(get_scenario("lapses"), seed=3))
    for row in rows:
        cells = (row["attribution"], row["attribution_causal"], row["p_user"], row["p_user_causal"])
        if row["success"] == "1":
            assert cells == ("", "", "", "")
        else:
            assert set(cells[:2]) <= {"user", "decoder", "undetermined"} and all(cells)
        # Live causal cells and the end-of-run hindsight ones equal an independent attribution of the session.
        assert cells == verdict_cells(expected, int(row["trial"]))
    assert not list(tmp_path.glob(".*partial"))
