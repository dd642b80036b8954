"""The live closed loop: states from an LSL stream, decisions on an LSL outlet, the paper's analysis beside it.

One thread of this process decodes: it takes what the inlet readers (``app.live.lsl``) queue, lets the
``TrialAssembler`` turn bins and go markers into states, and for each complete trial decides (eq. (3)), pushes
``action <target>`` on the actions outlet, and learns from the reward as soon as it is known: at once when the go
marker named the target (reward +1 when the action reaches it, as ``rlbmi replay`` rewards), else from the rig's
``reward +1|-1`` marker. Deciding and learning are ``app.experiment.replay.decide`` / ``learn_trial``: the very
code of a replay, so a replay of the same states decides the same.

Everything else happens in a forked observer process, fed one message per trial: the attribution, the analysis
frames (from a copy of the decoder's state), the Rerun recording (through ``RecorderProcess``) and the metrics
table. Logging and file writing never hold up a decision. The NWB file (``app.live.nwb``) is written when the
session ends, whichever way it ends (the end marker, ``--trials``, Ctrl-C, SIGTERM).
"""

from __future__ import annotations

import dataclasses
import math
import queue
import sys
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.experiment.loop import make_decoder
from app.experiment.records import Session
from app.experiment.replay import decide, learn_trial
from app.experiment.scenarios import PAPER_DECODER, REPLAY_TASK, Scenario, merge_decoder_settings
from app.live.assembler import Marker, MarkerKind, ReadyTrial, SkippedTrial, TrialAssembler, parse_marker
from app.live.lsl import ACTIONS_STREAM, InletReader, StreamEvent, local_clock, marker_outlet
from app.live.nwb import write_live_nwb
from app.live.observer import ObserverProcess
from app.runs.describe import decoder_description
from app.runs.options import RunOptions
from app.runs.plan import OutputPlan, plan_outputs
from app.runs.signals import StopOnSignal
from app.viz.blueprint import build_blueprint
from app.viz.recorder import Stream
from decoder import Decoder

__all__ = ["LiveConfig", "LiveSession", "latency_summary", "run_live", "sorted_labels"]


def sorted_labels(labels: tuple[str, ...]) -> tuple[str, ...]:
    """The action order of the targets: as ``rlbmi replay`` orders a file's labels (numbers numerically). Each
    action is named by its label, in the table, the recording and on the actions outlet alike."""
    if all(label.lstrip("+-").isdigit() for label in labels):
        return tuple(sorted(labels, key=int))
    return tuple(sorted(labels))


@dataclass(frozen=True)
class LiveConfig:
    """What ``rlbmi live`` listens to, decides with and writes."""

    neural: str
    """Name of the LSL stream of binned spike counts (one channel per unit)."""
    markers: str
    """Name of the LSL marker stream (``go [<target>]``, ``reward +1|-1``, ``end``)."""
    actions_out: str = ACTIONS_STREAM
    """Name of the marker outlet the decoded actions are pushed on (``action <target>``)."""
    window_secs: float = 2.0
    """The state's window after the go cue, s (the paper: 2 s)."""
    target_labels: tuple[str, ...] = ("A", "B")
    """The targets, in action order (``sorted_labels``)."""
    reward_timeout_secs: float = 5.0
    """How long to wait for the rig's reward marker after an action (when the go marker named no target), s."""
    trials: int | None = None
    """Stop after this many decided trials (None: at the ``end`` marker or a signal)."""
    seed: int = 0
    """Seed of the decoder (as ``rlbmi replay --seed``)."""
    decoder: Mapping[str, Any] = field(default_factory=dict)
    """Decoder settings overriding the paper's."""
    nwb: Path | None = None
    """Write the session here as NWB when it ends."""
    connect_secs: float | None = None
    """Give up when a stream is not found within this time (None: wait for it)."""

    def __post_init__(self) -> None:
        for name in ("window_secs", "reward_timeout_secs"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if len(set(self.target_labels)) != len(self.target_labels) or len(self.target_labels) < 2:
            raise ValueError(f"target_labels must be 2 or more distinct labels, got {self.target_labels!r}")
        if any(not label or any(c.isspace() for c in label) for label in self.target_labels):
            raise ValueError(f"target labels must be single words, got {self.target_labels!r}")
        if self.trials is not None and self.trials <= 0:
            raise ValueError(f"trials must be > 0, got {self.trials}")


@dataclass
class LiveSession:
    """A finished live session."""

    session: Session
    """The decided trials (``ReplayedTrial`` records) and the decoder."""
    skipped: list[SkippedTrial]
    """The go cues that gave no trial, with their reasons."""
    go_secs: list[float]
    """Go cue of each decided trial, s (LSL clock)."""
    latencies_secs: list[float]
    """Per decided trial: from the arrival of the piece that completed its window to the action pushed, s."""
    timestamps: np.ndarray
    """(bins,) timestamps of every accepted bin, s."""
    counts: np.ndarray
    """(bins, units) their counts."""
    messages: list[str]
    """Everything said during the session, in order."""
    nwb: Path | None = None
    """The NWB file written, if any."""
    stream: Stream | None = None
    """Where the recording went (a ``--serve`` web server to keep alive, then close)."""
    plan: OutputPlan | None = None
    """The session's output plan (``serve_until_stopped`` keeps a ``--serve`` web viewer up, then ends it)."""
    failure: str | None = None
    """Why the session ended before the rig did (no stream found in time, a reader failed), or None."""


def latency_summary(latencies_secs: list[float]) -> str:
    """ "p50 x ms, p99 y ms, max z ms over n trials" (or a note that there were none)."""
    if not latencies_secs:
        return "no trials decided"
    ms = np.asarray(latencies_secs) * 1e3
    p50, p99 = np.percentile(ms, [50, 99])
    return f"p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {ms.max():.3f} ms over {ms.size} trials"


def live_scenario(config: LiveConfig, labels: tuple[str, ...]) -> Scenario:
    """The ``Scenario`` a live session's ``Session`` carries (settings as a replay's: the paper's, overridden)."""
    return Scenario(
        name=f"live-{config.neural}",
        summary=f"live session: {config.neural} + {config.markers} over LSL, targets {', '.join(labels)}",
        purpose=(
            f"A live session over Lab Streaming Layer: states from {config.neural!r} over {config.window_secs:g} s "
            f"after each go cue of {config.markers!r}, actions pushed on {config.actions_out!r}."
        ),
        task=REPLAY_TASK,
        n_trials=config.trials or 1,
        n_targets=len(labels),
        decoder=merge_decoder_settings(PAPER_DECODER, config.decoder),
    )


def describe_live(config: LiveConfig, scenario: Scenario) -> str:
    """The markdown description of a live session's recording."""
    return f"""# Live session over Lab Streaming Layer

Neural stream `{config.neural}` (binned spike counts), markers `{config.markers}`, actions out on
`{config.actions_out}`. The state of a trial is each unit's count over the {config.window_secs:g} s after its go
cue, in Hz; the decoder decides as soon as that window has closed and learns from the reward (the go marker's
target, else the rig's reward marker).

- **Decoder**: {decoder_description(scenario.decoder)}.
- No ground-truth lapse for real data; no arm is simulated.

The Q, policy and series views read as for a simulated run (see `rlbmi run`); they grow trial by trial.
"""


# ---------------------------------------------------------------- the loop
@dataclass
class _Awaiting:
    """A decided trial waiting for the rig's reward marker."""

    ready: ReadyTrial
    q: np.ndarray
    action: int
    deadline: float


def plan_recording(config: LiveConfig, options: RunOptions, labels: tuple[str, ...]) -> OutputPlan:
    """The session's output plan, as every command's (``app.runs.plan``); the recording is written in place as the
    session goes, so that whatever ends it, what it recorded stays."""
    return plan_outputs(
        name=f"live-{config.neural}",
        seed=config.seed,
        options=dataclasses.replace(options, frame_every=options.frame_every or 1),
        n_trials=config.trials or 1,
        n_actions=len(labels),
        blueprint=lambda: build_blueprint(labels, arm=False),
        atomic=False,
    )


def run_live(
    config: LiveConfig,
    options: RunOptions,
    *,
    stop: threading.Event | None = None,
    log: Callable[[str], None] | None = None,
) -> LiveSession:
    """Run a live session until the ``end`` marker, ``config.trials`` decided trials, a signal or ``stop``.

    ``log`` gets every message (default: stderr). Never raises on bad data from the rig: each fault is a message
    and, where it touches a trial, a skipped trial.
    """
    messages: list[str] = []

    def say(text: str) -> None:
        messages.append(text)
        (log or _stderr)(text)

    labels = sorted_labels(config.target_labels)
    scenario = live_scenario(config, labels)
    plan = plan_recording(config, options, labels)
    for notice in plan.notices:
        say(notice)
    if plan.stream is not None:
        plan.stream.announce()  # before waiting for the rig's streams: the viewer can be opened at once
    observer = None
    if plan.recording or options.metrics is not None:
        # Forked before this session's threads (the inlet readers, liblsl's) start: the child inherits none.
        observer = ObserverProcess(
            plan=plan,
            options=options,
            scenario=scenario,
            seed=config.seed,
            action_names=labels,  # an action is named by the label of the target it reaches
            target_labels=labels,
            description=describe_live(config, scenario),
        )
    decoder = make_decoder(scenario, config.seed, len(labels))
    session = Session(scenario, config.seed, labels, labels, decoder)
    loop = _LiveLoop(config, labels, labels, decoder, session, observer, say)
    nwb = None
    try:
        with StopOnSignal() as signals:
            loop.run(stop, signals)
    finally:
        loop.shutdown()
        try:
            if config.nwb is not None:  # written while the observer finishes its own files
                nwb = _write_nwb(config, loop, labels)
                say(f"nwb: {nwb} ({len(session.trials)} trials, {loop.assembler.n_bins} bins)")
        finally:
            if observer is not None:
                learned = decoder.n_states_seen > 0 and not decoder.in_trial  # an empty decoder has nothing to send
                observer.close(decoder.state_dict() if learned else None)
    say(f"latency (window closed -> action pushed): {latency_summary(loop.latencies)}")
    return LiveSession(
        session=session,
        skipped=loop.skipped,
        go_secs=loop.go_secs,
        latencies_secs=loop.latencies,
        timestamps=loop.assembler.timestamps.copy(),
        counts=loop.assembler.counts.copy(),
        messages=messages,
        nwb=nwb,
        stream=plan.stream,
        plan=plan,
        failure=loop.failure,
    )


def _write_nwb(config: LiveConfig, loop: _LiveLoop, labels: tuple[str, ...]) -> Path:
    assembler = loop.assembler
    return write_live_nwb(
        config.nwb,
        timestamps=assembler.timestamps,
        counts=assembler.counts,
        go_secs=loop.go_secs,
        trials=loop.session.trials,
        target_labels=labels,
        window_secs=config.window_secs,
        skipped=loop.skipped,
        description=f"rlbmi live session: {config.neural} + {config.markers}",
    )


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class _LiveLoop:
    def __init__(
        self,
        config: LiveConfig,
        labels: tuple[str, ...],
        names: tuple[str, ...],
        decoder: Decoder,
        session: Session,
        observer: ObserverProcess | None,
        say: Callable[[str], None],
    ) -> None:
        self.config = config
        self.labels = labels
        self.names = names
        self.decoder = decoder
        self.session = session
        self.observer = observer
        self.say = say
        self.failure: str | None = None
        """Why the session ended early (``LiveSession.failure``)."""
        self.assembler = TrialAssembler(window_secs=config.window_secs, target_labels=labels)
        self.events: queue.Queue[StreamEvent] = queue.Queue()
        self.halt = threading.Event()
        self.readers = [
            InletReader("neural", config.neural, self.events, self.halt, numeric=True),
            InletReader("markers", config.markers, self.events, self.halt, numeric=False),
        ]
        self.outlet = marker_outlet(config.actions_out, source_id=f"rlbmi-actions-{config.actions_out}")
        self.backlog: deque[ReadyTrial | SkippedTrial] = deque()
        self.awaiting: _Awaiting | None = None
        self.skipped: list[SkippedTrial] = []
        self.go_secs: list[float] = []
        self.latencies: list[float] = []
        self.ended = False
        self.found = {"neural": False, "markers": False}

    # ------------------------------------------------------------ running
    def run(self, stop: threading.Event | None, signals: StopOnSignal) -> None:
        for reader in self.readers:
            reader.start()
        self.say(f"waiting for the LSL streams {self.config.neural!r} (neural) and {self.config.markers!r} (markers)")
        started = local_clock()
        while True:
            if signals.signum is not None:
                self.session.interrupted = True
                self.session.stop_signal = signals.signum
                return
            if stop is not None and stop.is_set():
                self.session.interrupted = True
                return
            try:
                event = self.events.get(timeout=0.05)
            except queue.Empty:
                event = None
            if event is not None:
                if not self._handle(event):
                    return
                # Everything already queued first: a burst is one decision pass.
                while True:
                    try:
                        event = self.events.get_nowait()
                    except queue.Empty:
                        break
                    if not self._handle(event):
                        return
            self._decide_backlog()
            self._check_reward_timeout()
            if self.config.trials is not None and len(self.session.trials) >= self.config.trials:
                return
            if self.ended and not self.backlog and self.awaiting is None:
                for go in self.assembler.drain_pending():
                    self._skip(SkippedTrial(go, None, "the session ended before its window closed"))
                return
            limit = self.config.connect_secs
            if limit is not None and not all(self.found.values()) and local_clock() - started > limit:
                missing = [name for name, ok in self.found.items() if not ok]
                self.failure = f"no {' and no '.join(missing)} stream after {limit:g} s"
                self.say(f"gave up: {self.failure}")
                return

    def shutdown(self) -> None:
        self.halt.set()
        for reader in self.readers:
            if reader.is_alive():
                reader.join(timeout=5.0)

    # ----------------------------------------------------------- handling
    def _handle(self, event: StreamEvent) -> bool:
        """False when the session must end (a reader failed)."""
        stream = self.config.neural if event.stream == "neural" else self.config.markers
        if event.kind == "data":
            if event.stream == "neural":
                assert isinstance(event.values, np.ndarray) and event.timestamps is not None
                self.assembler.add_bins(event.timestamps, event.values, arrived_at=event.arrived_at)
            else:
                assert isinstance(event.values, list) and event.timestamps is not None
                for stamp, text in zip(event.timestamps, event.values, strict=True):
                    self._marker(float(stamp), parse_marker(text), event.arrived_at)
        elif event.kind == "found":
            again = self.found[event.stream]
            self.found[event.stream] = True
            detail = f", {event.channels} channels" if event.stream == "neural" else ""
            self.say(f"{event.stream} stream {stream!r} {'is back' if again else 'found'}{detail}")
        elif event.kind == "lost":
            if event.stream == "neural":
                self.assembler.stream_lost()
            self.say(f"{event.stream} stream {stream!r} lost: waiting for it to come back (nothing it sent is lost)")
        elif event.kind == "failed":
            self.failure = f"the {event.stream} stream {stream!r}'s reader failed ({event.text})"
            self.say(f"{event.stream} stream {stream!r}: reader failed ({event.text}); ending the session")
            return False
        for text in self.assembler.messages:
            self.say(text)
        self.assembler.messages.clear()
        self.backlog.extend(self.assembler.pop())
        return True

    def _marker(self, stamp: float, marker: Marker, arrived_at: float) -> None:
        if marker.kind == MarkerKind.GO:
            self.assembler.add_marker(stamp, marker, arrived_at=arrived_at)
        elif marker.kind == MarkerKind.REWARD:
            awaiting = self.awaiting
            if awaiting is None:
                self.say(f"reward marker {marker.text!r} at {stamp:.3f} s with no trial awaiting one: ignored")
            elif stamp < awaiting.ready.go_secs:
                self.say(f"reward marker {marker.text!r} at {stamp:.3f} s is older than the trial's go cue: ignored")
            else:
                self._rewarded(awaiting, marker.reward or -1.0)
        elif marker.kind == MarkerKind.END:
            self.say("end marker: the session is over")
            self.ended = True
        elif marker.kind == MarkerKind.UNKNOWN:
            self.say(f"unknown marker {marker.text!r}: ignored")

    # ----------------------------------------------------------- deciding
    def _decide_backlog(self) -> None:
        while self.backlog and self.awaiting is None:
            item = self.backlog.popleft()
            if isinstance(item, SkippedTrial):
                self._skip(item)
                continue
            state = np.array(item.state, dtype=np.float64)
            if self.decoder.n_features is not None and state.shape[0] != self.decoder.n_features:
                self._skip(SkippedTrial(item.go_secs, item.target, "its state has another unit count"))
                continue
            q, action = decide(self.decoder, state)
            self.outlet.push_sample([f"action {self.labels[action]}"])
            pushed = local_clock()
            self.latencies.append(pushed - item.completed_at)
            if item.target is not None:
                self._learn(item, q, action, item.target)
            else:
                deadline = pushed + self.config.reward_timeout_secs
                self.awaiting = _Awaiting(item, q, action, deadline)

    def _rewarded(self, awaiting: _Awaiting, reward: float) -> None:
        self.awaiting = None
        if reward > 0:
            target = awaiting.action
        elif len(self.labels) == 2:
            target = 1 - awaiting.action
        else:
            self.latencies.pop()
            self._skip(
                SkippedTrial(
                    awaiting.ready.go_secs,
                    None,
                    f"reward -1 with {len(self.labels)} targets and no target in the go marker: the target is unknown",
                )
            )
            return
        self._learn(awaiting.ready, awaiting.q, awaiting.action, target)

    def _check_reward_timeout(self) -> None:
        awaiting = self.awaiting
        if awaiting is not None and local_clock() > awaiting.deadline:
            self.awaiting = None
            self.latencies.pop()  # no trial: its latency is not a trial's
            self._skip(
                SkippedTrial(
                    awaiting.ready.go_secs,
                    None,
                    f"no reward marker within {self.config.reward_timeout_secs:g} s of the action "
                    f"(the decoder did not learn from it)",
                )
            )

    def _learn(self, ready: ReadyTrial, q: np.ndarray, action: int, target: int) -> None:
        number = len(self.session.trials) + 1
        record = learn_trial(
            self.decoder,
            np.array(ready.state, dtype=np.float64),
            q=q,
            action=action,
            trial=number,
            target=target,
            target_labels=self.labels,
            action_names=self.names,
            go_cue_secs=ready.go_secs,
        )
        self.session.trials.append(record)
        self.go_secs.append(ready.go_secs)
        if self.observer is not None:
            state = self.decoder.state_dict() if self.observer.wants_decoder(number) else None
            self.observer.trial(record, state)

    def _skip(self, item: SkippedTrial) -> None:
        self.skipped.append(item)
        where = "" if math.isnan(item.go_secs) else f" at {item.go_secs:.3f} s"
        self.say(f"trial skipped (go cue{where}): {item.reason}")
