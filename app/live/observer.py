"""A live session's observer process: the session pipeline's observers, fed from the decode loop over a pipe.

The decode thread only puts each decided trial (and, when a frame is wanted, a copy of the decoder's state) on
an unbounded queue; a sender thread pickles it into the pipe of a forked child, so a child that falls behind (a
heavy frame) never holds up a decision. The child is a source like any other (``app.runs``): each message
becomes a ``Step`` whose heavy frame is due when the decoder's state came with it and no later trial waits, and
the very observers of ``rlbmi run`` see it (the attribution, the frames, the recorder, the growing table).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue
import signal
import sys
import threading
from collections import deque
from collections.abc import Iterator
from typing import Any

from app.experiment.loop import make_decoder
from app.experiment.records import Session, TrialRecord
from app.experiment.scenarios import Scenario
from app.runs.observers import (
    AttributionObserver,
    Ending,
    FrameObserver,
    GrowingTableObserver,
    Observer,
    RecorderObserver,
    Step,
)
from app.runs.options import RunOptions
from app.runs.plan import OutputPlan

__all__ = ["OBSERVER_NICENESS", "ObserverProcess"]

OBSERVER_NICENESS = 10
"""How much lower the observer process (analysis, Rerun, metrics) runs than the decode loop (``os.nice``)."""


class ObserverProcess:
    """The forked child that turns each decided trial into the table, the analysis and the recording."""

    def __init__(
        self,
        *,
        plan: OutputPlan,
        options: RunOptions,
        scenario: Scenario,
        seed: int,
        action_names: tuple[str, ...],
        target_labels: tuple[str, ...],
        description: str,
    ) -> None:
        context = multiprocessing.get_context("fork")
        reader, self._writer = context.Pipe(duplex=False)
        self.recording = plan.recording
        self.frame_every = options.frame_every or 1
        session = (scenario, seed, action_names, target_labels)
        self._process = context.Process(
            target=_observer_main,
            args=(reader, self._writer, plan, options, session, description),
            name="rlbmi-live-observer",
        )
        self._process.start()
        reader.close()
        self._outbox: queue.SimpleQueue[tuple[Any, ...] | None] = queue.SimpleQueue()
        self._sender = threading.Thread(target=self._send_all, name="rlbmi-live-sender", daemon=True)
        self._sender.start()

    def _send_all(self) -> None:
        while (message := self._outbox.get()) is not None:
            try:
                self._writer.send(message)
            except (BrokenPipeError, ConnectionResetError, EOFError):
                return  # the child is gone (it reported nothing more can be logged); the loop goes on

    def wants_decoder(self, trial: int) -> bool:
        return self.recording and trial % self.frame_every == 0

    def trial(self, record: TrialRecord, decoder_state: dict[str, Any] | None) -> None:
        self._outbox.put(("trial", record, decoder_state))

    def close(self, decoder_state: dict[str, Any] | None) -> None:
        """Send what is queued and the final decoder, then wait for the child to finish its files."""
        self._outbox.put(("close", decoder_state))
        self._outbox.put(None)
        self._sender.join()
        self._writer.close()
        self._process.join(timeout=600)
        if self._process.exitcode not in (0, None):
            raise RuntimeError(f"the live observer process failed (exit code {self._process.exitcode})")


def _messages(reader: Any, decoder: Any, session: Session) -> Iterator[Step]:
    """The trials sent, as steps; a trial's frame is due when its decoder state came and no later trial waits
    (behind the session, a heavy frame is left out so that the views stay current; the series and the table still
    get every trial). Ends at the close message (its final decoder loaded) or when the parent is gone."""
    inbox: deque[tuple[Any, ...]] = deque()
    while True:
        if not inbox:
            try:
                inbox.append(reader.recv())
            except (EOFError, OSError):
                return  # the parent is gone: keep what was sent
        with contextlib.suppress(EOFError, OSError):
            while reader.poll():  # everything already sent, so a frame is drawn only for the latest trial
                inbox.append(reader.recv())
        message = inbox.popleft()
        if message[0] == "close":
            if message[1] is not None:
                decoder.load_state_dict(message[1])
            return
        _, record, state = message
        session.trials.append(record)
        latest = not any(item[0] == "trial" for item in inbox)
        due = state is not None and latest
        if due:
            decoder.load_state_dict(state)
        yield Step(record, decoder, session, frame_due=due)


def _observers(plan: OutputPlan, options: RunOptions, description: str, names: tuple[str, ...]) -> list[Observer]:
    who = AttributionObserver()
    observers: list[Observer] = [who]
    if plan.recording:
        frames = FrameObserver(options.projection, options.grid_size, preimage=options.preimage)
        observers += [
            frames,
            RecorderObserver(plan, options=options, description=description, frames=frames, attribution=who, arm=False),
        ]
    if options.metrics is not None:
        observers.append(GrowingTableObserver(options.metrics, names, who))
    return observers


def _observer_main(
    reader: Any, writer: Any, plan: OutputPlan, options: RunOptions, session_of: tuple[Any, ...], description: str
) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when the session ends
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    writer.close()
    # Below the decode loop for the CPU (the recorder process it starts inherits this): a busy machine runs the
    # decisions first and the views when it can.
    os.nice(OBSERVER_NICENESS)
    scenario, seed, names, labels = session_of
    decoder = make_decoder(scenario, seed, len(labels))
    session = Session(scenario, seed, names, labels, decoder)
    observers = _observers(plan, options, description, names)
    finished = False
    try:
        for step in _messages(reader, decoder, session):
            for observer in observers:
                observer.observe(step)
        if session.trials:
            who = observers[0]
            assert isinstance(who, AttributionObserver)
            ending = Ending(session, who.final(session))
            errors = [e for e in (observer.finish(ending) for observer in observers) if e is not None]
            finished = True
            for error in errors:
                print(f"rlbmi live: error: {error}", file=sys.stderr, flush=True)
            if errors:
                raise SystemExit(1)  # the parent says the observer failed
    finally:
        if not finished:
            for observer in observers:
                observer.abort()
