"""Live input bounded (issue 24, deliverable 7): glitched counts, far-future stamps, undecodable, unknown and
flooding markers are each a message (and, where they touch a trial, a skipped trial), never the end of a session,
never unbounded memory or stderr. Real LSL on this machine only (``live_rig``)."""

from __future__ import annotations

import threading
import time
import uuid

import numpy as np
import pytest
from live_rig import LiveThread, Rig, pylsl  # first: it names LSLAPICFG before pylsl loads

from app.experiment.replay import replay_session
from app.experiment.scenarios import get_scenario
from app.live.assembler import FAR_SECS, ReadyTrial, SkippedTrial, TrialAssembler, parse_marker
from app.live.lsl import marker_outlet, resolve
from app.live.nwb import MAX_SPIKE_TIMES, spike_times_of_bins, write_live_nwb
from app.live.stream import ScenarioSubject, StreamConfig, run_stream
from app.recordings import load_recording


def _session(window: float, rows: list[tuple[float, list[float]]], gos: list[float], arrived: float = 0.0):
    a = TrialAssembler(window_secs=window, target_labels=("A", "B"), n_units=2)
    for g in gos:
        a.add_marker(g, parse_marker("go A"), arrived_at=arrived)
    for t, counts in rows:
        a.add_bins(np.array([t]), np.array([counts]), arrived_at=arrived)
    return a, a.pop()


def _bins(start: float, stop: float, step: float = 0.1) -> list[float]:
    return [round(t, 10) for t in np.arange(start, stop, step)]


# ------------------------------------------------------------------ findings 4 and 20: counts no neuron can fire
@pytest.mark.parametrize("glitch", [1e11, 1e6])
def test_finding_4_and_20_a_glitched_bin_is_dropped_and_its_trial_skipped(tmp_path, glitch) -> None:
    rows = [(t, [1.0, 2.0]) for t in _bins(0.1, 9.0)]
    rows[25] = (rows[25][0], [glitch, 1.0])  # at 2.6 s: inside the second trial's window (2, 4]
    a, out = _session(2.0, rows, [0.0, 2.0, 4.0, 6.0])
    assert [type(t) for t in out] == [ReadyTrial, SkippedTrial, ReadyTrial, ReadyTrial]
    assert "above 10000 Hz" in out[1].reason and "glitch" in out[1].reason
    assert any("no neuron can fire" in m for m in a.messages)
    assert a.counts.max() < 10  # never kept
    ready = [t for t in out if isinstance(t, ReadyTrial)]
    npz = tmp_path / "states.npz"
    np.savez(npz, states=np.stack([t.state for t in ready]), targets=np.array(["A", "B", "A"]))
    records = replay_session(load_recording(npz)).trials
    nwb = write_live_nwb(
        tmp_path / "g.nwb",
        timestamps=a.timestamps,
        counts=a.counts,
        go_secs=[t.go_secs for t in ready],
        trials=records,
        target_labels=("A", "B"),
        window_secs=2.0,
        skipped=[t for t in out if isinstance(t, SkippedTrial)],
    )
    # The replay accepts the session's NWB (nothing above its rate limit) and decides as the live trials did.
    assert [t.action for t in replay_session(load_recording(nwb)).trials] == [t.action for t in records]


def test_finding_4_spike_times_of_bins_refuses_absurd_counts_without_asking_for_the_memory() -> None:
    ts = np.array([1.0, 2.0])
    with pytest.raises(ValueError, match="not spike counts"):
        spike_times_of_bins(ts, np.array([[1e11, 0.0], [1.0, 1.0]]), np.array([0.5, 1.5]))
    assert MAX_SPIKE_TIMES <= 10**8
    spikes = spike_times_of_bins(ts, np.array([[3.0, np.inf], [1.0, np.nan]]), np.array([0.5, 1.5]))
    assert [s.size for s in spikes] == [4, 0]


def test_finding_20_a_rate_above_the_limit_over_a_window_skips_the_trial() -> None:
    # Each bin passes (under 10,000 Hz over the window) but together they are above what a neuron fires.
    rows = [(t, [1.0, 1.0]) for t in _bins(0.1, 4.0)]
    for k in range(10, 20):  # 1.1 .. 2.0 s: inside (1, 2]
        rows[k] = (rows[k][0], [9_000.0, 1.0])
    _, out = _session(1.0, rows, [1.0, 2.5])
    assert isinstance(out[0], SkippedTrial) and "fires 90000 Hz" in out[0].reason
    assert isinstance(out[1], ReadyTrial)


# ------------------------------------------------------------------ finding 12: a stamp far in the future
def test_finding_12_a_sample_far_in_the_future_is_rejected() -> None:
    a = TrialAssembler(window_secs=0.4, target_labels=("A", "B"), n_units=2)
    t, out = 100.0, []
    for trial in range(6):
        go = t + 0.025
        a.add_marker(go, parse_marker("go A"), arrived_at=t)
        for k in range(5):
            t = round(t + 0.1, 10)
            a.add_bins(np.array([t]), np.array([[1.0, 2.0]]), arrived_at=t)
            if trial == 0 and k == 0:  # one sample stamped go + 10^6 s
                a.add_bins(np.array([go + 1e6]), np.array([[1.0, 1.0]]), arrived_at=t)
        out += a.pop()
        t = round(t + 0.5, 10)
        a.add_bins(np.array([t]), np.array([[0.0, 0.0]]), arrived_at=t)
    assert len(out) == 6 and all(isinstance(item, ReadyTrial) for item in out), out
    assert all(item.n_bins == 4 for item in out)  # the first trial's window whole, not 1 of its 4 bins
    assert any("far ahead of the stream's clock" in m for m in a.messages)
    assert a.last_secs < 200.0
    # A go marker stamped far ahead is rejected too (not a pending trial that makes every later go "out of order").
    a.add_marker(t + 2 * FAR_SECS, parse_marker("go B"), arrived_at=t)
    a.add_marker(t + 0.05, parse_marker("go A"), arrived_at=t)
    a.add_bins(t + np.array([0.1, 0.2, 0.3, 0.5]), np.ones((4, 2)), arrived_at=t + 0.5)
    rejected, ready = a.pop()
    assert isinstance(rejected, SkippedTrial) and "far ahead" in rejected.reason
    assert isinstance(ready, ReadyTrial)


def test_finding_12_a_simulated_rig_faster_than_real_time_is_not_far_from_its_clock() -> None:
    a = TrialAssembler(window_secs=1.0, target_labels=("A", "B"), n_units=2)
    for k in range(1, 2001):  # 200x real time: the stamps run far ahead of the wall clock, bin by bin
        a.add_bins(np.array([k * 5.0]), np.array([[1.0, 1.0]]), arrived_at=k * 0.025)
    assert a.n_bins == 2000 and not a.messages


# ------------------------------------------------------------------ finding 23: an infinite sample
def test_finding_23_an_infinite_sample_is_called_infinite_not_nan() -> None:
    rows = [(t, [1.0, 1.0]) for t in _bins(0.1, 3.0)]
    rows[5] = (rows[5][0], [1.0, np.inf])
    _, out = _session(1.0, rows, [0.0])
    assert "infinite sample for unit 1" in out[0].reason and "NaN" not in out[0].reason


# ------------------------------------------------------------------ over real LSL
@pytest.mark.slow
def test_finding_14_and_24_undecodable_and_unknown_markers_are_counted_never_kept_or_printed_whole() -> None:
    rig = Rig(uuid.uuid4().hex[:8], n_units=2, bin_secs=0.05)
    live = LiveThread(rig.config(window_secs=0.5))
    live.start()
    rig.connect()
    window = np.ones((10, 2))
    assert rig.trial("A", window) is not None
    rig.markers.push_sample([b"go \xff\xfe A"], rig.now)  # not UTF-8 (pylsl sends bytes as they are)
    big = "x" * 100_000
    for k in range(300):
        rig.markers.push_sample([f"note {k} {big}"], rig.now)
    assert rig.trial("B", window) is not None  # the session goes on
    rig.marker("end")
    result = live.finish()
    assert len(result.session.trials) == 2
    said = result.messages
    assert sum("not valid UTF-8" in m for m in said) == 1
    assert sum(m.startswith("unknown marker") for m in said) == 5
    assert "300 unknown markers ignored in all (5 shown)" in said
    assert max(len(m) for m in said) < 400 and sum(map(len, said)) < 20_000


@pytest.mark.slow
def test_finding_19_a_marker_flood_that_overflows_the_inlet_says_so(monkeypatch) -> None:
    import app.live.lsl

    monkeypatch.setattr(app.live.lsl, "BUFFER_SECS", 2)  # 200 markers: a flood overflows it at once
    rig = Rig(uuid.uuid4().hex[:8], n_units=2, bin_secs=0.05)
    live = LiveThread(rig.config(window_secs=0.5))
    live.start()
    rig.connect()
    window = np.ones((10, 2))
    assert rig.trial("A", window) is not None
    for _ in range(20_000):
        rig.markers.push_sample(["noise"], rig.now)
    rig.bins(np.ones((2, 2)))
    rig.marker("go B")
    rig.bins(window)
    rig.bins(np.ones((1, 2)))
    time.sleep(1.0)
    rig.marker("end")
    rig.bins(np.ones((1, 2)))
    result = live.finish()
    said = "\n".join(result.messages)
    assert "the inlet's buffer is full" in said
    assert "marker flood: the marker inlet's buffer was full" in said and "go cues may have been lost" in said
    assert "the marker inlet overflowed" in result.messages[-1]  # the latency summary says so


@pytest.mark.slow
def test_finding_23_a_stream_stopped_while_waiting_for_an_action_says_stopped() -> None:
    tag = uuid.uuid4().hex[:8]
    config = StreamConfig(neural=f"n-{tag}", markers=f"m-{tag}", actions=f"a-{tag}", speed=50.0, wait_secs=30)
    actions = marker_outlet(config.actions, source_id=f"a-{tag}")  # a decoder that never answers
    lines: list[str] = []
    stop = threading.Event()
    rig = threading.Thread(
        target=run_stream,
        args=(ScenarioSubject(get_scenario("paper-exp2"), 0), config),
        kwargs={"stop": stop, "log": lines.append},
        daemon=True,
    )
    rig.start()
    inlets = []
    for name in (config.neural, config.markers):
        info = None
        while info is None:
            info = resolve(name, timeout_secs=0.5)
        inlet = pylsl.StreamInlet(info)
        inlet.open_stream(timeout=10)
        inlets.append(inlet)
    deadline = time.monotonic() + 30
    while not any(line.startswith("streaming") for line in lines) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    stop.set()
    rig.join(30)
    assert any("stopped before its action came" in line for line in lines), lines
    assert not any("no action within" in line for line in lines), lines
    del actions, inlets
