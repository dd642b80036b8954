"""Simulated subject, trial protocol, PyBullet arm and Gymnasium environments of the RLBMI workbench.

``sim`` knows nothing of the decoder, the app or Rerun. Importing it registers the environments.

Subject (:mod:`sim.subject`)
    :class:`SubjectConfig` groups one frozen dataclass per concern: :class:`PopulationConfig` (n_neurons,
    baseline/depth rates in Hz, untuned and silent shares, Fano factor), :class:`CoadaptationConfig` (gain growth
    with rewards, fading after failure runs), :class:`LapseConfig` (stationary lapse rate, mean lapse run length,
    wrong-target vs baseline share, engaged_from_start), :class:`DriftConfig` (baseline drift, Hz per trial) and
    :class:`ReorganizationConfig` (drop / permute / appear at one trial). :class:`Subject` runs it:
    ``begin_trial(target) -> SubjectTrial``, ``sample_rates_hz(direction_rad, window_secs=...)``,
    ``feedback(success)``.
Protocol (:mod:`sim.protocol`)
    :class:`ProtocolConfig` (hold 700-1200 ms, 2 s window, 1 s motion, outcome, ITI), :func:`schedule_trial` ->
    :class:`TrialEvents` (session seconds), :data:`TWO_TARGETS` (A = left/red/food, B = right/green/bead),
    :func:`center_out_targets`, :func:`led_intervals`, :func:`balanced_target_order`.
Arm (:mod:`sim.arm`)
    :class:`Arm` (KUKA iiwa, DIRECT BulletClient, cached minimum-jerk reaches by position-only IK) ->
    :class:`ArmTrajectory` (times, joint angles, link poses, end effector); :class:`ArmConfig`.
Environments (:mod:`sim.envs`)
    ``"rlbmi/TwoTarget-v0"`` -> :class:`TwoTargetEnv`, ``"rlbmi/CenterOut-v0"`` -> :class:`CenterOutEnv`
    (:class:`CenterOutConfig`). One trial per episode; ``reset(seed=...)`` starts a new session, ``reset()`` the
    next trial of the same session.
"""

from __future__ import annotations

import gymnasium

from sim.arm import KUKA_URDF, Arm, ArmConfig, ArmTrajectory, minimum_jerk
from sim.envs import CENTER_OUT_ID, TWO_TARGET_ID, CenterOutConfig, CenterOutEnv, TwoTargetEnv
from sim.protocol import (
    TWO_TARGETS,
    CenterOutEvents,
    ProtocolConfig,
    StepEvents,
    TargetSpec,
    TrialEvents,
    balanced_target_order,
    center_out_targets,
    led_intervals,
    led_is_on,
    schedule_trial,
)
from sim.subject import (
    LAPSE_KINDS,
    CoadaptationConfig,
    DriftConfig,
    LapseConfig,
    PopulationConfig,
    Reorganization,
    ReorganizationConfig,
    Subject,
    SubjectConfig,
    SubjectTrial,
)

__all__ = [
    "CENTER_OUT_ID",
    "KUKA_URDF",
    "LAPSE_KINDS",
    "TWO_TARGETS",
    "TWO_TARGET_ID",
    "Arm",
    "ArmConfig",
    "ArmTrajectory",
    "CenterOutConfig",
    "CenterOutEnv",
    "CenterOutEvents",
    "CoadaptationConfig",
    "DriftConfig",
    "LapseConfig",
    "PopulationConfig",
    "ProtocolConfig",
    "Reorganization",
    "ReorganizationConfig",
    "StepEvents",
    "Subject",
    "SubjectConfig",
    "SubjectTrial",
    "TargetSpec",
    "TrialEvents",
    "TwoTargetEnv",
    "balanced_target_order",
    "center_out_targets",
    "led_intervals",
    "led_is_on",
    "minimum_jerk",
    "schedule_trial",
]


def _register() -> None:
    # Guarded: re-registering makes gymnasium warn, and the test suite turns warnings into errors.
    for env_id, entry_point in ((TWO_TARGET_ID, "sim.envs:TwoTargetEnv"), (CENTER_OUT_ID, "sim.envs:CenterOutEnv")):
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)


_register()
