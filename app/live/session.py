"""The live closed loop: states from an LSL stream, decisions on an LSL outlet, the paper's analysis beside it.

One thread of this process decodes: it takes what the inlet readers (``app.live.lsl``) queue, lets the
``TrialAssembler`` turn bins and go markers into states, and for each complete trial decides (eq. (3)), pushes
``action <target>`` on the actions outlet, and learns from the reward as soon as it is known: at once when the go
marker named the target (reward +1 when the action reaches it, as ``rlbmi replay`` rewards), else from the rig's
``reward +1|-1`` marker. Deciding and learning are ``app.experiment.replay.decide`` / ``learn_trial``: the very
code of a replay, so a replay of the same states decides the same.

Everything else happens in a forked observer process, fed one message per trial: the attribution, the analysis
frames (from a copy of the decoder's state), the Rerun recording (through ``RecorderProcess``) and the metrics
table. Logging and file writing never hold up a decision. Nothing is opened (the recording, the table, the
journal) nor the observer forked until both streams are found: a session that never finds them changes no file.
The NWB file (``app.live.nwb``) is written when the session ends, whichever way it ends (the end marker,
``--trials``, Ctrl-C, SIGTERM); until then its journal (``app.live.journal``) keeps every decided trial, for
``rlbmi recover`` after a kill.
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
from app.experiment.outputs import OutputError
from app.experiment.records import Session
from app.experiment.replay import decide, learn_trial
from app.experiment.scenarios import PAPER_DECODER, REPLAY_TASK, Scenario, merge_decoder_settings
from app.live.assembler import Marker, MarkerKind, ReadyTrial, SkippedTrial, TrialAssembler, parse_marker
from app.live.journal import Journal, journal_path
from app.live.lsl import ACTIONS_STREAM, InletReader, StreamEvent, local_clock, marker_outlet, resolve
from app.live.nwb import write_live_nwb
from app.live.observer import ObserverProcess
from app.recordings.session import one_line
from app.runs.describe import decoder_description
from app.runs.options import RunOptions
from app.runs.pipeline import session_blueprint
from app.runs.plan import OutputPlan, plan_outputs
from app.runs.signals import StopOnSignal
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
        blueprint=lambda: session_blueprint(labels, arm=False, options=options),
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
    and, where it touches a trial, a skipped trial. Nothing is written (no table, recording, NWB or journal, old
    ones untouched) until both streams are found. Raises ``OutputError`` when ``--nwb``'s journal holds a session
    that never ended (``rlbmi recover`` first).
    """
    messages: list[str] = []

    def say(text: str) -> None:
        messages.append(text)
        (log or _stderr)(text)

    labels = sorted_labels(config.target_labels)
    journal_file = journal_path(config.nwb) if config.nwb is not None else None
    if journal_file is not None and journal_file.exists():
        raise OutputError(
            f"{journal_file} holds a live session that never ended: rlbmi recover {journal_file} writes its NWB "
            f"(or remove the journal)"
        )
    with StopOnSignal() as signals:
        failure = _await_streams(config, stop, signals, say)
        if failure is not None or signals.signum is not None or (stop is not None and stop.is_set()):
            return _unstarted(config, options, labels, messages, failure, signals.signum)
        live = _Started(config, options, labels, say)
        try:
            live.loop.run(stop, signals)
        finally:
            live.loop.shutdown()
    nwb = live.finish()
    loop = live.loop
    say(f"latency (window closed -> action pushed): {latency_summary(loop.latencies)}{loop.flood_note()}")
    return LiveSession(
        session=loop.session,
        skipped=loop.skipped,
        go_secs=loop.go_secs,
        latencies_secs=loop.latencies,
        timestamps=loop.assembler.timestamps.copy(),
        counts=loop.assembler.counts.copy(),
        messages=messages,
        nwb=nwb,
        stream=live.plan.stream,
        plan=live.plan,
        failure=loop.failure,
    )


_STREAM_KINDS = ("neural", "markers")
RESOLVE_SECS = 0.5
"""One resolve's wait while looking for the streams (liblsl needs a few of its query waves: 0.2 s is too short)."""


def _await_streams(
    config: LiveConfig, stop: threading.Event | None, signals: StopOnSignal, say: Callable[[str], None]
) -> str | None:
    """Wait until both streams can be resolved (before any output is opened, and before the observer is forked:
    a resolve leaves no thread behind). The failure (not found within ``connect_secs``), or None: found, or
    stopped (``signals`` / ``stop`` say so)."""
    say(f"waiting for the LSL streams {config.neural!r} (neural) and {config.markers!r} (markers)")
    names = dict(zip(_STREAM_KINDS, (config.neural, config.markers), strict=True))
    found = dict.fromkeys(_STREAM_KINDS, False)
    started = local_clock()
    while not all(found.values()):
        if signals.signum is not None or (stop is not None and stop.is_set()):
            return None
        for kind in _STREAM_KINDS:
            found[kind] = found[kind] or resolve(names[kind], timeout_secs=RESOLVE_SECS) is not None
        limit = config.connect_secs
        if limit is not None and not all(found.values()) and local_clock() - started > limit:
            missing = [kind for kind, ok in found.items() if not ok]
            failure = f"no {' and no '.join(missing)} stream after {limit:g} s"
            say(f"gave up: {failure}; nothing written (old files untouched)")
            return failure
    return None


def _unstarted(
    config: LiveConfig,
    options: RunOptions,
    labels: tuple[str, ...],
    messages: list[str],
    failure: str | None,
    signum: int | None,
) -> LiveSession:
    """A session that ended before its streams were found: nothing decided, nothing written."""
    scenario = live_scenario(config, labels)
    session = Session(scenario, config.seed, labels, labels, make_decoder(scenario, config.seed, len(labels)))
    session.interrupted = failure is None
    session.stop_signal = signum
    return LiveSession(
        session=session,
        skipped=[],
        go_secs=[],
        latencies_secs=[],
        timestamps=np.empty(0),
        counts=np.empty((0, 0)),
        messages=messages,
        plan=OutputPlan(None, None, None, None, 1),
        failure=failure,
    )


class _Started:
    """A session whose streams were found: its outputs opened, its observer forked, its journal begun."""

    def __init__(
        self, config: LiveConfig, options: RunOptions, labels: tuple[str, ...], say: Callable[[str], None]
    ) -> None:
        self.config, self.labels, self.say = config, labels, say
        scenario = live_scenario(config, labels)
        self.plan = plan = plan_recording(config, options, labels)
        for notice in plan.notices:
            say(notice)
        if plan.stream is not None:
            plan.stream.announce()
        self.observer = None
        if plan.recording or options.metrics is not None:
            # Forked before this session's threads (the inlet readers, liblsl's) start: the child inherits none.
            self.observer = ObserverProcess(
                plan=plan,
                options=options,
                scenario=scenario,
                seed=config.seed,
                action_names=labels,  # an action is named by the label of the target it reaches
                target_labels=labels,
                description=describe_live(config, scenario),
            )
        self.decoder = make_decoder(scenario, config.seed, len(labels))
        session = Session(scenario, config.seed, labels, labels, self.decoder)
        self.journal = None
        if config.nwb is not None:
            self.journal = Journal(
                journal_path(config.nwb),
                window_secs=config.window_secs,
                target_labels=labels,
                description=_description(config),
            )
            if self.journal.error is not None:
                say(f"journal: {self.journal.error}; the session goes on without one")
            else:
                say(f"journal: {self.journal.path} (if this session is killed: rlbmi recover {self.journal.path})")
        self.loop = _LiveLoop(config, labels, labels, self.decoder, session, self.observer, say, self.journal)

    def finish(self) -> Path | None:
        """The NWB written (while the observer finishes its own files), the journal removed once it is; then the
        observer closed. An NWB that cannot be written (a full disk) is a failure in one line, the journal kept."""
        nwb = None
        try:
            if self.config.nwb is not None:
                nwb = self._write_nwb()
        finally:
            if self.observer is not None:
                decoder = self.decoder
                learned = decoder.n_states_seen > 0 and not decoder.in_trial  # an empty decoder has nothing to send
                self.observer.close(decoder.state_dict() if learned else None)
        return nwb

    def _write_nwb(self) -> Path | None:
        loop, journal = self.loop, self.journal
        if journal is not None:
            journal.close(remove=False)
        try:
            nwb = _write_nwb(self.config, loop, self.labels)
        except Exception as error:  # h5py / hdmf raise many types for a full disk; the journal keeps the session
            kept = (
                f"the session is kept in {journal.path}: rlbmi recover {journal.path}"
                if journal is not None and journal.error is None
                else "and it has no journal"
            )
            loop.failure = loop.failure or f"cannot write the NWB {self.config.nwb} ({one_line(error)}); {kept}"
            self.say(f"nwb: {loop.failure}")
            return None
        if journal is not None:
            journal.close(remove=True)
        self.say(f"nwb: {nwb} ({len(loop.session.trials)} trials, {loop.assembler.n_bins} bins)")
        return nwb


def _description(config: LiveConfig) -> str:
    return f"rlbmi live session: {config.neural} + {config.markers}"


def _write_nwb(config: LiveConfig, loop: _LiveLoop, labels: tuple[str, ...]) -> Path:
    assembler = loop.assembler
    assert config.nwb is not None
    return write_live_nwb(
        config.nwb,
        timestamps=assembler.timestamps,
        counts=assembler.counts,
        go_secs=loop.go_secs,
        trials=loop.session.trials,
        target_labels=labels,
        window_secs=config.window_secs,
        skipped=loop.skipped,
        description=_description(config),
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
        journal: Journal | None = None,
    ) -> None:
        self.config = config
        self.journal = journal
        self._journaled = 0
        """Bins of the assembler already in the journal."""
        self._journal_failed = journal is not None and journal.error is not None  # said once
        self.unknown = _Tally("unknown marker")
        self.undecodable = _Tally("marker that is not valid UTF-8")
        self.overflows = 0
        """Times the marker inlet's buffer was found full (liblsl dropped its oldest markers)."""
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

    def shutdown(self) -> None:
        self.halt.set()
        for reader in self.readers:
            if reader.is_alive():
                reader.join(timeout=5.0)
        self._journal_bins()
        for tally in (self.unknown, self.undecodable):
            if tally.count > tally.shown:
                self.say(tally.summary())
        if self.overflows:
            self.say(
                f"marker flood: the marker inlet's buffer was full {self.overflows} time(s); liblsl dropped its "
                f"oldest markers, so go cues may have been lost without a trial or a skip"
            )

    def flood_note(self) -> str:
        """What the latency summary must add after a marker flood (the latencies count from the pull)."""
        if not self.overflows:
            return ""
        return "; the marker inlet overflowed: markers waited in it, so the actions came later than these say"

    def _journal_bins(self) -> None:
        if self.journal is None or self.assembler.n_bins == self._journaled:
            return
        n = self.assembler.n_bins
        self.journal.bins(self.assembler.timestamps[self._journaled : n], self.assembler.counts[self._journaled : n])
        self._journaled = n

    # ----------------------------------------------------------- handling
    def _handle(self, event: StreamEvent) -> bool:
        """False when the session must end (a reader failed)."""
        stream = self.config.neural if event.stream == "neural" else self.config.markers
        if event.kind == "data":
            if event.stream == "neural":
                assert isinstance(event.values, np.ndarray) and event.timestamps is not None
                self.assembler.add_bins(event.timestamps, event.values, arrived_at=event.arrived_at)
                self._journal_bins()
            else:
                assert isinstance(event.values, list) and event.timestamps is not None
                self._markers(event.timestamps, event.values, event.arrived_at)
        elif event.kind == "overflow":
            self.overflows += 1
            if self.overflows == 1:
                self.say(
                    f"{event.stream} stream {stream!r}: the inlet's buffer is full ({event.channels} samples "
                    f"waiting): liblsl drops the oldest, go cues among them are lost (the loop is behind the rig)"
                )
        elif event.kind == "found":
            again = self.found[event.stream]
            self.found[event.stream] = True
            detail = f", {event.channels} channels" if event.stream == "neural" else ""
            self.say(f"{event.stream} stream {stream!r} {'is back' if again else 'found'}{detail}")
        elif event.kind == "lost":
            if event.stream == "neural":
                self.assembler.stream_lost()
            since = f" after its bin at {self.assembler.last_secs:.3f} s" if event.stream == "neural" else ""
            self.say(
                f"{event.stream} stream {stream!r} lost: waiting for it to come back; what it sends meanwhile is not "
                f"received{since} (trials over the gap are skipped; go cues sent meanwhile have no trial)"
            )
        elif event.kind == "failed":
            self.failure = f"the {event.stream} stream {stream!r}'s reader failed ({event.text})"
            self.say(f"{event.stream} stream {stream!r}: reader failed ({event.text}); ending the session")
            return False
        for text in self.assembler.messages:
            self.say(text)
        self.assembler.messages.clear()
        if self.journal is not None and self.journal.error is not None and not self._journal_failed:
            self._journal_failed = True
            self.say(f"journal: {self.journal.error}; the session goes on, no longer journaled")
        self.backlog.extend(self.assembler.pop())
        return True

    def _markers(self, stamps: np.ndarray, texts: list[str | bytes], arrived_at: float) -> None:
        for stamp, text in zip(stamps, texts, strict=True):
            if self.journal is not None:
                self.journal.marker(float(stamp), text)
            if isinstance(text, bytes):
                self.undecodable.add(text, self.say)
                continue
            self._marker(float(stamp), parse_marker(text), arrived_at)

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
            self.unknown.add(marker.text, self.say)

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
            if self.journal is not None:  # on disk before the rig hears of it: a decided trial is never lost
                self._journal_bins()
                self.journal.decided(go_secs=item.go_secs, action=action, target=item.target, state=state)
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
        if self.journal is not None:
            self.journal.learned(
                go_secs=ready.go_secs, target=target, reward=float(record.reward), success=bool(record.success)
            )
        if self.observer is not None:
            state = self.decoder.state_dict() if self.observer.wants_decoder(number) else None
            self.observer.trial(record, state)

    def _skip(self, item: SkippedTrial) -> None:
        self.skipped.append(item)
        if self.journal is not None:
            self.journal.skipped(item)
        where = "" if math.isnan(item.go_secs) else f" at {item.go_secs:.3f} s"
        self.say(f"trial skipped (go cue{where}): {item.reason}")


SHOWN_CHARS = 80
"""A marker quoted in a message is cut to this many characters."""


@dataclass
class _Tally:
    """Markers of one sort that are ignored: the first ``shown`` said (cut to ``SHOWN_CHARS``), the rest counted
    (a flood of them, or huge ones, keeps memory and stderr bounded)."""

    what: str
    shown: int = 5
    count: int = 0

    def add(self, text: str | bytes, say: Callable[[str], None]) -> None:
        self.count += 1
        if self.count <= self.shown:
            cut = text[:SHOWN_CHARS]
            more = f" (cut from {len(text)} characters)" if len(text) > SHOWN_CHARS else ""
            said = f"{self.what} {cut!r}{more}: ignored"
            if self.count == self.shown:
                said += "; further ones are counted, not shown"
            say(said)

    def summary(self) -> str:
        return f"{self.count} {self.what}s ignored in all ({self.shown} shown)"
