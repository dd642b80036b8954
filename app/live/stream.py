"""A simulated rig on Lab Streaming Layer: a subject's binned spike counts and go markers, rewarded from the actions.

``rlbmi stream`` publishes what an acquisition system and a task computer would: a neural stream (float32, one
channel per unit, each sample the counts of the bin ending at its timestamp) and a marker stream (``go <target>``
at each go cue, ``end`` after the last trial). It listens to the decoder's actions outlet (``action <target>``)
and rewards the subject from the decoded action, so the simulated subject co-adapts to a live decoder exactly as
it does to the in-process one of ``rlbmi run``; with ``reward_markers`` the go markers name no target and the
outcome goes out as ``reward +1|-1`` instead (the rig decides it).

Each trial of a scenario (``app.experiment.scenarios``, two-target task): the environment's subject produces its
state (rates over the 2 s window, from Poisson counts); that state's counts, ``round(rate * window)`` per unit, are
spread over the window's bins with a multinomial draw (a Poisson process given its total puts each spike in a bin
uniformly), so the bins' sum over the window is exactly the state times the window. Before the go cue and after
the window the bins carry Poisson counts at the subject's untuned baseline. The go cue sits a quarter bin after a
bin boundary, so the window (go, go + window] holds exactly the window's bins whatever the two inlets' clock
offsets are, and the bin that closes it is the first bin after it.

``speed`` > 1 runs the clock faster than real time: timestamps keep the session's seconds, they are only pushed
sooner. A recording (``--recording``) is published the same way from its states and targets, without
co-adaptation. Every draw comes from generators seeded by ``seed``.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pylsl

from app.experiment.loop import make_env, target_order
from app.experiment.scenarios import Scenario
from app.experiment.seeds import derived_seed
from app.live.assembler import MarkerKind, parse_marker
from app.live.lsl import ACTIONS_STREAM, local_clock, marker_outlet, neural_outlet, resolve
from app.recordings import DEFAULT_WINDOW_SECS, ReadOptions, RecordedSession, load_recording

__all__ = ["RecordingSubject", "ScenarioSubject", "StreamConfig", "StreamResult", "run_stream"]

NEURAL_STREAM = "rlbmi-neural"
"""Default name of the simulated neural stream."""
MARKER_STREAM = "rlbmi-markers"
"""Default name of the simulated marker stream."""
_SHORTEST_SLEEP_SECS = 5e-4
_STREAM_BINS = 7  # the generator of the bins' draws (a stream of the session seed, beside the loop's)


@dataclass(frozen=True)
class StreamConfig:
    """How ``rlbmi stream`` publishes."""

    neural: str = NEURAL_STREAM
    """Name of the neural outlet."""
    markers: str = MARKER_STREAM
    """Name of the marker outlet."""
    actions: str = ACTIONS_STREAM
    """Name of the decoder's actions stream to listen to."""
    speed: float = 1.0
    """Clock speed: 1 = real time, 10 = ten times faster."""
    bin_secs: float = 0.05
    """Bin width, s; the window must be a whole number of bins."""
    hold_secs: float = 1.0
    """Baseline bins before each go cue, s."""
    iti_secs: float = 1.0
    """Baseline bins after each window, s (the first of them closes the window)."""
    action_timeout_secs: float = 10.0
    """Wall-clock wait for the decoder's action after a window, s (then the trial goes unrewarded)."""
    wait_secs: float = 60.0
    """Wall-clock wait for the decoder to connect before the first trial, s."""
    reward_markers: bool = False
    """Go markers without a target, and the outcome as ``reward +1|-1`` markers."""
    trials: int | None = None
    """Trials to publish (None: the scenario's or the recording's)."""
    seed: int = 0
    """Seed of the subject and of the bins' draws."""

    def __post_init__(self) -> None:
        for name in ("speed", "bin_secs", "action_timeout_secs", "wait_secs"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("hold_secs", "iti_secs"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= self.bin_secs):
                raise ValueError(f"{name} must be at least one bin ({self.bin_secs:g} s), got {value!r}")
        if self.trials is not None and self.trials <= 0:
            raise ValueError(f"trials must be > 0, got {self.trials}")


class ScenarioSubject:
    """The subject of a two-target scenario, through its environment (co-adaptation included)."""

    def __init__(self, scenario: Scenario, seed: int) -> None:
        if scenario.task != "two-target":
            raise ValueError(f"rlbmi stream publishes two-target scenarios (one window per trial), not {scenario.task}")
        self.scenario = scenario
        self.env = make_env(scenario, target_order(scenario, seed))
        self.seed = seed
        self.n_trials = scenario.n_trials
        self.target_labels = tuple(self.env.target_labels)
        self.window_secs = float(self.env.protocol_config.window_secs)
        self.n_units = int(self.env.observation_space.shape[0])
        state, info = self.env.reset(seed=seed)  # the session's first trial (and its subject) now
        self._next: tuple[np.ndarray, int] | None = (state, int(info["target_index"]))

    def next_trial(self) -> tuple[np.ndarray, int]:
        """(state in Hz, target index) of the next trial."""
        if self._next is not None:
            first, self._next = self._next, None
            return first
        state, info = self.env.reset()
        return state, int(info["target_index"])

    def baseline_hz(self) -> np.ndarray:
        assert self.env.subject is not None
        return np.asarray(self.env.subject.expected_rates_hz(None), dtype=np.float64)

    def feedback(self, action: int | None) -> bool | None:
        """The decoded action's outcome (the subject learns from it); None without an action."""
        if action is None:
            return None
        _, reward, *_ = self.env.step(action)
        return reward > 0

    def close(self) -> None:
        self.env.close()


class RecordingSubject:
    """A recorded session, trial after trial (no co-adaptation: the recording is what it is)."""

    def __init__(self, recording: RecordedSession, *, window_secs: float) -> None:
        self.recording = recording
        self.n_trials = recording.n_trials
        self.target_labels = recording.target_labels
        self.window_secs = window_secs
        self.n_units = recording.n_units
        self._k = 0
        self._target = 0

    def next_trial(self) -> tuple[np.ndarray, int]:
        k = self._k
        self._k += 1
        self._target = int(self.recording.targets[k])
        return np.asarray(self.recording.states[k], dtype=np.float64), self._target

    def baseline_hz(self) -> np.ndarray:
        return np.asarray(self.recording.states, dtype=np.float64).mean(axis=0) / 2.0

    def feedback(self, action: int | None) -> bool | None:
        return None if action is None else action == self._target

    def close(self) -> None:
        pass


@dataclass
class StreamResult:
    """What a stream session published and heard."""

    states: list[np.ndarray]
    """Per trial: the state published (counts over the window / window), Hz."""
    targets: list[int]
    """Per trial: the target index."""
    actions: list[int | None]
    """Per trial: the decoded action heard (None: none within the timeout)."""
    go_secs: list[float]
    """Per trial: the go marker's timestamp, s (this process's LSL clock)."""


def open_subject(
    *, scenario: Scenario | None, recording: Path | None, seed: int, options: ReadOptions
) -> ScenarioSubject | RecordingSubject:
    """The subject to publish: the scenario's, or the recording read with ``options``, published over its own
    window (an NWB file's), else ``options.nwb.window_secs``, else ``DEFAULT_WINDOW_SECS``."""
    if scenario is not None:
        return ScenarioSubject(scenario, seed)
    assert recording is not None
    session = load_recording(recording, options)
    window_secs = session.window_secs or options.nwb.window_secs or DEFAULT_WINDOW_SECS
    return RecordingSubject(session, window_secs=window_secs)


def run_stream(
    subject: ScenarioSubject | RecordingSubject,
    config: StreamConfig,
    *,
    stop: threading.Event | None = None,
    log: Callable[[str], None] | None = None,
) -> StreamResult:
    """Publish ``subject``'s trials (module docstring) until done or ``stop``; then the ``end`` marker."""
    say = log or (lambda text: print(text, file=sys.stderr, flush=True))
    window_bins = subject.window_secs / config.bin_secs
    if abs(window_bins - round(window_bins)) > 1e-9:
        raise ValueError(f"the window ({subject.window_secs:g} s) is not a whole number of {config.bin_secs:g} s bins")
    n_window = round(window_bins)
    rng = np.random.default_rng(derived_seed(config.seed, _STREAM_BINS))
    labels = subject.target_labels
    lookup = {label: k for k, label in enumerate(labels)}
    n_trials = config.trials or subject.n_trials
    if isinstance(subject, RecordingSubject):
        n_trials = min(n_trials, subject.n_trials)
    neural = neural_outlet(config.neural, subject.n_units, source_id=f"rlbmi-stream-{config.neural}")
    markers = marker_outlet(config.markers, source_id=f"rlbmi-stream-{config.markers}")
    result = StreamResult([], [], [], [])
    try:
        actions = _connect(config, neural, markers, say, stop)
        if actions is None:
            return result
        origin = local_clock()
        clock = _Clock(origin, config.speed, config.bin_secs)
        baseline_per_bin = subject.baseline_hz() * config.bin_secs
        say(
            f"streaming {n_trials} trials of {subject.n_units} units on {config.neural!r} and {config.markers!r} "
            f"at {config.speed:g}x; actions from {config.actions!r}"
        )
        rounded = False
        for number in range(1, n_trials + 1):
            if stop is not None and stop.is_set():
                say("stopped")
                break
            state, target = subject.next_trial()
            counts_total = np.rint(state * subject.window_secs)
            rounded |= not np.allclose(counts_total, state * subject.window_secs, rtol=0.0, atol=1e-9)
            clock.bins(neural, rng.poisson(baseline_per_bin, size=(_bins(config.hold_secs, config), subject.n_units)))
            go = clock.now + config.bin_secs / 4.0
            _drain(actions)  # a late action of an earlier trial must not count for this one
            clock.wait_until(go)
            text = "go" if config.reward_markers else f"go {labels[target]}"
            markers.push_sample([text], go)
            per_bin = np.stack(
                [rng.multinomial(int(c), np.full(n_window, 1.0 / n_window)) for c in counts_total], axis=1
            )
            clock.bins(neural, per_bin)
            iti = rng.poisson(baseline_per_bin, size=(_bins(config.iti_secs, config), subject.n_units))
            clock.bins(neural, iti[:1])  # the bin that closes the window
            action = _await_action(actions, lookup, config.action_timeout_secs, stop)
            if action is None:
                say(_no_action(number, config, stop))
            success = subject.feedback(action)
            if config.reward_markers and success is not None:
                # On the session's clock (ahead of the wall's when faster than real time): after the window, as a rig's.
                markers.push_sample([f"reward {'+1' if success else '-1'}"], clock.now)
            result.states.append(counts_total / subject.window_secs)
            result.targets.append(target)
            result.actions.append(action)
            result.go_secs.append(go)
            clock.catch_up()
            clock.bins(neural, iti[1:])
        if rounded:
            say("the recording's rates times the window are not whole counts: the published counts are rounded")
        markers.push_sample(["end"], clock.now)
        time.sleep(0.5)  # let the end marker reach the inlets before the outlets go
        wins = sum(a == t for a, t in zip(result.actions, result.targets, strict=True))
        say(f"streamed {len(result.targets)} trials; the decoder reached the target on {wins}")
        return result
    finally:
        subject.close()
        del neural, markers


def _drain(actions: pylsl.StreamInlet) -> None:
    """Drop the actions already received (late ones of earlier trials)."""
    while actions.pull_sample(timeout=0.0)[0] is not None:
        pass


def _no_action(number: int, config: StreamConfig, stop: threading.Event | None) -> str:
    """Why trial ``number`` got no action: stopped by a signal while waiting, or no decoder answered in time."""
    if stop is not None and stop.is_set():
        return f"trial {number}: stopped before its action came"
    return f"trial {number}: no action within {config.action_timeout_secs:g} s"


def _bins(secs: float, config: StreamConfig) -> int:
    return max(1, round(secs / config.bin_secs))


class _Clock:
    """The session's clock: ``now`` in session seconds (LSL clock at ``speed`` 1), pushes paced to the wall."""

    def __init__(self, origin: float, speed: float, bin_secs: float) -> None:
        self.origin = origin
        self.speed = speed
        self.now = origin
        self.bin_secs = bin_secs

    def wall_due(self, stamp: float) -> float:
        return self.origin + (stamp - self.origin) / self.speed

    def wait_until(self, stamp: float) -> None:
        delay = self.wall_due(stamp) - local_clock()
        if delay > _SHORTEST_SLEEP_SECS:  # shorter waits cost more than they keep (fast runs push in bursts)
            time.sleep(delay)

    def bins(self, outlet: pylsl.StreamOutlet, counts: np.ndarray) -> None:
        for row in counts:
            stamp = self.now + self.bin_secs
            self.wait_until(stamp)
            outlet.push_sample(row.astype(np.float32), stamp)
            self.now = stamp

    def catch_up(self) -> None:
        """After waiting on the wall clock: the session clock jumps to where the wall says it is."""
        self.now = max(self.now, self.origin + (local_clock() - self.origin) * self.speed)


def _connect(
    config: StreamConfig,
    neural: pylsl.StreamOutlet,
    markers: pylsl.StreamOutlet,
    say: Callable[[str], None],
    stop: threading.Event | None,
) -> pylsl.StreamInlet | None:
    """Wait for the decoder: its actions stream found, and both outlets consumed. None when it never came."""
    say(
        f"waiting for a decoder (the actions stream {config.actions!r}; rlbmi live --neural {config.neural} "
        f"--markers {config.markers})"
    )
    deadline = local_clock() + config.wait_secs
    info = None
    while info is None and local_clock() < deadline and not (stop is not None and stop.is_set()):
        info = resolve(config.actions, timeout_secs=0.5)
    if info is None:
        say(f"no decoder within {config.wait_secs:g} s: nothing streamed")
        return None
    actions = pylsl.StreamInlet(info, max_buflen=60)
    actions.open_stream(timeout=max(1.0, deadline - local_clock()))
    for outlet in (neural, markers):
        if not outlet.wait_for_consumers(max(0.1, deadline - local_clock())):
            say(f"the decoder did not open the streams within {config.wait_secs:g} s: nothing streamed")
            return None
    time.sleep(0.2)  # the inlets' clock offsets are measured as they open
    return actions


def _await_action(
    actions: pylsl.StreamInlet, lookup: dict[str, int], timeout_secs: float, stop: threading.Event | None
) -> int | None:
    deadline = local_clock() + timeout_secs
    while local_clock() < deadline and not (stop is not None and stop.is_set()):
        sample, _ = actions.pull_sample(timeout=min(0.1, max(0.0, deadline - local_clock())))
        if sample is None:
            continue
        marker = parse_marker(str(sample[0]))
        if marker.kind == MarkerKind.ACTION and marker.label in lookup:
            return lookup[marker.label]
    return None
