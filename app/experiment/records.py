"""What a run is made of: one record per trial and the session that holds them (plain data, no I/O)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Any

import numpy as np

from app.experiment.scenarios import Scenario
from decoder import Decoder
from sim import ArmTrajectory, CenterOutEvents, TrialEvents


class LapseKind(StrEnum):
    """Ground truth of a trial's lapse, as the simulator draws it (``sim.LAPSE_KINDS``), or none known.

    A ``StrEnum``: a member compares equal to its value and writes as it in the table (``"wrong_target"``).
    """

    NONE = "none"
    """The subject was engaged."""
    WRONG_TARGET = "wrong_target"
    """Distracted, the state tuned to another target."""
    BASELINE = "baseline"
    """Distracted, the state untuned (baseline rates)."""
    NO_GROUND_TRUTH = ""
    """Unknown: a real recording has no ground truth of lapses (the table leaves its lapse cells empty)."""


NO_GROUND_TRUTH = LapseKind.NO_GROUND_TRUTH
"""``lapse_kind`` of a trial whose lapse is unknown (a real recording): the table leaves its lapse cells empty."""


class TrialLabel(IntEnum):
    """Who failed a trial, as a small integer per trial (the recording's rings): 0 success, 1 user, 2 decoder,
    3 undetermined (``app.experiment.verdicts.label_of``: the table's word of the trial)."""

    SUCCESS = 0
    """The trial succeeded: nobody to blame."""
    USER = 1
    """Failed, called the user's (``app.analysis.attribution.verdict.USER``)."""
    DECODER = 2
    """Failed, called the decoder's (``app.analysis.attribution.verdict.DECODER``)."""
    UNDETERMINED = 3
    """Failed, and too little data or a posterior too near 0.5 to say whose (``app.experiment.verdicts``)."""


@dataclass(frozen=True, eq=False)
class AttributionSnapshot:
    """Who failed so far, as the recording shows it at one trial (the run's causal attribution)."""

    labels: np.ndarray
    """(trials so far,) int8 ``TrialLabel`` of every trial of the session up to this one."""
    confidence: np.ndarray
    """(trials so far,) float64 confidence of each trial's verdict (``TrialVerdict.confidence``; 1 on a success,
    0 when undetermined)."""
    user_failures: int
    """Failed trials called the user's so far."""
    decoder_failures: int
    """Failed trials called the decoder's so far."""
    undetermined_failures: int
    """Failed trials whose verdict is undetermined so far."""
    decoder_success: float
    """Successes / (successes + failures not blamed on the user): the decoder's own performance (NaN before any)."""

    separability: float
    """Cross-validated separability of the states by target (NaN until computed)."""


@dataclass
class TrialRecord:
    """What one trial was, as the metrics table and the views need it."""

    trial: int
    """Trial number, from 1."""
    target: int
    """Assigned target = index of the action that reaches it."""
    action: int
    """Decoded action (center-out: the trial's first action)."""
    reward: float
    """Reward of the trial's last step (+1 / -1)."""
    success: bool
    """The arm reached the assigned target."""
    td_error: float
    """TD error of the trial's last step (single-step trials: its only one, e_TD = r - Q_a(x))."""
    q: np.ndarray
    """(n_actions,) Q values of the decoded state before the update."""
    kernel_size: float
    """Decoder's kernel size after the update (NaN while undefined)."""
    n_centers: int | None
    """Decoder's dictionary size after the update (None: a decoder without centres)."""
    lapse: bool
    """Ground truth: the subject was distracted (never seen by the decoder)."""
    lapse_kind: LapseKind
    """Ground truth: "none", "wrong_target" or "baseline"; ``NO_GROUND_TRUTH`` ("") for a real recording."""
    states: np.ndarray
    """(steps, d) neural states decoded in the trial (single-step: one)."""
    actions: np.ndarray
    """(steps,) actions taken."""
    td_errors: np.ndarray
    """(steps,) TD errors."""
    infos: list[dict[str, Any]] = field(repr=False, default_factory=list)
    """The environment's raw info after each step, as gymnasium returns it; the app reads the typed fields below."""
    events: TrialEvents | CenterOutEvents | None = field(repr=False, default=None)
    """The protocol's event times of the trial, session seconds (start, go, LED, motion, outcome, ITI); None for a
    replayed recording, which has no protocol events."""
    motions: tuple[ArmTrajectory, ...] = field(repr=False, default=())
    """The arm's motion of each step, in session time; empty without an arm (a replay)."""
    led: str = ""
    """Colour of the target's LED ("red", "green", ...); empty without LEDs (a replay)."""
    led_intervals: tuple[tuple[float, float], ...] = field(repr=False, default=())
    """(on, off) session seconds of the target's LED over the trial (blinking on success); empty without LEDs."""
    go_cue_secs: float | None = None
    """Session time of the go cue: the protocol's go beep, or the recorded go cue of a replayed NWB trial; None
    when unknown (a replayed NPZ or CSV trial)."""
    recorded_success: bool | None = None
    """The outcome the trial had when it was recorded (a replay of a file with outcomes); None otherwise (every
    simulated trial)."""

    @property
    def state(self) -> np.ndarray:
        """The trial's (first) decoded state: the point the paper's Fig. 3 draws."""
        return self.states[0]

    @property
    def steps(self) -> int:
        """Steps the trial took (single-step: 1)."""
        return len(self.actions)


@dataclass(frozen=True)
class ArmScene:
    """What a recording needs of the arm (plain data, so the physics client can be closed)."""

    urdf_path: str
    joint_names: tuple[str, ...]
    home_xyz_m: np.ndarray
    target_xyz_m: np.ndarray
    home_joint_angles_rad: np.ndarray


@dataclass
class Session:
    """A finished (or interrupted) run."""

    scenario: Scenario
    seed: int
    action_names: tuple[str, ...]
    target_labels: tuple[str, ...]
    decoder: Decoder
    trials: list[TrialRecord] = field(default_factory=list)
    interrupted: bool = False
    stop_signal: int | None = None
    """The signal (SIGINT, SIGTERM) that stopped the run early, if one did."""
    arm_scene: ArmScene | None = None
    """What a recording needs of the arm; None without one (a replay)."""

    @property
    def success_rate(self) -> float:
        return float(np.mean([t.success for t in self.trials])) if self.trials else math.nan

    def summary_line(self) -> str:
        n, wins = len(self.trials), sum(t.success for t in self.trials)
        lapses = [t for t in self.trials if t.lapse]
        lapse_failures = sum(not t.success for t in lapses)
        failures = n - wins
        return (
            f"{self.scenario.name} seed {self.seed}: {wins}/{n} successful ({self.success_rate:.0%}); "
            f"{failures} failures, {lapse_failures} of them on lapsed trials; {len(lapses)} lapses; "
            f"{self.decoder.status()}"
        )
