"""Decoders side by side on the same trials: each decoder's session, its Section III frames and a summary row.

Two sources:

- a simulated scenario: every decoder gets its own closed loop with the same seed, hence the same simulated
  subject (tuning, lapse process) and the same target order. The subject co-adapts to the decoder's actions,
  so from trial 2 on the states differ from one decoder to the next: each decoder is shown on the projection
  of its own states (what it faced), and the comparison is of closed-loop outcomes, not of one fixed dataset;
- a recording (``app.experiment.replay``): every decoder sees the very same states in the same order, so the
  projection (refitted on the same states at every trial) is the same for all, and the Q views compare directly.

One pass over the trials (no epochs). The supervised reference learns from the true target and is marked as
not a reinforcement learner everywhere. Plain data here: the sessions are run by ``app.runs.compare``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from app.analysis.attribution import SessionAttribution
from app.analysis.projection import AnalysisFrame
from app.experiment.records import Session
from app.experiment.verdicts import count_verdicts
from decoder import DECODERS

__all__ = [
    "CRITERION",
    "Comparison",
    "Criterion",
    "DecoderRun",
    "SummaryRow",
    "parse_decoders",
]


@dataclass(frozen=True)
class Criterion:
    """When a decoder counts as having learned: its running success rate over the last ``window`` trials first
    reaches ``level``.

    A window of 20 trials and a level of 0.8 (16 of the last 20): over 10 trials an easy task put every decoder at
    the window's minimum (trial 10), which told the decoders apart by nothing. The rate is over whole windows only,
    so the earliest trial that can meet it is trial ``window``; a session shorter than the window never meets it
    ("not reached"), rather than being judged on fewer trials. The same rate is drawn as the running success series
    of the recording and of the PNG, and its first crossing is the table's "trials to criterion".
    """

    level: float = 0.8
    """The success rate to reach (a share of trials, 0-1)."""
    window: int = 20
    """The rate is over the last this many trials."""

    def __post_init__(self) -> None:
        if not 0.0 < self.level <= 1.0:
            raise ValueError(f"criterion level {self.level}: must be in (0, 1]")
        if self.window < 1:
            raise ValueError(f"criterion window {self.window}: must be at least 1 trial")

    def describe(self) -> str:
        """The criterion in words, for titles and tables: "running success over the last 20 trials >= 0.8"."""
        return f"running success over the last {self.window} trials >= {self.level:g}"

    def running_rate(self, success: Sequence[bool]) -> np.ndarray:
        """Per trial t (index t - 1), the success rate over trials t - window + 1 .. t; NaN before trial
        ``window`` (no whole window yet)."""
        outcome = np.asarray(success, dtype=np.float64)
        rate = np.full(outcome.size, np.nan)
        if outcome.size >= self.window:
            rate[self.window - 1 :] = np.convolve(outcome, np.ones(self.window), mode="valid") / self.window
        return rate

    def first_trial(self, success: Sequence[bool]) -> int | None:
        """The first trial number (from 1) whose running rate is >= ``level``; None when never reached."""
        reached = np.flatnonzero(self.running_rate(success) >= self.level - 1e-12)
        return None if reached.size == 0 else int(reached[0] + 1)


CRITERION = Criterion()
"""The criterion of ``rlbmi compare`` (its summary, CSV, PNG and recording)."""


def parse_decoders(text: str) -> tuple[str, ...]:
    """ "qktd,mlp" -> ("qktd", "mlp"); an unknown or repeated name, or none, is a ValueError."""
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    if not names:
        raise ValueError("no decoder named: give e.g. --decoders qktd,mlp")
    unknown = [name for name in names if name not in DECODERS]
    if unknown:
        raise ValueError(f"unknown decoder {', '.join(unknown)}; choose from: {', '.join(DECODERS)}")
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"decoder {', '.join(repeated)} named twice")
    return names


@dataclass(frozen=True)
class SummaryRow:
    """One decoder's line of the summary table."""

    decoder: str
    """Registry name."""
    label: str
    """What outputs call it ("supervised LDA (not RL)" for the reference)."""
    reinforcement: bool
    """False for the supervised reference (it is told the true targets)."""
    n_trials: int
    successes: int
    user_failures: int
    """Failed trials attributed to the user (hindsight)."""
    decoder_failures: int
    """Failed trials attributed to the decoder (hindsight)."""
    undetermined_failures: int
    """Failed trials whose hindsight verdict is undetermined (``app.experiment.verdicts``)."""
    trials_to_criterion: int | None
    """``CRITERION.first_trial`` of the session (None: never reached)."""

    @property
    def success_rate(self) -> float:
        return self.successes / self.n_trials if self.n_trials else math.nan


@dataclass
class DecoderRun:
    """One decoder's pass over the trials."""

    name: str
    session: Session
    attribution: SessionAttribution
    frames: dict[int, AnalysisFrame] = field(default_factory=dict)
    """Section III frames by trial number (the trials that got one), the decoder after its update there."""

    @property
    def label(self) -> str:
        return DECODERS[self.name].label

    @property
    def reinforcement(self) -> bool:
        return DECODERS[self.name].reinforcement

    @property
    def success(self) -> list[bool]:
        """Each trial's outcome, in order."""
        return [r.success for r in self.session.trials]

    def running_success(self) -> np.ndarray:
        """``CRITERION.running_rate`` of the session: the running success drawn by the recording and the PNG."""
        return CRITERION.running_rate(self.success)

    def summary(self) -> SummaryRow:
        records = self.session.trials
        counts = count_verdicts(self.attribution.hindsight)
        return SummaryRow(
            decoder=self.name,
            label=self.label,
            reinforcement=self.reinforcement,
            n_trials=len(records),
            successes=sum(r.success for r in records),
            user_failures=counts.user,
            decoder_failures=counts.decoder,
            undetermined_failures=counts.undetermined,
            trials_to_criterion=CRITERION.first_trial(self.success),
        )


@dataclass
class Comparison:
    """Every decoder's run on the same source."""

    source: str
    """The scenario's name, or the recording's file name."""
    seed: int
    replay: bool
    """True: every decoder saw the same recorded states (one projection for all)."""
    action_names: tuple[str, ...]
    target_labels: tuple[str, ...]
    runs: list[DecoderRun]

    def rows(self) -> list[SummaryRow]:
        return [run.summary() for run in self.runs]

    def table(self) -> str:
        """The summary as fixed-width text (the CLI prints it)."""
        header = (
            f"{'decoder':<26} {'success':>12} {'user fail':>9} {'dec. fail':>9} {'undet.':>6} "
            f"{'trials to criterion':>19}"
        )
        lines = [header]
        for row in self.rows():
            reach = "not reached" if row.trials_to_criterion is None else str(row.trials_to_criterion)
            lines.append(
                f"{row.label:<26} {f'{row.successes}/{row.n_trials} {row.success_rate:.0%}':>12} "
                f"{row.user_failures:>9} {row.decoder_failures:>9} {row.undetermined_failures:>6} {reach:>19}"
            )
        lines.append(f"criterion: {CRITERION.describe()}")
        return "\n".join(lines)

    def handling(self) -> str:
        """How the decoders were put on the same trials (one sentence, for summaries)."""
        if self.replay:
            return (
                "a replay: every decoder saw the same recorded states in the same order, on one projection; "
                "user/decoder failures are hindsight attributions of those states"
            )
        return (
            f"each decoder ran its own closed loop with seed {self.seed} (same subject, same target order); the "
            "subject co-adapts to the decoder's actions, so states differ between decoders after trial 1 and "
            "each is drawn on the projection of its own states"
        )
