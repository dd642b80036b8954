"""The trial protocol in simulated seconds: targets, event schedule, LED states, target order.

The two-target task follows the seed paper (Section II-B): the trial starts with a beep, the subject holds its
hand on a touchpad for 700-1200 ms, a *go* beep sounds and one target LED lights (A: red, left, food shown in the
gripper; B: green, right, wooden bead shown), the neural state is the firing rate over the 2 s after the go
cue, the decoded action moves the arm (~1 s), and on success the target LED blinks while the reward is given.
An inter-trial interval separates trials. All times are cumulative session seconds so that consecutive trials
form one continuous timeline (``next.trial_start_secs == previous.iti_end_secs``).

Target naming. Two targets: labels ``"A"``/``"B"``, action names ``"left"``/``"right"``; action 0 (left) reaches
A and action 1 (right) reaches B, so action index == target index. Center-out with N targets: labels
``"T0".."T{N-1}"``; target k lies at angle ``2*pi*k/N`` on a circle in the task plane, measured from the
subject's right (``"right"`` = 0 rad, ``"up"`` = pi/2); action k moves the arm in that same direction. With
that convention the two-target task is the N = 2 circle with A at pi (left) and B at 0 (right).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "TWO_TARGETS",
    "CenterOutEvents",
    "ProtocolConfig",
    "StepEvents",
    "TargetSpec",
    "TrialEvents",
    "balanced_target_order",
    "center_out_targets",
    "led_intervals",
    "led_is_on",
    "resolve_target_order",
    "schedule_trial",
]


@dataclass(frozen=True)
class TargetSpec:
    """One reach target of the task."""

    label: str
    """Target label: "A"/"B" for the two-target task, "T0".."T{N-1}" for center-out."""
    angle_rad: float
    """Direction of the target from the home position in the task plane, radians; 0 = subject's right, pi/2 = up."""
    action_name: str
    """Name of the action that reaches this target ("left"/"right"; center-out: "right", "up", ... or "deg045")."""
    led: str
    """Colour of the target's LED (A: "red", B: "green"; center-out targets: "yellow")."""
    reward_object: str
    """Object shown in the gripper on this target's trials (A: "food", B: "bead"; center-out: "food")."""


TWO_TARGETS: tuple[TargetSpec, ...] = (
    TargetSpec(label="A", angle_rad=math.pi, action_name="left", led="red", reward_object="food"),
    TargetSpec(label="B", angle_rad=0.0, action_name="right", led="green", reward_object="bead"),
)
"""The seed paper's targets: index 0 = A (left, red LED, food), index 1 = B (right, green LED, wooden bead)."""

_FOUR_DIRECTION_NAMES = ("right", "up", "left", "down")


def center_out_targets(n_targets: int = 4) -> tuple[TargetSpec, ...]:
    """N targets evenly spaced on a circle: target k = "Tk" at angle 2*pi*k/N (0 = right, counter-clockwise).

    Action names are "right", "up", "left", "down" for N = 4 and "deg000", "deg045", ... (rounded degrees)
    otherwise.
    """
    if n_targets < 2:
        raise ValueError(f"n_targets must be >= 2, got {n_targets}")
    specs = []
    for k in range(n_targets):
        angle = 2.0 * math.pi * k / n_targets
        name = _FOUR_DIRECTION_NAMES[k] if n_targets == 4 else f"deg{round(math.degrees(angle)):03d}"
        specs.append(TargetSpec(label=f"T{k}", angle_rad=angle, action_name=name, led="yellow", reward_object="food"))
    return tuple(specs)


@dataclass(frozen=True)
class ProtocolConfig:
    """Timing of one trial, after the seed paper's Section II-B. All durations are simulated time."""

    hold_min_ms: float = 700.0
    """Shortest touchpad hold before the go beep, ms. Default 700 ms (seed paper: "700 ~ 1200ms")."""
    hold_max_ms: float = 1200.0
    """Longest touchpad hold, ms; each trial's hold is drawn uniformly in [hold_min_ms, hold_max_ms].
    Default 1200 ms (seed paper)."""
    led_delay_ms: float = 0.0
    """Delay from the go beep to the target LED turning on, ms. Default 0 ms (the paper says the beep is
    "followed by" the LED without a number)."""
    window_secs: float = 2.0
    """Decode window after the go beep over which spikes are counted, s; the state is counts / window_secs.
    Default 2 s (seed paper, Section IV: "firing rates on a 2sec window following the go signal")."""
    motion_secs: float = 1.0
    """Duration of the arm's reach from home to the chosen target, s. Default 1 s (the paper gives none)."""
    reward_secs: float = 1.0
    """Outcome phase after the motion, s: on success the target LED blinks and the reward is given; on failure
    the LED is off. Default 1 s."""
    blink_hz: float = 4.0
    """LED blink frequency during a successful outcome phase, Hz (50 % duty, starting with "off"). Default 4 Hz."""
    iti_secs: float = 2.0
    """Inter-trial interval from the end of the outcome phase to the next trial's start beep, s. Default 2 s;
    the arm returns home during it."""

    def __post_init__(self) -> None:
        if not self.hold_min_ms >= 0.0:
            raise ValueError(f"hold_min_ms must be >= 0, got {self.hold_min_ms}")
        if not self.hold_max_ms >= self.hold_min_ms:
            raise ValueError(f"hold_max_ms must be >= hold_min_ms, got {self.hold_max_ms} < {self.hold_min_ms}")
        if not self.led_delay_ms >= 0.0:
            raise ValueError(f"led_delay_ms must be >= 0, got {self.led_delay_ms}")
        for name in ("window_secs", "motion_secs", "blink_hz"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.led_delay_ms / 1000.0 < self.window_secs:
            raise ValueError(f"led_delay_ms must be shorter than the window, got {self.led_delay_ms}")
        for name in ("reward_secs", "iti_secs"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class TrialEvents:
    """Event times of one single-step trial, cumulative session seconds (the whole schedule is known at the go
    cue because every phase after the hold has a fixed length)."""

    trial_start_secs: float
    """Start beep; the touchpad hold begins."""
    go_secs: float
    """Go beep: end of the hold, start of the decode window."""
    led_on_secs: float
    """Target LED on."""
    window_end_secs: float
    """End of the decode window; the decoder's action is applied and the arm starts moving."""
    motion_end_secs: float
    """Arm motion ends at the chosen target; the outcome (reward or not) is known."""
    led_off_secs: float
    """End of the outcome phase: LED off (after blinking on success)."""
    iti_end_secs: float
    """End of the inter-trial interval = the next trial's start beep."""

    @property
    def hold_secs(self) -> float:
        return self.go_secs - self.trial_start_secs

    @property
    def window_secs(self) -> float:
        return self.window_end_secs - self.go_secs

    @property
    def motion_start_secs(self) -> float:
        return self.window_end_secs

    @property
    def motion_secs(self) -> float:
        return self.motion_end_secs - self.window_end_secs

    @property
    def outcome_secs(self) -> float:
        """Time the reward is delivered (success) or withheld (failure): the end of the motion."""
        return self.motion_end_secs

    def as_dict(self) -> dict[str, float]:
        """Event name -> time, in time order (for logging markers on a timeline)."""
        return {
            "trial_start": self.trial_start_secs,
            "go": self.go_secs,
            "led_on": self.led_on_secs,
            "window_end": self.window_end_secs,
            "motion_end": self.motion_end_secs,
            "led_off": self.led_off_secs,
            "iti_end": self.iti_end_secs,
        }

    def led_intervals(self, *, success: bool, blink_hz: float) -> tuple[tuple[float, float], ...]:
        """The (on, off) intervals of this trial's target LED; see :func:`led_intervals`."""
        return led_intervals(
            led_on_secs=self.led_on_secs,
            outcome_secs=self.outcome_secs,
            led_off_secs=self.led_off_secs,
            success=success,
            blink_hz=blink_hz,
        )


def schedule_trial(config: ProtocolConfig, *, start_secs: float, rng: np.random.Generator) -> TrialEvents:
    """Schedule a single-step trial starting at session time ``start_secs``; the hold is drawn from ``rng``."""
    hold_secs = rng.uniform(config.hold_min_ms, config.hold_max_ms) / 1000.0
    go = start_secs + hold_secs
    window_end = go + config.window_secs
    motion_end = window_end + config.motion_secs
    led_off = motion_end + config.reward_secs
    return TrialEvents(
        trial_start_secs=start_secs,
        go_secs=go,
        led_on_secs=go + config.led_delay_ms / 1000.0,
        window_end_secs=window_end,
        motion_end_secs=motion_end,
        led_off_secs=led_off,
        iti_end_secs=led_off + config.iti_secs,
    )


@dataclass(frozen=True)
class StepEvents:
    """One step of a multi-step (center-out) trial, session seconds."""

    window_start_secs: float
    """Start of this step's decode window."""
    window_end_secs: float
    """End of the window: the action is applied and the arm starts its increment."""
    motion_end_secs: float
    """End of the arm's increment (= start of the next step's window)."""


@dataclass(frozen=True)
class CenterOutEvents:
    """Event times of a multi-step trial so far, session seconds. Fields after the steps are ``None`` until the
    trial has ended (reached or step limit)."""

    trial_start_secs: float
    """Start beep; the hold begins."""
    go_secs: float
    """Go beep: end of the hold, start of the first step's window."""
    led_on_secs: float
    """Target LED on."""
    steps: tuple[StepEvents, ...] = ()
    """The steps taken so far."""
    outcome_secs: float | None = None
    """End of the last step's motion: reward given or withheld."""
    led_off_secs: float | None = None
    """End of the outcome phase."""
    iti_end_secs: float | None = None
    """End of the inter-trial interval = the next trial's start beep."""

    @property
    def hold_secs(self) -> float:
        return self.go_secs - self.trial_start_secs


def led_intervals(
    *, led_on_secs: float, outcome_secs: float, led_off_secs: float, success: bool, blink_hz: float
) -> tuple[tuple[float, float], ...]:
    """(on, off) intervals of a target LED over one trial, session seconds.

    The LED is on from ``led_on_secs`` to the outcome. On success it then blinks at ``blink_hz`` (half period off,
    half period on, starting off so the blink is visible after the steady light) until ``led_off_secs``; on
    failure it goes off at the outcome.
    """
    intervals = [(led_on_secs, outcome_secs)]
    if success:
        half = 0.5 / blink_hz
        t = outcome_secs + half
        while t < led_off_secs - 1e-12:
            intervals.append((t, min(t + half, led_off_secs)))
            t += 2.0 * half
    return tuple(intervals)


def led_is_on(intervals: Sequence[tuple[float, float]], time_secs: float) -> bool:
    """Whether the LED is on at ``time_secs`` given its (on, off) intervals (on-time inclusive, off exclusive)."""
    return any(on <= time_secs < off for on, off in intervals)


def balanced_target_order(n_trials: int, n_targets: int, rng: np.random.Generator) -> np.ndarray:
    """A shuffled target order with each target ``n_trials // n_targets`` times; the remainder goes to the first
    targets (53 trials over A/B -> 27 A and 26 B, as in the seed paper's experiment 2)."""
    if n_trials < 1:
        raise ValueError(f"n_trials must be >= 1, got {n_trials}")
    if n_targets < 1:
        raise ValueError(f"n_targets must be >= 1, got {n_targets}")
    counts = [n_trials // n_targets + (1 if k < n_trials % n_targets else 0) for k in range(n_targets)]
    order = np.repeat(np.arange(n_targets, dtype=np.int64), counts)
    return rng.permutation(order)


def resolve_target_order(targets: Sequence[str | int], labels: Sequence[str]) -> np.ndarray:
    """Turn a sequence of target labels or indices into target indices; ValueError names a bad entry."""
    if len(targets) == 0:
        raise ValueError("targets must not be empty")
    index = {label: k for k, label in enumerate(labels)}
    out = np.empty(len(targets), dtype=np.int64)
    for i, target in enumerate(targets):
        if isinstance(target, str):
            if target not in index:
                raise ValueError(f"targets[{i}] = {target!r} is not one of {tuple(labels)}")
            out[i] = index[target]
        elif isinstance(target, (int, np.integer)) and not isinstance(target, bool):
            if not 0 <= int(target) < len(labels):
                raise ValueError(f"targets[{i}] = {target} is out of range for {len(labels)} targets")
            out[i] = int(target)
        else:
            raise ValueError(f"targets[{i}] = {target!r} is neither a label nor an index")
    return out
