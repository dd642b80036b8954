"""The closed loop: a simulated subject's environment and a Q-KTD decoder, trial by trial.

Each trial: the environment produces the subject's neural state, the decoder picks an action from its Q values
(eq. (3)), the arm moves, the reward (+1 reached the assigned target, -1 otherwise) updates the decoder (eq. (3)
for the single-step two-target task, eq. (2) for multi-step center-out) and the subject (co-adaptation). The loop
knows nothing of Rerun: a caller observes each trial through ``on_trial``.

Trials are numbered from 1 in every output (the paper's Fig. 2 axis).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from app.scenarios import Scenario
from decoder import QKTD
from sim import CenterOutConfig, CenterOutEnv, TwoTargetEnv

NO_GROUND_TRUTH = ""
"""``lapse_kind`` of a trial whose lapse is unknown (a real recording): the table leaves its lapse cells empty."""

# Independent streams of one session seed: the environment (subject, holds), the target order, the decoder.
_STREAM_TARGETS, _STREAM_DECODER = 1, 2


def derived_seed(seed: int, stream: int) -> int:
    """A seed for one stream of a session, independent of the others (numpy SeedSequence)."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0])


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
    n_centers: int
    """Decoder's dictionary size after the update."""
    lapse: bool
    """Ground truth: the subject was distracted (never seen by the decoder)."""
    lapse_kind: str
    """Ground truth: "none", "wrong_target" or "baseline"."""
    states: np.ndarray
    """(steps, d) neural states decoded in the trial (single-step: one)."""
    actions: np.ndarray
    """(steps,) actions taken."""
    td_errors: np.ndarray
    """(steps,) TD errors."""
    infos: list[dict[str, Any]] = field(repr=False, default_factory=list)
    """The environment's info after each step (events, arm trajectory, LEDs)."""

    @property
    def state(self) -> np.ndarray:
        """The trial's (first) decoded state: the point the paper's Fig. 3 draws."""
        return self.states[0]

    @property
    def steps(self) -> int:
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
    decoder: QKTD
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
            f"{self.decoder.n_centers} centres, kernel size {self.decoder.kernel_size_:.3g}"
        )


def make_env(scenario: Scenario, target_order: np.ndarray) -> TwoTargetEnv | CenterOutEnv:
    if scenario.task == "two-target":
        return TwoTargetEnv(scenario.subject, targets=[int(k) for k in target_order])
    if scenario.task == "center-out":
        task = CenterOutConfig(n_targets=scenario.n_targets, max_steps=scenario.max_steps)
        return CenterOutEnv(scenario.subject, task=task, targets=[int(k) for k in target_order])
    raise ValueError(f"unknown task {scenario.task!r}")


def target_order(scenario: Scenario, seed: int) -> np.ndarray:
    """The session's targets: the scenario's counts per target (or a balanced split), shuffled with the seed."""
    if scenario.target_counts is not None:
        counts = np.asarray(scenario.target_counts)
    else:
        counts = np.full(scenario.n_targets, scenario.n_trials // scenario.n_targets)
        counts[: scenario.n_trials % scenario.n_targets] += 1
    order = np.repeat(np.arange(len(counts)), counts)
    return np.random.default_rng(derived_seed(seed, _STREAM_TARGETS)).permutation(order)


def make_decoder(scenario: Scenario, seed: int, n_actions: int) -> QKTD:
    settings = dict(scenario.decoder)
    settings.setdefault("seed", derived_seed(seed, _STREAM_DECODER))
    return QKTD(n_actions=n_actions, **settings)


def trials(
    scenario: Scenario, seed: int, *, decoder: QKTD | None = None
) -> Iterator[tuple[TrialRecord, QKTD, Session]]:
    """Run the closed loop, yielding each trial as soon as the decoder has learned from it.

    The generator form lets a caller stop between trials (an interrupt) with every finished trial intact.
    """
    order = target_order(scenario, seed)
    env = make_env(scenario, order)
    try:
        names = tuple(env.action_names)
        dec = decoder if decoder is not None else make_decoder(scenario, seed, len(names))
        session = Session(scenario, seed, names, tuple(env.target_labels), dec, arm_scene=_arm_scene(env))
        for number in range(1, scenario.n_trials + 1):
            record = _run_trial(env, dec, number, seeded=seed if number == 1 else None)
            session.trials.append(record)
            yield record, dec, session
    finally:
        env.close()


def _arm_scene(env: TwoTargetEnv | CenterOutEnv) -> ArmScene:
    arm = env.arm
    return ArmScene(
        urdf_path=arm.urdf_path,
        joint_names=tuple(arm.joint_names),
        home_xyz_m=np.asarray(arm.home_xyz_m).copy(),
        target_xyz_m=np.asarray(arm.target_xyz_m).copy(),
        home_joint_angles_rad=np.asarray(arm.home_joint_angles_rad).copy(),
    )


def _run_trial(env: TwoTargetEnv | CenterOutEnv, dec: QKTD, number: int, *, seeded: int | None) -> TrialRecord:
    state, info = env.reset(seed=seeded)
    states, actions, td_errors, infos = [], [], [], []
    q0 = dec.q_of(state)  # the decoded state's Q values, before the update (Fig. 2); act reuses the sum
    while True:
        action = dec.act(state)
        next_state, reward, terminated, truncated, step_info = env.step(action)
        done = terminated or truncated
        if isinstance(env, TwoTargetEnv):
            td = dec.update(state, action, reward)  # eq. (3): a single-step trial
        else:
            # eq. (2); a truncated trial bootstraps on the state it stopped at, a reached target is terminal.
            td = dec.learn_step(state, action, reward, next_state=None if terminated else next_state, terminal=done)
        states.append(state)
        actions.append(action)
        td_errors.append(td)
        infos.append(step_info)
        if done:
            break
        state = next_state
    return TrialRecord(
        trial=number,
        target=int(info["target_index"]),
        action=int(actions[0]),
        reward=float(reward),
        success=bool(step_info["success"]),
        td_error=float(td_errors[-1]),
        q=q0,
        kernel_size=dec.kernel_size_,
        n_centers=dec.n_centers,
        lapse=bool(info["lapse"]),
        lapse_kind=str(info["lapse_kind"]),
        states=np.stack(states),
        actions=np.asarray(actions),
        td_errors=np.asarray(td_errors),
        infos=infos,
    )


def run_session(
    scenario: Scenario,
    *,
    seed: int,
    on_trial: Callable[[TrialRecord, QKTD, Session], None] | None = None,
) -> Session:
    """Run a whole scenario; ``on_trial`` sees every trial (and the decoder after its update) as it ends."""
    session = None
    for record, dec, session in trials(scenario, seed):
        if on_trial is not None:
            on_trial(record, dec, session)
    assert session is not None
    return session


# ---------------------------------------------------------------- metrics
def metrics_columns(action_names: tuple[str, ...], *, recorded: bool = False) -> list[str]:
    """The table's columns; ``recorded`` adds ``recorded_success`` (a replay of a file with outcomes)."""
    return [
        "trial",
        "target",
        "action",
        "reward",
        "success",
        "td_error",
        *(f"q_{name}" for name in action_names),
        "kernel_size",
        "n_centers",
        "lapse",
        "lapse_kind",
        "steps",
        "attribution",
        "attribution_causal",
        *(["recorded_success"] if recorded else []),
    ]


def _number(value: float) -> str:
    # repr is exact and deterministic, so the same run gives a byte-identical table; NaN is an empty cell.
    return "" if math.isnan(value) else repr(float(value))


def metrics_row(
    record: TrialRecord,
    action_names: tuple[str, ...],
    *,
    recorded: bool = False,
    attribution: tuple[str, str] = ("", ""),
) -> list[str]:
    """One row; ``attribution`` = (hindsight, causal) labels of a failed trial (app.attribution), else empty."""
    known = record.lapse_kind != NO_GROUND_TRUTH
    recorded_success = getattr(record, "recorded_success", None)
    return [
        str(record.trial),
        action_names[record.target],
        action_names[record.action],
        _number(record.reward),
        str(int(record.success)),
        _number(record.td_error),
        *(_number(q) for q in record.q),
        _number(record.kernel_size),
        str(record.n_centers),
        str(int(record.lapse)) if known else "",
        record.lapse_kind,
        str(record.steps),
        *attribution,
        *([("" if recorded_success is None else str(int(recorded_success)))] if recorded else []),
    ]


class MetricsWriter:
    """The per-trial table as CSV, one whole row per trial, flushed as it is written."""

    def __init__(self, path: Path, action_names: tuple[str, ...], *, recorded: bool = False) -> None:
        self.path = path
        self.action_names = action_names
        self.recorded = recorded
        self._file: TextIO = open(path, "w", newline="", encoding="utf-8")  # noqa: SIM115 (closed in close())
        self._writer = csv.writer(self._file, lineterminator="\n")
        self._writer.writerow(metrics_columns(action_names, recorded=recorded))
        self._file.flush()

    def write(self, record: TrialRecord, *, attribution: tuple[str, str] = ("", "")) -> None:
        self._writer.writerow(metrics_row(record, self.action_names, recorded=self.recorded, attribution=attribution))
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def write_metrics(session: Session, path: Path, *, attribution: Any = None) -> None:
    """The whole table at once, written to a temporary file beside ``path`` and renamed over it (a reader never
    sees half a table). ``attribution``: an ``app.attribution.SessionAttribution`` (default: computed here)."""
    from app.attribution import attribute_session  # the loop's table carries the analysis' attribution

    cells = attribution if attribution is not None else attribute_session(session)
    recorded = any(getattr(t, "recorded_success", None) is not None for t in session.trials)
    partial = path.with_name(f".{path.name}.partial")
    writer = MetricsWriter(partial, session.action_names, recorded=recorded)
    try:
        for record in session.trials:
            writer.write(record, attribution=cells.cells(record.trial))
    finally:
        writer.close()
    os.replace(partial, path)
