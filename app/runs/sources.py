"""Where a session's trials come from: a scenario's closed loop or a recording's trials replayed in file order.

A source knows its name (which names its default recording), its seed, its trial count, its action names and
target labels, whether it has an arm, its description, and yields ``Step`` objects: each trial as the decoder
has learned from it, with whether a heavy frame is due (every ``frame_every``-th trial and the last). The
decoder is built from the source's settings (``Scenario.decoder``, merged with flags by
``Scenario.with_overrides`` only). The multi-epoch replay (``app.runs.epochs``) and the live stream
(``app.live.session``) are sources of their own kind built on the same steps.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from app.experiment.scenarios import REPLAY_TASK, TWO_TARGET_TASK, Scenario
from app.runs.describe import describe_replay, describe_scenario
from app.runs.observers import Step

if TYPE_CHECKING:
    from app.experiment.loop import SessionCache
    from app.recordings import RecordedSession

__all__ = ["ReplaySource", "ScenarioSource", "Source", "action_names_of"]


def action_names_of(scenario: Scenario) -> tuple[str, ...]:
    """The action names of a simulated scenario's task (before its environment is built: the plan needs them)."""
    if scenario.task == TWO_TARGET_TASK:
        return ("left", "right")
    from sim import center_out_targets

    return tuple(spec.action_name for spec in center_out_targets(scenario.n_targets))


class Source:
    """What every source provides (module docstring)."""

    scenario: Scenario
    seed: int
    action_names: tuple[str, ...]
    target_labels: tuple[str, ...]
    recorded: bool = False
    """The trials carry recorded outcomes (a replay of a file with them): the table gains ``recorded_success``."""

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def n_trials(self) -> int:
        return self.scenario.n_trials

    @property
    def arm(self) -> bool:
        return self.scenario.task != REPLAY_TASK

    def description(self) -> str:
        raise NotImplementedError

    def loop(self) -> Iterator[tuple[Any, Any, Any]]:
        """(record, decoder, session) per trial."""
        raise NotImplementedError

    def steps(self, frame_every: int = 1) -> Iterator[Step]:
        """The trials as ``Step`` objects; a heavy frame is due every ``frame_every``-th trial and on the last."""
        loop = self.loop()
        last = self.n_trials
        try:
            for record, decoder, session in loop:
                due = record.trial % frame_every == 0 or record.trial == last
                yield Step(record, decoder, session, frame_due=due)
        finally:
            loop.close()


@dataclass
class ScenarioSource(Source):
    """A simulated scenario in closed loop (``app.experiment.loop.trials``)."""

    scenario: Scenario
    seed: int
    cache: SessionCache | None = None
    """Reuse a study worker's environments and decoders (the session is the same, bit for bit)."""
    action_names: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        self.action_names = action_names_of(self.scenario)
        self.target_labels = ()  # the environment's, known once it is built (the session carries them)

    def description(self) -> str:
        return describe_scenario(self.scenario, self.seed)

    def loop(self) -> Iterator[tuple[Any, Any, Any]]:
        from app.experiment.loop import trials

        return trials(self.scenario, self.seed, cache=self.cache)


@dataclass
class ReplaySource(Source):
    """A recording's trials replayed through the decoder in file order (``app.experiment.replay``)."""

    recording: RecordedSession
    seed: int = 0
    decoder: Mapping[str, Any] = field(default_factory=dict)
    """Decoder settings over the paper's (``replay_scenario``: ``Scenario.with_overrides``)."""

    def __post_init__(self) -> None:
        from app.experiment.replay import replay_scenario

        self.scenario = replay_scenario(self.recording, decoder=dict(self.decoder))
        self.action_names = tuple(self.recording.action_names)
        self.target_labels = tuple(self.recording.target_labels)
        self.recorded = self.recording.outcomes is not None

    def description(self) -> str:
        return describe_replay(self.recording, self.scenario)

    def loop(self) -> Iterator[tuple[Any, Any, Any]]:
        from app.experiment.replay import replay_loop

        return replay_loop(self.recording, seed=self.seed, decoder_settings=dict(self.decoder))
