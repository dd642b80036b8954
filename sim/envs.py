"""Gymnasium environments of the RLBMI task: the seed paper's two-target reach and a multi-step center-out task.

Sessions and episodes. One episode is one trial. ``reset(seed=...)`` starts a new *session*: a new subject (tuning,
lapse chain, co-adaptation, drift all fresh) drawn from the seed, a new target order and a session clock at 0.
``reset()`` without a seed goes on to the next trial of the same session: the subject's gain, lapse state,
drifted baselines and the clock persist. The first ``reset()`` of an env always starts a session. Passing
``options={"new_session": True}`` (or a new "targets"/"n_trials") also starts one, drawn from the env's generator.

All randomness comes from ``self.np_random``: a session spawns independent generators for the subject, the target
order and the protocol (holds) from it, so the same seed gives the same session bit for bit.

Reset options (all optional):

- ``"targets"``: the session's target order, labels or indices (starts a new session);
- ``"n_trials"``: a balanced seeded shuffle of this many trials (starts a new session);
- ``"new_session"``: bool, start a new session without reseeding;
- ``"target"``: this trial's target (label or index) instead of the order's;
- ``"lapse_kind"``: force this trial's lapse: "none", "wrong_target" or "baseline".

When the planned order (constructor or options) runs out, or none was given, the session goes on in balanced
shuffled blocks of 10 trials per target.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.arm import Arm, ArmConfig
from sim.protocol import (
    TWO_TARGETS,
    CenterOutEvents,
    ProtocolConfig,
    StepEvents,
    TargetSpec,
    balanced_target_order,
    center_out_targets,
    led_intervals,
    resolve_target_order,
    schedule_trial,
)
from sim.subject import LAPSE_KINDS, Subject, SubjectConfig, SubjectTrial

__all__ = ["CENTER_OUT_ID", "TWO_TARGET_ID", "CenterOutConfig", "CenterOutEnv", "TwoTargetEnv"]

TWO_TARGET_ID = "rlbmi/TwoTarget-v0"
CENTER_OUT_ID = "rlbmi/CenterOut-v0"

_BLOCK_TRIALS_PER_TARGET = 10
_RESET_OPTIONS = frozenset({"targets", "n_trials", "new_session", "target", "lapse_kind"})


def _valid_action(space: spaces.Discrete, action: Any) -> bool:
    """``space.contains(action)``, with a fast path for a plain ``int`` (what the decoders return): gymnasium's
    check builds ``np.iinfo`` and a NumPy scalar on every call, a tenth of a two-target step. Anything else (a
    NumPy integer, a bool, a float...) gets gymnasium's own verdict."""
    if type(action) is int:
        start = int(space.start)
        return start <= action < start + int(space.n)
    return bool(space.contains(action))


class _TargetSchedule:
    """The session's target order: the planned part, then balanced shuffled blocks drawn as needed."""

    def __init__(self, planned: np.ndarray | None, n_targets: int, rng: np.random.Generator) -> None:
        self._rng = rng
        self._n_targets = n_targets
        self.planned = planned
        self._order = planned.copy() if planned is not None else np.empty(0, dtype=np.int64)

    def __getitem__(self, trial: int) -> int:
        while trial >= self._order.size:
            block = balanced_target_order(_BLOCK_TRIALS_PER_TARGET * self._n_targets, self._n_targets, self._rng)
            self._order = np.concatenate([self._order, block])
        return int(self._order[trial])


class _RLBMIEnv(gym.Env[np.ndarray, np.int64]):
    """Shared session handling of the two environments."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention

    def _init_common(
        self,
        subject: SubjectConfig | None,
        protocol: ProtocolConfig | None,
        specs: tuple[TargetSpec, ...],
        targets: Sequence[str | int] | None,
        n_trials: int | None,
        render_mode: str | None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (the app renders with Rerun), got {render_mode!r}")
        self.render_mode = None
        if subject is not None and not isinstance(subject, SubjectConfig):
            raise ValueError(f"subject must be a SubjectConfig, got {type(subject).__name__}")
        if protocol is not None and not isinstance(protocol, ProtocolConfig):
            raise ValueError(f"protocol must be a ProtocolConfig, got {type(protocol).__name__}")
        if targets is not None and n_trials is not None:
            raise ValueError("give either targets or n_trials, not both")
        self.subject_config = subject if subject is not None else SubjectConfig()
        self.protocol_config = protocol if protocol is not None else ProtocolConfig()
        self.target_specs = specs
        self.target_labels: tuple[str, ...] = tuple(s.label for s in specs)
        self.action_names: tuple[str, ...] = tuple(s.action_name for s in specs)
        self._planned = self._plan(targets, n_trials)
        pop = self.subject_config.population
        self.observation_space = spaces.Box(low=0.0, high=pop.max_rate_hz, shape=(pop.n_neurons,), dtype=np.float64)
        self.action_space = spaces.Discrete(len(specs))
        self.subject: Subject | None = None
        """The current session's subject (ground truth for analysis); None before the first reset."""
        self._schedule: _TargetSchedule | None = None
        self._protocol_rng: np.random.Generator | None = None
        self._clock_secs = 0.0
        self._arm: Arm | None = None

    def _plan(self, targets: Sequence[str | int] | None, n_trials: int | None) -> np.ndarray | int | None:
        if targets is not None:
            return resolve_target_order(targets, self.target_labels)
        if n_trials is not None:
            if not (isinstance(n_trials, (int, np.integer)) and n_trials >= 1):
                raise ValueError(f"n_trials must be an integer >= 1, got {n_trials!r}")
            return int(n_trials)
        return None

    @property
    def arm(self) -> Arm:
        """The PyBullet arm (URDF path, joint names and limits, target positions)."""
        if self._arm is None:
            raise RuntimeError("the environment is closed")
        return self._arm

    @property
    def session_order(self) -> tuple[str, ...] | None:
        """The planned target labels of the current session (None when it runs on balanced blocks only)."""
        if self._schedule is None or self._schedule.planned is None:
            return None
        return tuple(self.target_labels[k] for k in self._schedule.planned)

    def _begin(self, seed: int | None, options: Mapping[str, Any] | None) -> tuple[SubjectTrial, dict[str, Any]]:
        """Reset bookkeeping shared by both envs: maybe a new session, then the next trial's subject side."""
        # Validate everything before touching the generator or the session, so a bad call changes nothing.
        options = dict(options or {})
        unknown = set(options) - _RESET_OPTIONS
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; expected some of {sorted(_RESET_OPTIONS)}")
        if self._arm is None:
            raise RuntimeError("the environment is closed")
        if "targets" in options and "n_trials" in options:
            raise ValueError("give either targets or n_trials, not both")
        replan = "targets" in options or "n_trials" in options
        planned = self._plan(options.get("targets"), options.get("n_trials")) if replan else self._planned
        forced_target = None
        if "target" in options:
            forced_target = int(resolve_target_order([options["target"]], self.target_labels)[0])
        lapse_kind = options.get("lapse_kind")
        if lapse_kind is not None and lapse_kind not in LAPSE_KINDS:
            raise ValueError(f"lapse_kind must be one of {LAPSE_KINDS}, got {lapse_kind!r}")

        super().reset(seed=seed)
        new_session = seed is not None or self.subject is None or bool(options.get("new_session", False)) or replan
        if new_session:
            subject_rng, order_rng, protocol_rng = self.np_random.spawn(3)
            self.subject = Subject(
                self.subject_config, target_angles_rad=[s.angle_rad for s in self.target_specs], rng=subject_rng
            )
            if isinstance(planned, int):
                planned = balanced_target_order(planned, len(self.target_specs), order_rng)
            self._schedule = _TargetSchedule(planned, len(self.target_specs), order_rng)
            self._protocol_rng = protocol_rng
            self._clock_secs = 0.0
        else:
            self._abandon_pending()
        assert self.subject is not None and self._schedule is not None
        # The order advances even when a trial's target is forced, so the planned trials keep their places.
        scheduled = self._schedule[self.subject.trial_index + 1]
        target = scheduled if forced_target is None else forced_target
        trial = self.subject.begin_trial(target, lapse_kind=lapse_kind)
        spec = self.target_specs[target]
        info = {
            "trial": trial.index,
            "target": spec.label,
            "target_index": trial.target,
            "lapse": trial.lapse,
            "lapse_kind": trial.lapse_kind,
            "intended_target": None if trial.intended_target is None else self.target_labels[trial.intended_target],
            "gain": trial.gain,
            "led": spec.led,
            "reward_object": spec.reward_object,
        }
        return trial, info

    def _abandon_pending(self) -> None:
        """Called when reset() comes before the trial ended; the subject gets no feedback for it."""

    def _take_arm(self, shared: Arm | None, angles: Sequence[float]) -> Arm:
        """``shared`` (checked against this env's arm settings and targets) or a new arm this env owns."""
        self._owns_arm = shared is None
        if shared is None:
            return Arm(self.arm_config, target_angles_rad=angles)
        if not isinstance(shared, Arm) or shared.closed:
            raise ValueError("shared_arm must be an open sim.Arm")
        if shared.config != self.arm_config or not np.allclose(shared.target_angles_rad, angles, rtol=0.0, atol=0.0):
            raise ValueError("shared_arm was built with other settings or targets than this environment's")
        return shared

    def close(self) -> None:
        """Release the arm (a ``shared_arm`` stays open: its owner closes it)."""
        if self._arm is not None:
            if getattr(self, "_owns_arm", True):
                self._arm.close()
            self._arm = None


class TwoTargetEnv(_RLBMIEnv):
    """The seed paper's two-target task, one trial per episode.

    Observation: the neural state, firing rates (Hz, float64, not normalized) of ``n_neurons`` channels over the
    2 s window after the go cue. Actions: ``Discrete(2)``, 0 = "left" (reaches A), 1 = "right" (reaches B).
    Reward: +1 if the arm's final end effector is within ArmConfig.success_tolerance_m of the assigned target,
    else -1 (seed paper, Section IV). ``step`` always terminates; its observation is the decoded state again (the
    trial has no further window).

    ``info`` after reset: trial (0-based index in the session), target ("A"/"B"), target_index, lapse,
    lapse_kind ("none"/"wrong_target"/"baseline"), intended_target (label the state is tuned to, None for a
    baseline lapse), gain (co-adaptation), led ("red"/"green"), reward_object ("food"/"bead"), events
    (:class:`~sim.protocol.TrialEvents`, session seconds). After step, also: action, action_name, reached_target
    (label of the target the arm went to), success, final_error_m, trajectory (:class:`~sim.arm.ArmTrajectory`,
    start_secs = motion start), led_intervals ((on, off) pairs of the target LED). lapse, lapse_kind,
    intended_target and gain are ground truth for analysis: they never enter the observation.

    Args:
        subject: the subject's parameters.
        protocol: trial timing.
        arm: workspace.
        targets: the planned target order of every session (labels "A"/"B" or indices).
        n_trials: instead, a balanced seeded shuffle of this many trials per session.
        shared_arm: an arm already built for this task's targets (``arm`` settings), used instead of building
            one (a PyBullet client, the URDF, IK: most of an env's set-up) and left open by ``close``; the
            motions are the same (they depend only on the settings: ``Arm.plan_motion``). Without it, the env
            builds its own arm, computes the two reaches and releases the arm's physics client
            (``Arm.release_physics``, ~30 MB): ``arm`` then answers those two reaches only.
    """

    def __init__(
        self,
        subject: SubjectConfig | None = None,
        *,
        protocol: ProtocolConfig | None = None,
        arm: ArmConfig | None = None,
        targets: Sequence[str | int] | None = None,
        n_trials: int | None = None,
        render_mode: str | None = None,
        shared_arm: Arm | None = None,
    ) -> None:
        self._init_common(subject, protocol, TWO_TARGETS, targets, n_trials, render_mode)
        self.arm_config = arm if arm is not None else (shared_arm.config if shared_arm is not None else ArmConfig())
        self._arm = self._take_arm(shared_arm, [s.angle_rad for s in TWO_TARGETS])
        reaches = []
        for k, spec in enumerate(TWO_TARGETS):
            # Warm the motion cache now so every trial costs the same, and refuse an unreachable workspace.
            reach = self._arm.reach(k, duration_secs=self.protocol_config.motion_secs)
            error = reach.final_error_m()
            if error > self.arm_config.success_tolerance_m:
                raise ValueError(f"target {spec.label} at {reach.goal_xyz_m} is out of reach (error {error:.4f} m)")
            reaches.append(reach)
        # The arm's one reach per action (cached, read-only) and where each ends from each target: fixed by the arm's
        # settings, so a step looks them up instead of asking the arm and taking a norm every trial.
        self._reaches = tuple(reaches)
        self._final_errors = tuple(
            tuple(float(np.linalg.norm(reach.ee_xyz_m[-1] - self._arm.target_xyz_m[t])) for t in range(len(reaches)))
            for reach in reaches
        )
        if shared_arm is None:  # its own arm: the two reaches are all it plays, the physics client can go
            self._arm.release_physics()
        self._pending: tuple[SubjectTrial, Any, np.ndarray, dict[str, Any]] | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        trial, info = self._begin(seed, options)
        assert self.subject is not None and self._protocol_rng is not None
        protocol = self.protocol_config
        events = schedule_trial(protocol, start_secs=self._clock_secs, rng=self._protocol_rng)
        self._clock_secs = events.iti_end_secs
        state = self.subject.trial_rates_hz(trial, window_secs=protocol.window_secs)
        info["events"] = events
        self._pending = (trial, events, state, info)
        return state.copy(), dict(info)

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._pending is None:
            raise RuntimeError("call reset() before step(); each episode is one trial")
        if not _valid_action(self.action_space, action):
            raise ValueError(f"action must be 0 (left) or 1 (right), got {action!r}")
        trial, events, state, reset_info = self._pending
        self._pending = None
        assert self.subject is not None
        if self._arm is None:
            raise RuntimeError("the environment is closed")
        chosen = int(action)
        trajectory = self._reaches[chosen].at(events.motion_start_secs)
        error = self._final_errors[chosen][trial.target]
        success = error <= self.arm_config.success_tolerance_m
        self.subject.feedback(success)
        info = dict(reset_info)
        info.update(
            action=chosen,
            action_name=self.action_names[chosen],
            reached_target=self.target_labels[chosen],
            success=success,
            final_error_m=error,
            trajectory=trajectory,
            led_intervals=events.led_intervals(success=success, blink_hz=self.protocol_config.blink_hz),
        )
        return state.copy(), 1.0 if success else -1.0, True, False, info


@dataclass(frozen=True)
class CenterOutConfig:
    """The multi-step center-out task (targets on a circle of radius ArmConfig.target_distance_m)."""

    n_targets: int = 4
    """Number of targets and of action directions, >= 2; target k at angle 2*pi*k/N. Default 4."""
    step_m: float = 0.05
    """Length of the end effector's move per action, m, > 0. Default 5 cm: 5 straight steps to a 0.25 m target."""
    target_radius_m: float = 0.025
    """The target is reached when the end effector is within this distance of it, m, > 0. Default 2.5 cm (half a
    step, so a straight path lands inside it)."""
    max_steps: int = 15
    """Steps after which the trial is truncated, >= 1. Default 15 (three times the straight path)."""
    step_reward: float = 0.0
    """Reward of a step that neither reaches the target nor hits the step limit. Default 0."""
    step_window_secs: float = 0.5
    """Spike-count window of each step's neural state, s, > 0. Default 0.5 s (our choice; the paper's 2 s window
    is for single-step trials)."""
    step_motion_secs: float = 0.25
    """Duration of each step's arm motion, s, > 0. Default 0.25 s."""
    frames_per_step: int = 5
    """Frames of each step's motion, both ends included, >= 2. Default 5."""
    ik_repeats: int = 3
    """IK repetitions per frame of a step, >= 1. Default 3."""
    workspace_radius_m: float = 0.375
    """Moves are clipped to a disk of this radius around home in the task plane, m; keeps the arm reachable.
    Must exceed the target distance. Default 0.375 m (1.5 x the default target distance)."""

    def __post_init__(self) -> None:
        if not self.n_targets >= 2:
            raise ValueError(f"n_targets must be >= 2, got {self.n_targets}")
        for name in ("step_m", "target_radius_m", "step_window_secs", "step_motion_secs", "workspace_radius_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.max_steps >= 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if not self.frames_per_step >= 2:
            raise ValueError(f"frames_per_step must be >= 2, got {self.frames_per_step}")
        if not self.ik_repeats >= 1:
            raise ValueError(f"ik_repeats must be >= 1, got {self.ik_repeats}")
        if not math.isfinite(self.step_reward):
            raise ValueError(f"step_reward must be finite, got {self.step_reward}")


class CenterOutEnv(_RLBMIEnv):
    """Multi-step center-out reaching, one trial per episode.

    At each step the decoder picks one of N directions (action k = angle 2*pi*k/N, 0 = right, counter-clockwise in
    the task plane); the end effector moves ``step_m`` that way (clipped to the workspace disk), by IK over a few
    frames. The observation is a new neural state per step, counted over ``step_window_secs``, cosine-tuned to the
    direction from the current end effector to the intended target (a wrong target on a "wrong_target" lapse,
    untuned on a "baseline" lapse; lapses are decided per trial). The trial terminates with reward +1 when the end
    effector is within ``target_radius_m`` of the target, or is truncated after ``max_steps`` with reward -1 on
    that step; other steps give ``step_reward`` (0). The observation returned with the final step is the state of
    the window that would follow (usable for bootstrapping a truncated trial).

    ``info`` after reset: trial, target ("T0"...), target_index, lapse, lapse_kind, intended_target, gain, led,
    reward_object, events (:class:`~sim.protocol.CenterOutEvents`, steps so far), step (0), ee_xyz_m,
    distance_m. After each step also: action, action_name, trajectory (this step's motion, start_secs = its
    window's end), step_events (:class:`~sim.protocol.StepEvents`); on the final step success, led_intervals and
    the completed events (outcome, LED off, ITI end).

    Args:
        subject: the subject's parameters.
        task: step length, reach radius, step limit, per-step timing.
        protocol: hold, outcome and ITI timing (its window_secs/motion_secs are the two-target task's; steps use
            task.step_window_secs/step_motion_secs).
        arm: workspace (target_distance_m is the circle's radius).
        targets: the planned target order of every session (labels "T0".. or indices).
        n_trials: instead, a balanced seeded shuffle of this many trials per session.
        shared_arm: an arm already built for these targets, as for :class:`TwoTargetEnv`.
    """

    def __init__(
        self,
        subject: SubjectConfig | None = None,
        *,
        task: CenterOutConfig | None = None,
        protocol: ProtocolConfig | None = None,
        arm: ArmConfig | None = None,
        targets: Sequence[str | int] | None = None,
        n_trials: int | None = None,
        render_mode: str | None = None,
        shared_arm: Arm | None = None,
    ) -> None:
        self.task_config = task if task is not None else CenterOutConfig()
        specs = center_out_targets(self.task_config.n_targets)
        self._init_common(subject, protocol, specs, targets, n_trials, render_mode)
        self.arm_config = arm if arm is not None else (shared_arm.config if shared_arm is not None else ArmConfig())
        if not self.task_config.workspace_radius_m > self.arm_config.target_distance_m:
            raise ValueError(
                f"workspace_radius_m ({self.task_config.workspace_radius_m}) must exceed the target distance "
                f"({self.arm_config.target_distance_m})"
            )
        self._arm = self._take_arm(shared_arm, [s.angle_rad for s in specs])
        self._directions = np.stack([Arm.direction_xyz(s.angle_rad) for s in specs])
        self._trial: SubjectTrial | None = None
        self._events: CenterOutEvents | None = None
        self._base_info: dict[str, Any] = {}
        self._joints = self._arm.home_joint_angles_rad
        self._cmd_xyz = self._arm.home_xyz_m.copy()
        self._ee_xyz = self._arm.home_xyz_m.copy()
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        trial, info = self._begin(seed, options)
        assert self._protocol_rng is not None
        protocol = self.protocol_config
        hold_secs = self._protocol_rng.uniform(protocol.hold_min_ms, protocol.hold_max_ms) / 1000.0
        go = self._clock_secs + hold_secs
        self._events = CenterOutEvents(
            trial_start_secs=self._clock_secs, go_secs=go, led_on_secs=go + protocol.led_delay_ms / 1000.0
        )
        arm = self.arm
        # The arm is back home after the inter-trial interval.
        self._joints = arm.home_joint_angles_rad
        self._cmd_xyz = arm.home_xyz_m.copy()
        self._ee_xyz = arm.home_xyz_m.copy()
        self._steps = 0
        self._trial = trial
        self._base_info = info
        state = self._sample_state()
        return state, self._info(events=self._events)

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._trial is None or self._events is None:
            raise RuntimeError("call reset() before step(); each episode is one trial")
        if not _valid_action(self.action_space, action):
            raise ValueError(f"action must be in [0, {self.task_config.n_targets}), got {action!r}")
        task, arm, trial = self.task_config, self.arm, self._trial
        chosen = int(action)
        goal = self._cmd_xyz + task.step_m * self._directions[chosen]
        plane = arm.plane_coordinates(goal)
        radius = float(np.hypot(*plane))
        if radius > task.workspace_radius_m:
            goal = arm.home_xyz_m + (goal - arm.home_xyz_m) * (task.workspace_radius_m / radius)
        self._cmd_xyz = goal
        window_start = self._events.go_secs if not self._events.steps else self._events.steps[-1].motion_end_secs
        window_end = window_start + task.step_window_secs
        step_events = StepEvents(
            window_start_secs=window_start,
            window_end_secs=window_end,
            motion_end_secs=window_end + task.step_motion_secs,
        )
        trajectory = arm.plan_motion(
            goal,
            duration_secs=task.step_motion_secs,
            n_frames=task.frames_per_step,
            start_joint_angles_rad=self._joints,
            ik_repeats=task.ik_repeats,
        ).at(window_end)
        self._joints = trajectory.joint_angles_rad[-1]
        self._ee_xyz = trajectory.ee_xyz_m[-1].copy()
        self._steps += 1
        distance = float(np.linalg.norm(self._ee_xyz - arm.target_xyz_m[trial.target]))
        reached = distance <= task.target_radius_m
        truncated = not reached and self._steps >= task.max_steps
        events = replace(self._events, steps=(*self._events.steps, step_events))
        extra: dict[str, Any] = {
            "action": chosen,
            "action_name": self.action_names[chosen],
            "trajectory": trajectory,
            "step_events": step_events,
        }
        if reached or truncated:
            protocol = self.protocol_config
            outcome = step_events.motion_end_secs
            led_off = outcome + protocol.reward_secs
            events = replace(
                events, outcome_secs=outcome, led_off_secs=led_off, iti_end_secs=led_off + protocol.iti_secs
            )
            assert self.subject is not None and events.iti_end_secs is not None
            self.subject.feedback(reached)
            self._clock_secs = events.iti_end_secs
            extra["success"] = reached
            extra["led_intervals"] = led_intervals(
                led_on_secs=events.led_on_secs,
                outcome_secs=outcome,
                led_off_secs=led_off,
                success=reached,
                blink_hz=protocol.blink_hz,
            )
        self._events = events
        state = self._sample_state()
        info = self._info(events=events, **extra)
        if reached or truncated:
            self._trial = None
            self._events = None
        reward = 1.0 if reached else (-1.0 if truncated else task.step_reward)
        return state, float(reward), reached, truncated, info

    def _sample_state(self) -> np.ndarray:
        assert self.subject is not None and self._trial is not None
        intended = self._trial.intended_target
        if intended is None:
            direction = self._trial.intended_direction_rad  # None: untuned; else a disengaged subject's direction
        else:
            direction = Arm.plane_angle(self._ee_xyz, self.arm.target_xyz_m[intended])
        return self.subject.sample_rates_hz(direction, window_secs=self.task_config.step_window_secs)

    def _info(self, **extra: Any) -> dict[str, Any]:
        assert self._trial is not None
        info = dict(self._base_info)
        info["step"] = self._steps
        info["ee_xyz_m"] = self._ee_xyz.copy()
        info["distance_m"] = float(np.linalg.norm(self._ee_xyz - self.arm.target_xyz_m[self._trial.target]))
        info.update(extra)
        return info

    def _abandon_pending(self) -> None:
        if self._events is not None:
            last = self._events.steps[-1].motion_end_secs if self._events.steps else self._events.go_secs
            self._clock_secs = last + self.protocol_config.reward_secs + self.protocol_config.iti_secs
        self._trial = None
        self._events = None
