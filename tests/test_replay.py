"""Replaying a recorded session (NWB, NPZ, CSV) through the decoder: loading, validation and the replay loop."""

from __future__ import annotations

import csv
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import read_table, rrd_verify
from pynwb import NWBHDF5IO, NWBFile

from app.experiment.loop import run_session
from app.experiment.metrics import metrics_columns, write_metrics
from app.experiment.records import NO_GROUND_TRUTH
from app.experiment.replay import (
    REPLAY_TASK,
    ReplayedTrial,
    replay_loop,
    replay_session,
    replay_summary_line,
    replay_trials,
)
from app.experiment.scenarios import PAPER_DECODER, get_scenario
from app.recordings import (
    MATOptions,
    NWBOptions,
    ReadOptions,
    RecordingError,
    TableOptions,
    firing_rates,
    load_recording,
)
from app.recordings.examples import write_example_nwb
from decoder import QKTD

START = datetime(2024, 1, 1, tzinfo=UTC)
WINDOW_SECS = 2.0


# ------------------------------------------------------------------ builders
def write_nwb(
    path: Path,
    trials: list[dict[str, Any]] | None,
    units: list[list[float]] | None,
) -> Path:
    """An NWB file with a trials table (columns from the first trial's keys) and a units table."""
    nwb = NWBFile(session_description="test session", identifier=path.stem, session_start_time=START)
    if trials is not None:
        for name in trials[0]:
            if name not in ("start_time", "stop_time"):
                nwb.add_trial_column(name=name, description=f"the {name}")
        for trial in trials:
            nwb.add_trial(**trial)
    for spikes in units or []:
        nwb.add_unit(spike_times=np.asarray(spikes, dtype=np.float64))
    with NWBHDF5IO(str(path), mode="w") as io:
        io.write(nwb)
    return path


def base_trials() -> list[dict[str, Any]]:
    """Four trials, 4 s apart, go cue 1 s after the start: A, B, A, B."""
    return [
        {"start_time": 4.0 * k, "stop_time": 4.0 * k + 3.5, "go_cue_time": 4.0 * k + 1.0, "target": "AB"[k % 2]}
        for k in range(4)
    ]


def base_units() -> list[list[float]]:
    """Unit 0 fires on A trials, unit 1 on B trials, unit 2 everywhere (one spike per window)."""
    unit0 = [1.2, 1.4, 9.2, 9.3, 9.4]
    unit1 = [5.5, 13.5, 13.6]
    unit2 = [1.9, 5.9, 9.9, 13.9]
    return [unit0, unit1, unit2]


def write_npz(path: Path, **arrays: Any) -> Path:
    np.savez(path, **arrays)
    return path


def write_csv(path: Path, rows: list[list[Any]]) -> Path:
    with open(path, "w", newline="", encoding="utf-8") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)
    return path


def good_csv_rows() -> list[list[Any]]:
    return [["trial", "target", "unit_0", "unit_1"], [1, "A", 10.0, 1.0], [2, "B", 1.0, 10.0], [3, "A", 9.0, 2.0]]


# ------------------------------------------------------------ firing rates
def test_nwb_firing_rates_match_hand_counts_over_the_half_open_window(tmp_path: Path) -> None:
    go = [1.0, 5.1, 9.0]
    trials = [
        {"start_time": 0.0, "stop_time": 3.5, "go_cue_time": go[0], "target": "A"},
        {"start_time": 4.0, "stop_time": 7.5, "go_cue_time": go[1], "target": "B"},
        {"start_time": 8.0, "stop_time": 11.5, "go_cue_time": go[2], "target": "A"},
    ]
    unit0 = [
        0.5,  # before the go cue: out
        go[0],  # exactly at the go cue: in
        1.5,
        2.9,
        go[0] + WINDOW_SECS,  # exactly at go cue + window: out
        go[1] + WINDOW_SECS,  # 7.1 as the loader computes it: out
        go[2] + 0.5,
    ]
    unit1 = [go[1], 6.0, 6.5, 7.0, 10.9, 3.2]  # unsorted on purpose: the loader sorts
    path = write_nwb(tmp_path / "hand.nwb", trials, [unit0, unit1])
    rec = load_recording(path, ReadOptions(nwb=NWBOptions(window_secs=WINDOW_SECS)))
    # Trial 1: unit 0 has 1.0, 1.5, 2.9 -> 3 spikes / 2 s = 1.5 Hz; unit 1 has none in [1, 3).
    # Trial 2: unit 0 none in [5.1, 7.1); unit 1 has 5.1, 6.0, 6.5, 7.0 -> 2 Hz.
    # Trial 3: unit 0 has 9.5 -> 0.5 Hz; unit 1 has 10.9 -> 0.5 Hz.
    np.testing.assert_array_equal(rec.states, [[1.5, 0.0], [0.0, 2.0], [0.5, 0.5]])
    assert rec.states.dtype == np.float64
    assert rec.unit_names == ("unit_0", "unit_1")
    assert rec.target_labels == ("A", "B") and rec.action_names == ("A", "B")
    np.testing.assert_array_equal(rec.targets, [0, 1, 0])
    np.testing.assert_array_equal(rec.go_cue_times, go)
    assert rec.outcomes is None and rec.format == "nwb" and rec.window_secs == WINDOW_SECS
    # A different window: [go, go + 1) counts 1.0 and 1.5 of unit 0 on trial 1.
    assert load_recording(path, ReadOptions(nwb=NWBOptions(window_secs=1.0))).states[0, 0] == 2.0
    with pytest.raises(ValueError, match="read-only"):
        rec.states[0, 0] = 1.0


def test_firing_rates_function_counts_the_go_cue_in_and_the_window_end_out() -> None:
    spikes = [np.array([1.0, 2.0, 3.0]), np.array([])]
    rates, counts = firing_rates(spikes, np.array([1.0, 2.0]), window_secs=1.0)
    np.testing.assert_array_equal(counts, [[1, 0], [1, 0]])
    np.testing.assert_array_equal(rates, [[1.0, 0.0], [1.0, 0.0]])


# ----------------------------------------------------------------- formats
@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_example_nwb(tmp_path_factory.mktemp("example") / "example.nwb", n_trials=30, seed=4)


def same_content_as(rec: Any, folder: Path) -> tuple[Path, Path]:
    """The recording's states, targets and outcomes written as NPZ and as CSV (exact floats via repr)."""
    labels = np.array([rec.target_labels[k] for k in rec.targets])
    npz = write_npz(folder / "same.npz", states=rec.states, targets=labels, outcomes=rec.outcomes)
    rows: list[list[Any]] = [["trial", "target", "success", *rec.unit_names]]
    for k in range(rec.n_trials):
        rows.append([k + 1, labels[k], str(bool(rec.outcomes[k])).lower(), *(repr(float(v)) for v in rec.states[k])])
    return npz, write_csv(folder / "same.csv", rows)


def test_nwb_npz_and_csv_with_the_same_content_give_identical_replays(example: Path, tmp_path: Path) -> None:
    nwb = load_recording(example)
    npz_path, csv_path = same_content_as(nwb, tmp_path)
    recordings = [nwb, load_recording(npz_path), load_recording(csv_path)]
    sessions = [replay_session(rec, seed=1) for rec in recordings]
    first = sessions[0]
    for rec, session in zip(recordings[1:], sessions[1:], strict=True):
        np.testing.assert_array_equal(rec.states, nwb.states)
        np.testing.assert_array_equal(rec.targets, nwb.targets)
        np.testing.assert_array_equal(rec.outcomes, nwb.outcomes)
        assert rec.unit_names == nwb.unit_names and rec.target_labels == nwb.target_labels
        assert rec.go_cue_times is None and rec.window_secs is None
        for a, b in zip(first.trials, session.trials, strict=True):
            assert (a.action, a.reward, a.success, a.td_error, a.n_centers) == (
                b.action,
                b.reward,
                b.success,
                b.td_error,
                b.n_centers,
            )
            assert a.kernel_size == b.kernel_size or (np.isnan(a.kernel_size) and np.isnan(b.kernel_size))
            np.testing.assert_array_equal(a.q, b.q)
            assert a.recorded_success == b.recorded_success
        np.testing.assert_array_equal(first.decoder.coefficients, session.decoder.coefficients)
        np.testing.assert_array_equal(first.decoder.centers, session.decoder.centers)


@pytest.mark.parametrize("epsilon", [0.0, 0.2])
def test_a_replay_decides_exactly_as_a_fresh_decoder_fed_the_same_states(example: Path, epsilon: float) -> None:
    rec = load_recording(example)
    settings = {**PAPER_DECODER, "epsilon": epsilon, "seed": 11}
    records = list(replay_trials(rec, QKTD(n_actions=2, **settings)))
    fresh = QKTD(n_actions=2, **settings)
    assert len(records) == rec.n_trials
    for k, record in enumerate(records):
        x = rec.states[k]
        assert isinstance(record, ReplayedTrial) and record.trial == k + 1
        np.testing.assert_array_equal(record.state, x)
        np.testing.assert_allclose(fresh.q_values(x[None])[0], record.q, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(fresh.q_of(x), record.q)  # what app.experiment.loop records
        action = fresh.act(x)
        assert record.action == action and record.actions.tolist() == [action]
        assert record.target == rec.targets[k]
        assert record.success == (action == rec.targets[k])
        assert record.reward == (1.0 if record.success else -1.0)
        assert fresh.update(x, action, record.reward) == record.td_error == record.td_errors[0]
        assert (record.n_centers, record.steps) == (fresh.n_centers, 1)
        assert record.lapse is False and record.lapse_kind == NO_GROUND_TRUTH
        assert record.recorded_success == bool(rec.outcomes[k])
        info = record.infos[0]
        assert len(record.infos) == 1 and info["action_name"] == ("A", "B")[action]
        assert info["target"] == rec.target_labels[rec.targets[k]] and info["go_cue_secs"] == rec.go_cue_times[k]
        assert info["recorded_success"] == record.recorded_success and info["success"] == record.success
        # The typed fields a recording reads: the recorded go cue; no protocol events, arm motion or LEDs.
        assert record.go_cue_secs == rec.go_cue_times[k] and record.events is None
        assert (record.motions, record.led, record.led_intervals) == ((), "", ())
    replayed = QKTD(n_actions=2, **settings)
    for _ in replay_trials(rec, replayed):
        pass
    np.testing.assert_array_equal(replayed.coefficients, fresh.coefficients)
    np.testing.assert_array_equal(replayed.centers, fresh.centers)


def test_replaying_a_simulated_session_reproduces_the_closed_loop(tmp_path: Path) -> None:
    """The simulated run's states and targets, saved and replayed, give back every record of app.experiment.loop."""
    session = run_session(get_scenario("paper-exp2"), seed=3)
    states = np.stack([t.state for t in session.trials])
    targets = np.array([session.target_labels[t.target] for t in session.trials])
    outcomes = np.array([t.success for t in session.trials])
    rec = load_recording(write_npz(tmp_path / "sim.npz", states=states, targets=targets, outcomes=outcomes))
    assert rec.target_labels == session.target_labels == rec.action_names  # the file's labels name the actions
    replayed = replay_session(rec, seed=3)
    for a, b in zip(session.trials, replayed.trials, strict=True):
        assert (a.trial, a.target, a.action, a.reward, a.success) == (b.trial, b.target, b.action, b.reward, b.success)
        assert (a.td_error, a.n_centers) == (b.td_error, b.n_centers) and b.recorded_success == a.success
        assert a.kernel_size == b.kernel_size or (np.isnan(a.kernel_size) and np.isnan(b.kernel_size))
        np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(session.decoder.coefficients, replayed.decoder.coefficients)
    assert replayed.decoder.get_params() == session.decoder.get_params()


def test_a_recording_names_its_targets_and_actions_by_the_files_labels_everywhere(tmp_path: Path) -> None:
    """Targets "A" / "B" stay "A" / "B" in the table (targets, actions, Q columns): no renaming to left / right."""
    states = np.array([[5.0, 1.0], [1.0, 5.0], [4.0, 2.0], [2.0, 6.0], [6.0, 1.0], [1.0, 4.0]])
    path = write_npz(tmp_path / "ab.npz", states=states, targets=np.array(["A", "B", "A", "B", "A", "B"]))
    session = replay_session(load_recording(path))
    assert session.action_names == session.target_labels == ("A", "B")
    table = tmp_path / "m.csv"
    write_metrics(session, table)
    rows = read_table(table)
    assert "q_A" in rows[0] and "q_B" in rows[0] and not {"q_left", "q_right"} & set(rows[0])
    assert [row["target"] for row in rows] == ["A", "B", "A", "B", "A", "B"]
    assert {row["action"] for row in rows} <= {"A", "B"}
    assert [row["action"] for row in rows] == [("A", "B")[t.action] for t in session.trials]
    assert [float(row["q_B"]) for row in rows] == [t.q[1] for t in session.trials]


def test_the_example_session_replays_to_its_recorded_outcomes_and_the_loop_outputs_apply(
    example: Path, tmp_path: Path
) -> None:
    rec = load_recording(example)
    assert rec.n_trials == 30 and rec.n_units == 14 and rec.target_counts == (15, 15)
    assert rec.outcomes is not None and rec.outcomes.dtype == bool
    seen = []
    session = replay_session(rec, on_trial=lambda record, dec, s: seen.append((record.trial, len(s.trials))))
    assert seen == [(k, k) for k in range(1, 31)]
    # The example's outcomes are the paper's decoder run online on the same states.
    assert [t.success for t in session.trials] == rec.outcomes.tolist()
    assert session.scenario.task == REPLAY_TASK and session.action_names == ("A", "B")
    assert session.scenario.target_counts == (15, 15) and session.scenario.n_trials == 30
    assert "same outcome on 30/30" in replay_summary_line(session)
    # The loop form stops between trials with the finished ones intact, as app.experiment.loop.trials does.
    loop = replay_loop(rec, decoder_settings={"step_size": 0.25})
    record, dec, partial = next(loop)
    while record.trial < 5:
        record, dec, partial = next(loop)
    loop.close()
    assert len(partial.trials) == 5 and dec.n_centers == 5 and partial.scenario.decoder["step_size"] == 0.25
    table = tmp_path / "metrics.csv"
    write_metrics(session, table)
    rows = read_table(table)
    assert list(rows[0]) == metrics_columns(("A", "B"), recorded=True) and len(rows) == 30
    assert {row["target"] for row in rows} == {"A", "B"} and {row["lapse_kind"] for row in rows} == {""}
    assert {row["lapse"] for row in rows} == {""}  # no ground truth in real data: left empty, not "0"
    assert [row["recorded_success"] for row in rows] == [str(int(x)) for x in rec.outcomes]
    # The same seed writes the same content.
    again = load_recording(write_example_nwb(tmp_path / "again.nwb", n_trials=30, seed=4))
    np.testing.assert_array_equal(again.states, rec.states)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.nwb", "metrics.csv"]  # no temporary left


def test_labels_sort_numerically_for_integer_targets_and_a_given_label_set_fixes_the_order(tmp_path: Path) -> None:
    states = np.array([[1.0, 2.0], [3.0, 1.0], [2.0, 2.0], [5.0, 0.5]])
    rec = load_recording(write_npz(tmp_path / "ints.npz", states=states, targets=np.array([10, 2, 1, 2])))
    assert rec.target_labels == ("1", "2", "10") and rec.action_names == ("1", "2", "10")
    np.testing.assert_array_equal(rec.targets, [2, 1, 0, 1])
    session = replay_session(rec)
    assert session.decoder.n_actions == 3 and len(session.trials[0].q) == 3
    path = write_npz(tmp_path / "ab.npz", states=states, targets=np.array(["A", "B", "A", " B "]))
    rec = load_recording(path, ReadOptions(target_labels=("B", "A", "C")))
    assert rec.target_labels == ("B", "A", "C") and rec.action_names == ("B", "A", "C")
    np.testing.assert_array_equal(rec.targets, [1, 0, 1, 0])
    rec = load_recording(write_npz(tmp_path / "bytes.npz", states=states, targets=np.array([b"B", b"A", b"A", b"B"])))
    assert rec.target_labels == ("A", "B") and rec.targets.tolist() == [1, 0, 0, 1]
    rec = load_recording(path, ReadOptions(target_labels=("B", "A")))
    assert rec.action_names == ("B", "A")  # label k is reached by action k
    with pytest.raises(ValueError, match="the decoder has 2 actions, the recording 3 targets"):
        replay_trials(load_recording(path, ReadOptions(target_labels=("A", "B", "C"))), QKTD(n_actions=2))
    with pytest.raises(ValueError, match="the decoder's states have 3 units, the recording's 2"):
        trained = QKTD(n_actions=2)
        trained.update(np.ones(3), 0, 1.0)
        replay_trials(rec, trained)


def test_outcome_columns_are_found_by_name_and_words_are_accepted(tmp_path: Path) -> None:
    trials = base_trials()
    for trial, word in zip(trials, ["Success", "failure", "hit", "MISS"], strict=True):
        trial["outcome"] = word
    rec = load_recording(write_nwb(tmp_path / "words.nwb", trials, base_units()))
    assert rec.outcomes.tolist() == [True, False, True, False]
    rows = [["target", "result", "unit_0"], ["A", 1, 3.0], ["B", 0, 4.0]]
    path = write_csv(tmp_path / "result.csv", rows)
    assert load_recording(path).outcomes is None and load_recording(path).unit_names == ("result", "unit_0")
    outcome = ReadOptions(table=TableOptions(outcome_column="result"))
    assert load_recording(path, outcome).outcomes.tolist() == [True, False]
    npz = write_npz(tmp_path / "o.npz", states=np.eye(2) + 1, targets=np.array([0, 1]), outcomes=np.array([1, 0]))
    assert load_recording(npz).outcomes.tolist() == [True, False]
    npz = write_npz(
        tmp_path / "n.npz", states=np.eye(2) + 1, targets=np.array(["x", "y"]), unit_names=np.array(["m1a", "m1b"])
    )
    assert load_recording(npz).unit_names == ("m1a", "m1b")


def test_selectable_go_cue_and_target_columns(tmp_path: Path) -> None:
    trials = [
        {"start_time": t["start_time"], "stop_time": t["stop_time"], "cue": t["go_cue_time"], "side": t["target"]}
        for t in base_trials()
    ]
    path = write_nwb(tmp_path / "named.nwb", trials, base_units())
    rec = load_recording(path, ReadOptions(nwb=NWBOptions(go_cue_column="cue", target_column="side")))
    np.testing.assert_array_equal(rec.states, [[1.0, 0.0, 0.5], [0.0, 0.5, 0.5], [1.5, 0.0, 0.5], [0.0, 1.0, 0.5]])
    csv_path = write_csv(tmp_path / "side.csv", [["side", "u"], ["A", 1.0], ["B", 2.0]])
    assert load_recording(csv_path, ReadOptions(table=TableOptions(target_column="side"))).target_labels == ("A", "B")


def test_bad_arguments_are_value_errors() -> None:
    for bad in (0.0, -1.0, float("nan"), float("inf"), "2"):
        with pytest.raises(ValueError, match="window_secs"):
            NWBOptions(window_secs=bad)
    with pytest.raises(ValueError, match="target_labels"):
        ReadOptions(target_labels=("A", "A"))
    with pytest.raises(ValueError, match="target_labels"):
        ReadOptions(target_labels="AB")
    with pytest.raises(ValueError, match="window_ms"):
        MATOptions(window_ms=(300, 0))


# -------------------------------------------------------------- bad files
def nwb_case(edit: Callable[[list[dict[str, Any]], list[list[float]]], Any]) -> Callable[[Path], Path]:
    def build(folder: Path) -> Path:
        trials, units = base_trials(), base_units()
        edit(trials, units)
        return write_nwb(folder / "bad.nwb", trials, units)

    return build


def drop(column: str) -> Callable[[list[dict[str, Any]], list[list[float]]], None]:
    def edit(trials: list[dict[str, Any]], units: list[list[float]]) -> None:
        for trial in trials:
            del trial[column]

    return edit


def set_trial(k: int, **values: Any) -> Callable[[list[dict[str, Any]], list[list[float]]], None]:
    def edit(trials: list[dict[str, Any]], units: list[list[float]]) -> None:
        trials[k].update(values)

    return edit


def silence_trial_2(trials: list[dict[str, Any]], units: list[list[float]]) -> None:
    for spikes in units:
        spikes[:] = [t for t in spikes if not 5.0 <= t < 7.0]


def truncated(build: Callable[[Path], Path]) -> Callable[[Path], Path]:
    def make(folder: Path) -> Path:
        path = build(folder)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        return path

    return make


def npz_case(**arrays: Any) -> Callable[[Path], Path]:
    return lambda folder: write_npz(folder / "bad.npz", **arrays)


def csv_case(rows: list[list[Any]]) -> Callable[[Path], Path]:
    return lambda folder: write_csv(folder / "bad.csv", rows)


def raw_file(name: str, data: bytes) -> Callable[[Path], Path]:
    def make(folder: Path) -> Path:
        path = folder / name
        path.write_bytes(data)
        return path

    return make


def npy_as_npz(folder: Path) -> Path:
    path = folder / "bad.npz"
    with open(path, "wb") as f:
        np.save(f, np.ones((2, 2)))
    return path


def no_units(folder: Path) -> Path:
    return write_nwb(folder / "bad.nwb", base_trials(), None)


def no_trials_table(folder: Path) -> Path:
    return write_nwb(folder / "bad.nwb", None, base_units())


def zero_trials(folder: Path) -> Path:
    nwb = NWBFile(session_description="test session", identifier="zero", session_start_time=START)
    # An empty column needs its dtype spelled out (hdmf cannot infer it from no rows).
    nwb.add_trial_column(name="go_cue_time", description="the go cue", data=np.zeros(0))
    nwb.add_trial_column(name="target", description="the target", data=np.zeros(0, dtype="U1"))
    nwb.add_unit(spike_times=np.array([1.0]))
    path = folder / "bad.nwb"
    with NWBHDF5IO(str(path), mode="w") as io:
        io.write(nwb)
    return path


STATES = np.array([[1.0, 2.0], [2.0, 1.0], [3.0, 1.0]])
TARGETS = np.array(["A", "B", "A"])
CSV_HEADER = ["target", "unit_0", "unit_1"]

BAD_FILES: list[tuple[str, Callable[[Path], Path], ReadOptions | None, str]] = [
    ("missing", lambda folder: folder / "absent.nwb", None, "does not exist"),
    ("folder", lambda folder: (folder / "dir.nwb").mkdir() or folder / "dir.nwb", None, "is a folder"),
    ("extension", raw_file("session.xlsx", b"PK"), None, "unknown extension '.xlsx'; expected .nwb, .npz, .csv, .mat"),
    ("empty-nwb", raw_file("bad.nwb", b""), None, "the file is empty"),
    ("empty-npz", raw_file("bad.npz", b""), None, "the file is empty"),
    ("empty-csv", raw_file("bad.csv", b""), None, "the file is empty"),
    ("blank-csv", raw_file("bad.csv", b"\n\n"), None, "no header row"),
    # NWB
    ("nwb-truncated", truncated(nwb_case(lambda t, u: None)), None, "cannot be read as NWB (Unable to"),
    ("nwb-foreign", raw_file("bad.nwb", b"this is not an HDF5 file"), None, "cannot be read as NWB"),
    ("nwb-no-trials-table", no_trials_table, None, "the file has no trials table"),
    ("nwb-zero-trials", zero_trials, None, "the trials table has no trials"),
    ("nwb-no-units", no_units, None, "the file has no units table"),
    (
        "nwb-no-go-cue-column",
        nwb_case(drop("go_cue_time")),
        None,
        "no go-cue column 'go_cue_time' (columns: start_time, stop_time, target)",
    ),
    (
        "nwb-unknown-go-cue-column",
        nwb_case(lambda t, u: None),
        ReadOptions(nwb=NWBOptions(go_cue_column="cue")),
        "no go-cue column 'cue' (columns: start_time, stop_time, go_cue_time, target)",
    ),
    ("nwb-no-target-column", nwb_case(drop("target")), None, "no target column 'target' (columns: start_time"),
    (
        "nwb-unknown-outcome-column",
        nwb_case(lambda t, u: None),
        ReadOptions(nwb=NWBOptions(outcome_column="result")),
        "no outcome column",
    ),
    ("nwb-nan-go-cue", nwb_case(set_trial(1, go_cue_time=float("nan"))), None, "trial 2 has no go cue (go_cue_time"),
    ("nwb-go-cue-after", nwb_case(set_trial(2, go_cue_time=20.0)), None, "trial 3's go cue 20 s is outside the trial"),
    ("nwb-go-cue-before", nwb_case(set_trial(0, go_cue_time=-0.5)), None, "trial 1's go cue -0.5 s is outside"),
    ("nwb-stop-before-start", nwb_case(set_trial(3, stop_time=11.0)), None, "trial 4 stops (11 s) before it starts"),
    (
        "nwb-silent-trial",
        nwb_case(silence_trial_2),
        None,
        "trial 2 has no spikes: no unit fired in [go cue, go cue + 2 s)",
    ),
    ("nwb-one-target", nwb_case(lambda t, u: [x.update(target="A") for x in t]), None, "only one target 'A' in 4"),
    (
        "nwb-unknown-label",
        nwb_case(set_trial(2, target="C")),
        ReadOptions(target_labels=("A", "B")),
        "trial 3's target 'C' is not one of the labels A, B",
    ),
    ("nwb-float-targets", nwb_case(lambda t, u: [x.update(target=0.5) for x in t]), None, "strings or integers"),
    (
        "nwb-bad-outcome",
        nwb_case(lambda t, u: [x.update(outcome="maybe") for x in t]),
        None,
        "trial 1's outcome 'maybe' is not a success or failure",
    ),
    ("nwb-nan-spike", nwb_case(lambda t, u: u[1].append(float("nan"))), None, "unit_1 has NaN or infinite spike times"),
    # NPZ
    ("npz-truncated", truncated(npz_case(states=STATES, targets=TARGETS)), None, "cannot be read as NPZ"),
    ("npz-single-array", npy_as_npz, None, "not an NPZ archive"),
    ("npz-foreign", raw_file("bad.npz", b"not a zip archive"), None, "not an NPZ archive (no zip or .npy header)"),
    (
        "npz-object",
        npz_case(states=STATES, targets=np.array(["A", "B", None], dtype=object)),
        None,
        "object arrays are not accepted",
    ),
    ("npz-no-targets", npz_case(states=STATES), None, "missing array 'targets' (the file has: states)"),
    (
        "npz-unknown-array",
        npz_case(states=STATES, targets=TARGETS, outcome=np.ones(3)),
        None,
        "unknown array 'outcome' (accepted: states, targets, outcomes, unit_names; the file has:",
    ),
    (
        "npz-1d-states",
        npz_case(states=np.ones(3), targets=TARGETS),
        None,
        "states must be 2-D (trials x units), got shape (3,)",
    ),
    ("npz-3d-states", npz_case(states=np.ones((3, 2, 1)), targets=TARGETS), None, "states must be 2-D"),
    ("npz-zero-trials", npz_case(states=np.ones((0, 2)), targets=TARGETS[:0]), None, "no trials"),
    ("npz-zero-units", npz_case(states=np.ones((3, 0)), targets=TARGETS), None, "no units"),
    ("npz-text-states", npz_case(states=np.array([["1", "2"]] * 3), targets=TARGETS), None, "states must be numbers"),
    ("npz-length", npz_case(states=STATES, targets=TARGETS[:2]), None, "targets has 2 entries, states has 3 trials"),
    ("npz-2d-targets", npz_case(states=STATES, targets=TARGETS[:, None]), None, "targets must be 1-D"),
    ("npz-nan", npz_case(states=np.where(STATES == 3.0, np.nan, STATES), targets=TARGETS), None, "trial 3 has a NaN"),
    (
        "npz-inf",
        npz_case(states=np.where(STATES == 3.0, np.inf, STATES), targets=TARGETS),
        None,
        "NaN or infinite rate",
    ),
    (
        "npz-negative",
        npz_case(states=np.where(STATES == 3.0, -3.0, STATES), targets=TARGETS),
        None,
        "trial 3 has a negative rate -3 Hz for unit_0",
    ),
    ("npz-silent", npz_case(states=STATES * [[1], [0], [1]], targets=TARGETS), None, "trial 2 has no spikes"),
    ("npz-one-target", npz_case(states=STATES, targets=np.array(["A"] * 3)), None, "only one target 'A' in 3 trials"),
    ("npz-float-targets", npz_case(states=STATES, targets=np.array([0.0, 1.0, 0.0])), None, "strings or integers"),
    (
        "npz-empty-target",
        npz_case(states=STATES, targets=np.array(["A", " ", "B"])),
        None,
        "trial 2 has an empty target",
    ),
    (
        "npz-outcomes-length",
        npz_case(states=STATES, targets=TARGETS, outcomes=np.ones(2, dtype=bool)),
        None,
        "outcomes must have one entry per trial (3)",
    ),
    (
        "npz-unknown-label",
        npz_case(states=STATES, targets=np.array(["A", "B", "left"])),
        ReadOptions(target_labels=("A", "B")),
        "trial 3's target 'left' is not one of the labels A, B",
    ),
    # CSV
    ("csv-header-only", csv_case([CSV_HEADER]), None, "no trials (only a header)"),
    (
        "csv-no-target",
        csv_case([["unit_0", "unit_1"], [1, 2], [2, 1]]),
        None,
        "no target column 'target' (columns: unit_0",
    ),
    ("csv-no-units", csv_case([["target", "outcome"], ["A", 1], ["B", 0]]), None, "no unit columns"),
    ("csv-duplicate", csv_case([["target", "u", "u"], ["A", 1, 2], ["B", 2, 1]]), None, "'u' appears more than once"),
    ("csv-ragged", csv_case([CSV_HEADER, ["A", 1, 2], ["B", 2]]), None, "line 3 has 2 cells, the header has 3"),
    ("csv-text", csv_case([CSV_HEADER, ["A", 1, 2], ["B", "lots", 1]]), None, "trial 2 (line 3) has 'lots' for unit_0"),
    ("csv-empty-cell", csv_case([CSV_HEADER, ["A", 1, 2], ["B", "", 1]]), None, "has '' for unit_0"),
    ("csv-nan", csv_case([CSV_HEADER, ["A", 1, 2], ["B", "nan", 1]]), None, "trial 2 (line 3) has a NaN or infinite"),
    ("csv-negative", csv_case([CSV_HEADER, ["A", 1, 2], ["B", 1, -0.5]]), None, "negative rate -0.5 Hz for unit_1"),
    ("csv-silent", csv_case([CSV_HEADER, ["A", 1, 2], ["B", 0, 0.0]]), None, "trial 2 (line 3) has no spikes"),
    ("csv-one-target", csv_case([CSV_HEADER, ["A", 1, 2], ["A", 2, 1]]), None, "only one target 'A'"),
    ("csv-bad-outcome", csv_case([["target", "success", "u"], ["A", "yes", 1], ["B", 0, 2]]), None, "outcome 'yes'"),
    ("csv-latin1", raw_file("bad.csv", "target,u\nA,1\nB\xe9,2\n".encode("latin-1")), None, "not UTF-8 text"),
    (
        "csv-unknown-outcome-column",
        csv_case(good_csv_rows()),
        ReadOptions(table=TableOptions(outcome_column="result")),
        "the header has no outcome column 'result' (columns: trial, target, unit_0, unit_1)",
    ),
]


@pytest.mark.parametrize(("build", "options", "expected"), [c[1:] for c in BAD_FILES], ids=[c[0] for c in BAD_FILES])
def test_a_bad_file_is_one_line_naming_the_file_and_the_problem(
    tmp_path: Path, build: Callable[[Path], Path], options: ReadOptions | None, expected: str
) -> None:
    path = build(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    with pytest.raises(RecordingError) as caught:
        load_recording(path, options)
    message = str(caught.value)
    assert "\n" not in message
    assert str(path) in message
    assert expected in message
    # Never the reader's traceback: no chained h5py / zipfile / numpy exception is shown.
    assert caught.value.__cause__ is None
    assert caught.value.__context__ is None or caught.value.__suppress_context__
    assert isinstance(caught.value, ValueError)
    assert sorted(tmp_path.rglob("*")) == before  # nothing written


# ------------------------------------------------------------------ rlbmi replay
@pytest.mark.slow
def test_rlbmi_replay_writes_the_table_and_a_recording(tmp_path: Path) -> None:
    from app.cli.main import main

    source = write_example_nwb(tmp_path / "example.nwb", n_trials=24, seed=2)
    table, rrd = tmp_path / "replay.csv", tmp_path / "replay.rrd"
    args = ["replay", str(source), "--headless", "--save", str(rrd), "--metrics", str(table), "--grid-size", "32"]
    assert main(args) == 0
    rows = read_table(table)
    session = replay_session(load_recording(source))
    assert [int(r["success"]) for r in rows] == [int(t.success) for t in session.trials]
    assert [r["recorded_success"] for r in rows] == [str(int(t.recorded_success)) for t in session.trials]
    assert {r["lapse"] for r in rows} == {""}
    result = rrd_verify(rrd)
    assert result.returncode == 0, result.stderr


def test_rlbmi_replay_of_a_bad_file_is_one_line_exit_2_and_writes_nothing(tmp_path: Path, capsys) -> None:
    from app.cli.main import main

    bad = tmp_path / "bad.npz"
    np.savez(bad, states=np.array([[1.0, np.nan], [2.0, 3.0]]), targets=np.array(["A", "B"]))
    out = tmp_path / "out"
    out.mkdir()
    code = main(["replay", str(bad), "--save", str(out / "r.rrd"), "--metrics", str(out / "m.csv")])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.npz" in err and "NaN or infinite" in err
    assert list(out.iterdir()) == []
