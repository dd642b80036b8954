"""The live closed loop over Lab Streaming Layer: real outlets and inlets on this machine only.

LSL is kept on this machine by ``live_rig`` (an ``lsl_api.cfg`` named in ``LSLAPICFG`` before pylsl loads, with this
test run's own SessionID, shared by every live test module and the subprocesses they start); each test's streams
have their own names.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from conftest import rrd_verify
from live_rig import LiveThread, Rig, scenario_session  # first: it names LSLAPICFG before pylsl loads

from app.experiment.loop import run_session
from app.experiment.replay import replay_session
from app.experiment.scenarios import get_scenario
from app.live.assembler import MarkerKind, ReadyTrial, SkippedTrial, TrialAssembler, parse_marker
from app.live.nwb import spike_times_of_bins
from app.live.session import LiveConfig, latency_summary
from app.live.stream import ScenarioSubject, StreamConfig, run_stream
from app.recordings import load_recording
from app.runs.options import RunOptions

ROOT = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------ the assembler (no LSL)
def _assembler(window: float = 1.0, n_units: int | None = None) -> TrialAssembler:
    return TrialAssembler(window_secs=window, target_labels=("A", "B"), n_units=n_units)


def _go(text: str = "go A"):
    return parse_marker(text)


def test_markers_parse() -> None:
    assert parse_marker("go A").kind == MarkerKind.GO and parse_marker("go A").label == "A"
    assert parse_marker("go").label is None
    assert parse_marker("reward +1").reward == 1.0 and parse_marker("reward -1").reward == -1.0
    assert parse_marker("end").kind == MarkerKind.END
    assert parse_marker("action B").label == "B"
    for text in ("", "go A B", "reward 2", "reward", "hello"):
        assert parse_marker(text).kind == MarkerKind.UNKNOWN


def test_state_sums_the_bins_in_go_to_go_plus_window_and_decides_on_the_closing_bin() -> None:
    a = _assembler(window=1.0)
    # Bins end at 10.0, 10.5, 11.0, 11.5, 12.0: with the go cue at 10.0 the window (10, 11] holds 10.5 and 11.0.
    a.add_marker(10.0, _go("go B"), arrived_at=0.0)
    a.add_bins(np.array([10.0, 10.5]), np.array([[100, 100, 100], [1, 2, 0]]), arrived_at=1.0)
    assert a.pop() == []  # 10.5 < 11.0: the window is still open
    a.add_bins(np.array([11.0]), np.array([[3, 0, 0]]), arrived_at=2.0)
    (trial,) = a.pop()
    assert isinstance(trial, ReadyTrial)
    np.testing.assert_array_equal(trial.counts, [4, 2, 0])
    np.testing.assert_array_equal(trial.state, [4.0, 2.0, 0.0])  # counts / 1 s
    assert trial.target == 1 and trial.n_bins == 2 and trial.completed_at == 2.0


def test_a_go_marker_arriving_after_its_bins_decides_at_once() -> None:
    a = _assembler(window=0.5)
    a.add_bins(np.array([1.1, 1.3, 1.5, 1.7]), np.array([[1, 0], [0, 1], [2, 0], [9, 9]]), arrived_at=1.0)
    a.add_marker(1.0, _go("go A"), arrived_at=5.0)
    (trial,) = a.pop()
    np.testing.assert_array_equal(trial.counts, [3, 1])  # (1.0, 1.5]: 1.1, 1.3, 1.5
    assert trial.completed_at == 5.0


def test_faults_are_reasons_and_skipped_trials() -> None:
    a = _assembler(window=1.0)
    a.add_bins(np.array([0.5]), np.array([[1.0, 1.0]]), arrived_at=0.0)
    a.add_marker(1.0, _go("go C"), arrived_at=0.0)  # unknown target
    a.add_marker(1.0, _go(), arrived_at=0.0)
    a.add_marker(1.0 + 1e-4, _go(), arrived_at=0.0)  # the same go cue again
    a.add_bins(np.array([1.5, 2.0]), np.array([[np.nan, 1.0], [1.0, 1.0]]), arrived_at=0.0)
    a.add_marker(0.9, _go(), arrived_at=0.0)  # older than the last go cue
    a.add_marker(3.0, _go(), arrived_at=0.0)  # nothing in (3, 4]
    a.add_bins(np.array([4.5]), np.array([[1.0, 1.0]]), arrived_at=0.0)
    a.add_marker(5.0, _go(), arrived_at=0.0)
    a.add_bins(np.array([5.5, 6.5]), np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]), arrived_at=0.0)  # 3 channels
    a.add_bins(np.array([6.6]), np.array([[1.0, 1.0]]), arrived_at=0.0)
    a.add_marker(7.0, _go(), arrived_at=0.0)
    a.add_bins(np.array([7.5]), np.array([[1.0, 2.0]]), arrived_at=0.0)
    a.stream_lost()
    a.add_bins(np.array([8.5]), np.array([[1.0, 1.0]]), arrived_at=0.0)
    a.add_marker(9.0, _go(), arrived_at=0.0)
    a.add_bins(np.array([9.5, 10.0]), np.array([[0.5, 1.0], [1.0, 1.0]]), arrived_at=0.0)  # not a count
    a.add_marker(11.0, _go(), arrived_at=0.0)
    a.add_bins(np.array([11.5, 12.0]), np.array([[0.0, 0.0], [0.0, 0.0]]), arrived_at=0.0)  # nobody fired
    a.add_bins(np.array([11.9]), np.array([[5.0, 5.0]]), arrived_at=0.0)  # out of order: dropped
    out = a.pop()
    reasons = [item.reason for item in out]
    assert all(isinstance(item, SkippedTrial) for item in out), out
    assert "unknown target 'C'" in reasons[0]
    assert "NaN sample for unit 0" in reasons[1]
    assert "out of order" in reasons[2]
    assert "no neural data" in reasons[3]
    assert "3 channels, not 2" in reasons[4]
    assert "lost during its window" in reasons[5]
    assert "not a spike count" in reasons[6]
    assert "no unit fired" in reasons[7]
    assert len(out) == 8
    said = " | ".join(a.messages)
    assert "duplicate go marker" in said and "now has 3 channels" in said and "out of order or repeated" in said
    assert a.n_bins == 11  # every usable bin kept (the 3-channel and out-of-order ones dropped)


def test_spike_times_of_bins_replay_the_live_counts_at_the_edges() -> None:
    from app.recordings import firing_rates

    rng = np.random.default_rng(4)
    window = 1.0
    go = np.array([10.0, 11.0, 12.25, 12.5])  # windows touching and overlapping, bins exactly on the edges
    ts = np.round(np.arange(9.0, 15.0, 0.25), 10)
    counts = rng.integers(0, 5, size=(ts.size, 3)).astype(float)
    spikes = spike_times_of_bins(ts, counts, np.concatenate([go, go + window]))
    _, replayed = firing_rates(spikes, go, window_secs=window)
    for k, g in enumerate(go):
        inside = (ts > g) & (ts <= g + window)
        np.testing.assert_array_equal(replayed[k], counts[inside].sum(axis=0))


def _live_style_session(tmp_path: Path, *, window: float) -> tuple[list[ReadyTrial], list, np.ndarray, np.ndarray]:
    """A rig's bins and go markers through the live assembler, decided by the live loop's code (a replay of the
    assembled states): (the ready trials, their records, the bins' timestamps, the bins' counts)."""
    rng = np.random.default_rng(7)
    bin_secs, n_units = 0.05, 4
    ts = np.round(np.arange(1, 400) * bin_secs, 10)
    counts = rng.poisson(3.0, size=(ts.size, n_units)).astype(float)
    labels = ("A", "B")
    assembler = TrialAssembler(window_secs=window, target_labels=labels, n_units=n_units)
    go = [1.0 + 2.5 * k + bin_secs / 4 for k in range(6)]  # a quarter bin after a bin's end, 2.5 s apart
    for k, g in enumerate(go):
        assembler.add_marker(g, parse_marker(f"go {labels[k % 2]}"), arrived_at=0.0)
    assembler.add_bins(ts, counts, arrived_at=0.0)
    ready = assembler.pop()
    assert len(ready) == len(go) and all(isinstance(t, ReadyTrial) for t in ready)
    npz = tmp_path / "assembled.npz"
    np.savez(npz, states=np.stack([t.state for t in ready]), targets=np.array([labels[t.target] for t in ready]))
    records = replay_session(load_recording(npz)).trials
    return ready, records, ts, counts


def test_a_live_nwb_replays_over_its_own_window_and_target_order(tmp_path) -> None:
    """A live session's NWB keeps its window (0.3 s) and its labels: a replay with default options uses both."""
    from app.live.nwb import write_live_nwb
    from app.recordings import NWBOptions, ReadOptions

    ready, records, ts, counts = _live_style_session(tmp_path, window=0.3)
    nwb = write_live_nwb(
        tmp_path / "live.nwb",
        timestamps=ts,
        counts=counts,
        go_secs=[t.go_secs for t in ready],
        trials=records,
        target_labels=("A", "B"),
        window_secs=0.3,
    )
    live_states = np.stack([t.state for t in ready])
    recording = load_recording(nwb)
    assert recording.window_secs == 0.3 and recording.target_labels == ("A", "B")
    np.testing.assert_array_equal(recording.states, live_states)
    over_2s = load_recording(nwb, ReadOptions(nwb=NWBOptions(window_secs=2.0)))
    assert over_2s.window_secs == 2.0 and not np.allclose(over_2s.states, live_states)
    assert [t.action for t in replay_session(recording).trials] == [t.action for t in records]
    # From the command line as well: the same decisions, named by the same labels.
    metrics = tmp_path / "m.csv"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-m", "app", "replay", str(nwb), "--headless", "--metrics", str(metrics)]
    out = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    with open(metrics, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["action"] for r in rows] == [("A", "B")[t.action] for t in records]
    assert [r["target"] for r in rows] == [("A", "B")[t.target] for t in records]
    # The stored labels fix the action order, also for a target that never came up.
    three = write_live_nwb(
        tmp_path / "three.nwb",
        timestamps=ts,
        counts=counts,
        go_secs=[t.go_secs for t in ready],
        trials=records,
        target_labels=("A", "B", "C"),
        window_secs=0.3,
    )
    assert load_recording(three).target_labels == ("A", "B", "C")
    assert load_recording(three, ReadOptions(target_labels=("B", "A"))).target_labels == ("B", "A")


def test_pylsl_is_loaded_by_the_live_commands_only() -> None:
    code = "import sys, app.cli.main; print('pylsl' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.stdout.strip() == "False", out.stderr


# ------------------------------------------------------------------ integration
@pytest.mark.slow
def test_live_decides_as_replay_and_as_run_and_its_nwb_replays_identically(tmp_path) -> None:
    tag = uuid.uuid4().hex[:8]
    n_trials = 12
    scenario = get_scenario("paper-exp2").with_overrides(n_trials=n_trials)
    stream = StreamConfig(
        neural=f"neural-{tag}", markers=f"markers-{tag}", actions=f"actions-{tag}", speed=200.0, wait_secs=30
    )
    nwb, metrics = tmp_path / "live.nwb", tmp_path / "live.csv"
    live = LiveThread(
        LiveConfig(neural=stream.neural, markers=stream.markers, actions_out=stream.actions, nwb=nwb),
        RunOptions(headless=True, metrics=metrics),
    )
    live.start()
    live.log.wait_for("waiting for the LSL streams")
    published = run_stream(ScenarioSubject(scenario, 0), stream, log=lambda _: None)
    result = live.finish()
    session = result.session
    assert len(session.trials) == n_trials and result.skipped == []
    actions = [t.action for t in session.trials]
    # What the rig heard is what the decoder decided; the states are the ones it published.
    assert published.actions == actions
    np.testing.assert_array_equal(np.stack([t.state for t in session.trials]), np.stack(published.states))
    # The same states replayed (an NPZ of them) decide the same, with the same Q values and TD errors.
    npz = tmp_path / "states.npz"
    labels = np.array(["A", "B"])
    np.savez(npz, states=np.stack(published.states), targets=labels[published.targets])
    replayed = replay_session(load_recording(npz)).trials
    assert [t.action for t in replayed] == actions
    np.testing.assert_array_equal([t.td_error for t in replayed], [t.td_error for t in session.trials])
    # The NWB written live replays identically (decisions, and its recorded outcomes are the live ones).
    recording = load_recording(nwb)
    np.testing.assert_array_equal(recording.states, np.stack([t.state for t in session.trials]))
    from_nwb = replay_session(recording).trials
    assert [t.action for t in from_nwb] == actions
    assert [t.recorded_success for t in from_nwb] == [t.success for t in session.trials]
    # And the in-process closed loop of `rlbmi run` on the same scenario decides the same (co-adaptation over LSL).
    run = run_session(scenario, seed=0)
    assert [t.action for t in run.trials] == actions
    assert [t.success for t in run.trials] == [t.success for t in session.trials]
    with open(metrics, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["trial"]) for r in rows] == list(range(1, n_trials + 1))
    assert [r["action"] for r in rows] == [session.action_names[a] for a in actions]
    print(f"\nlatency over LSL (reported, not asserted): {latency_summary(result.latencies_secs)}")


@pytest.mark.slow
def test_a_recording_streamed_live_decides_as_rlbmi_replay_of_the_file(tmp_path) -> None:
    from app.live.stream import RecordingSubject
    from app.recordings.examples import write_example_nwb

    source = write_example_nwb(tmp_path / "example.nwb", n_trials=16, seed=3)
    recording = load_recording(source)
    tag = uuid.uuid4().hex[:8]
    stream = StreamConfig(
        neural=f"neural-{tag}", markers=f"markers-{tag}", actions=f"actions-{tag}", speed=200.0, wait_secs=30
    )
    live = LiveThread(LiveConfig(neural=stream.neural, markers=stream.markers, actions_out=stream.actions))
    live.start()
    live.log.wait_for("waiting for the LSL streams")
    run_stream(RecordingSubject(recording, window_secs=2.0), stream, log=lambda _: None)
    result = live.finish()
    replayed = replay_session(recording).trials
    assert [t.action for t in result.session.trials] == [t.action for t in replayed]
    assert [t.q.tolist() for t in result.session.trials] == [t.q.tolist() for t in replayed]
    # The file's own outcomes (its online decoder) are the replay's and the live run's.
    assert [t.success for t in result.session.trials] == recording.outcomes.tolist()


@pytest.mark.slow
def test_faults_are_logged_and_skipped_never_a_crash(tmp_path) -> None:
    rig = Rig(uuid.uuid4().hex[:8], n_units=2, bin_secs=0.05)
    window = np.ones((10, 2))  # 10 bins of 0.05 s: a 0.5 s window
    live = LiveThread(rig.config(window_secs=0.5, nwb=tmp_path / "faults.nwb"))
    live.start()
    rig.connect()
    assert rig.trial("A", window) is not None  # 1: decided
    nan = window.copy()
    nan[4, 1] = np.nan
    assert rig.trial("B", nan, wait=False) is None  # NaN in its window
    rig.bins(np.ones((2, 2)))
    go = rig.marker("go A")
    rig.marker("go A", go)  # the same go cue twice
    rig.bins(window)
    rig.bins(np.ones((1, 2)))
    assert rig.action() is not None  # 2: decided once
    rig.marker("go B", go - 1.0)  # older than the last go cue
    rig.marker("hello rig")  # not a marker the loop knows
    rig.bins(np.ones((2, 2)))
    rig.marker("go A")  # no data in its window: the next bin comes after it
    rig.now += 0.6
    rig.bins(np.ones((1, 2)))
    live.log.wait_for("no neural data")
    # The acquisition restarts with 3 channels, then with 2 again.
    rig.reopen_neural(3)
    live.log.wait_for("is back, 3 channels")
    rig.trial("B", np.ones((10, 3)), wait=False)
    live.log.wait_for("now has 3 channels")
    rig.reopen_neural(2)
    live.log.wait_for("is back, 2 channels")
    rig.bins(np.ones((1, 2)))
    live.log.wait_for("3 channels, not 2")
    # The stream disappears in the middle of a window and comes back.
    rig.bins(np.ones((2, 2)))
    rig.marker("go B")
    rig.bins(window[:5])
    time.sleep(0.3)  # let the first half reach the inlet before the outlet goes
    rig.reopen_neural(2)
    live.log.wait_for("is back, 2 channels", count=2)
    rig.bins(window[5:])
    rig.bins(np.ones((1, 2)))
    live.log.wait_for("lost during its window")
    assert rig.trial("B", window) is not None  # 3: decided after all that
    rig.marker("end")
    result = live.finish()
    said = "\n".join(result.messages)
    assert len(result.session.trials) == 3
    reasons = [item.reason for item in result.skipped]
    assert len(reasons) == 5, reasons
    for fragment in ("NaN sample", "out of order", "no neural data", "3 channels, not 2", "lost during its window"):
        assert sum(fragment in reason for reason in reasons) == 1, (fragment, reasons)
        assert fragment in said
    for fragment in ("duplicate go marker", "unknown marker 'hello rig'", "lost: waiting for it to come back"):
        assert fragment in said
    # Nothing it had was lost: every 2-channel bin pushed is kept (the 3-channel ones were dropped).
    assert result.counts.shape[1] == 2
    np.testing.assert_allclose(result.timestamps, rig.pushed, rtol=0.0, atol=1e-3)  # up to the clock offset
    assert len(load_recording(result.nwb).states) == 3


@pytest.mark.slow
def test_reward_from_the_rig_and_its_timeout() -> None:
    rig = Rig(uuid.uuid4().hex[:8], n_units=2)
    live = LiveThread(rig.config(window_secs=0.5, reward_timeout_secs=0.5))
    live.start()
    rig.connect()
    window = np.ones((10, 2))
    first = rig.trial(None, window)
    assert first in ("action A", "action B")
    rig.marker("reward -1", rig.now)  # the rig judged it a failure: the target was the other one
    assert rig.trial(None, window) is not None
    live.log.wait_for("no reward marker within 0.5 s")  # none sent for the second
    rig.marker("reward +1", rig.now)  # too late: nothing awaits it
    live.log.wait_for("no trial awaiting one")
    rig.marker("end")
    result = live.finish()
    (trial,) = result.session.trials
    assert trial.reward == -1.0 and trial.target == 1 - trial.action
    assert "the decoder did not learn" in result.skipped[0].reason


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_closes_the_recording_the_table_and_the_nwb_whole(tmp_path, signum) -> None:
    tag = uuid.uuid4().hex[:8]
    stream = StreamConfig(
        neural=f"neural-{tag}",
        markers=f"markers-{tag}",
        actions=f"actions-{tag}",
        speed=20.0,
        wait_secs=60,
        action_timeout_secs=2.0,
    )
    rrd, metrics, nwb = tmp_path / "live.rrd", tmp_path / "live.csv", tmp_path / "live.nwb"
    command = [
        sys.executable,
        "-m",
        "app",
        "live",
        "--neural",
        stream.neural,
        "--markers",
        stream.markers,
        "--actions-out",
        stream.actions,
        "--headless",
        "--save",
        str(rrd),
        "--metrics",
        str(metrics),
        "--nwb",
        str(nwb),
        "--grid-size",
        "32",
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    process = subprocess.Popen(
        command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    stop = threading.Event()
    rig = threading.Thread(
        target=run_stream,
        args=(ScenarioSubject(get_scenario("paper-exp2"), 1), stream),
        kwargs={"stop": stop, "log": lambda _: None},
        daemon=True,
    )
    rig.start()
    try:

        def enough() -> bool:  # a few trials, of both targets (a replay needs two)
            rows = _rows(metrics) if metrics.exists() else []
            return len(rows) >= 3 and len({row["target"] for row in rows}) == 2

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not enough():
            time.sleep(0.05)
        assert enough(), process.stderr.read() if process.poll() is not None else "too slow"
        process.send_signal(signum)
        _, err = process.communicate(timeout=60)
    finally:
        stop.set()
        if process.poll() is None:
            process.kill()
        rig.join(30)
    assert process.returncode == 128 + signum, err
    rows = _rows(metrics)
    assert rows and all(
        row["attribution"] in ("", "user", "decoder", "undetermined") for row in rows
    )  # the whole final table
    assert rrd_verify(rrd).returncode == 0
    recording = load_recording(nwb)
    assert recording.n_trials == len(rows)
    replayed = replay_session(recording).trials
    assert [replayed[k].action for k in range(len(rows))] == [("A", "B").index(row["action"]) for row in rows]


def _vulkan_available() -> bool:
    return any(any(Path(folder).glob("*.json")) for folder in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d"))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("CI") and not _vulkan_available(),
    reason="the real viewer needs a Vulkan driver (mesa-vulkan-drivers, installed by .ci/run)",
)
def test_the_real_viewer_shows_a_live_session_as_it_runs(tmp_path, monkeypatch) -> None:
    from rerun.experimental import ViewerClient

    from app.viz.recorder import rerun_binary

    monkeypatch.setenv("PATH", os.pathsep.join([str(Path(rerun_binary()).parent), os.environ.get("PATH", "")]))
    port = _free_port()
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True)
    metrics = tmp_path / "live.csv"
    options = RunOptions(connect=f"rerun+http://127.0.0.1:{port}/proxy", metrics=metrics, grid_size=64)
    try:
        with scenario_session(options, speed=10.0) as (live, rig):
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and (not metrics.exists() or len(_rows(metrics)) < 20):
                time.sleep(0.2)
            assert len(_rows(metrics)) >= 20
            time.sleep(3.0)  # the viewer draws what has come so far; the session goes on
            (ROOT / "artifacts").mkdir(exist_ok=True)
            shot = ROOT / "artifacts" / "viewer-live-session.png"
            viewer.save_screenshot(str(shot))
            state = viewer.get_state()
            reports = [(v, r.summary) for v in state.views for r in v.reports]
            assert live.is_alive() and rig.is_alive(), "the session should still be running at the screenshot"
        result = live.result  # finished as the block ended
        assert result is not None
    finally:
        viewer.quit()
    assert reports == []
    assert len(state.views) >= 6
    assert len(result.session.trials) >= 20
    import matplotlib.image

    image = matplotlib.image.imread(shot)
    assert image.shape[0] > 500 and float(np.std(image[..., :3])) > 0.05


@pytest.mark.slow
def test_the_two_commands_side_by_side_with_the_rigs_reward_markers(tmp_path) -> None:
    """The README's pair: `rlbmi stream` (go markers without targets, the rig's reward markers) and `rlbmi live`."""
    tag = uuid.uuid4().hex[:8]
    names = ["--neural", f"neural-{tag}", "--markers", f"markers-{tag}"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    metrics = tmp_path / "live.csv"
    live_args = ["live", *names, "--actions-out", f"actions-{tag}", "--headless", "--metrics", str(metrics)]
    live = subprocess.Popen(
        [sys.executable, "-m", "app", *live_args],
        env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    stream_args = ["stream", "--scenario", "paper-exp1", *names, "--actions", f"actions-{tag}", "--speed", "200"]
    stream = subprocess.run(
        [sys.executable, "-m", "app", *stream_args, "--reward-markers", "--wait-secs", "60"],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    out, err = live.communicate(timeout=60)
    assert stream.returncode == 0 and "streamed 20 trials" in stream.stderr, stream.stderr
    assert live.returncode == 0, err
    assert "20 trials decided, 0 skipped" in out
    rows = _rows(metrics)
    # Rewarded by the rig alone, the decoder learns as it does in `rlbmi run` (the same subject co-adapting).
    run = run_session(get_scenario("paper-exp1"), seed=0)
    # The live table names each action by the rig's label (A / B), the simulated run by its direction.
    assert [row["action"] for row in rows] == [run.target_labels[t.action] for t in run.trials]
    assert [row["target"] for row in rows] == [run.target_labels[t.target] for t in run.trials]


def test_a_live_session_that_finds_no_stream_fails_in_one_line_and_is_not_served(capsys) -> None:
    from app.cli.main import main

    name = f"absent-{uuid.uuid4().hex[:8]}"
    code = main(["live", "--neural", name, "--markers", f"{name}-markers", "--headless", "--connect-secs", "1"])
    err = capsys.readouterr().err
    assert code == 1
    assert err.strip().splitlines()[-1] == "rlbmi live: error: no neural and no markers stream after 1 s", err
