"""The closed loop: a simulated subject's environment and a decoder (Q-KTD by default), trial by trial.

Each trial: the environment produces the subject's neural state, the decoder picks an action from its Q values
(eq. (3)), the arm moves, the reward (+1 reached the assigned target, -1 otherwise) updates the decoder (eq. (3)
for the single-step two-target task, eq. (2) for multi-step center-out) and the subject (co-adaptation). The loop
knows nothing of Rerun: a caller observes each trial through ``on_trial``. It knows nothing of the decoder either
beyond ``decoder.base.Decoder``: a decoder that is not a reinforcement learner (``reinforcement`` False: the
supervised reference) is given the trial's true target as well.

Trials are numbered from 1 in every output (the paper's Fig. 2 axis).

Many sessions in one process (a study worker, offline epochs): a ``SessionCache`` keeps what a session builds
and the next can reuse, keyed by what it depends on: the PyBullet arm (by its settings and target directions;
building one is most of an environment's set-up), the environments (by task and subject) and the decoders (by
their settings). A session run with a cache starts each from a reset (``env.reset(seed=..., options={"targets":
...})``, gymnasium's new-session semantics; ``QKTD.reset(seed=...)``) and gives the same records, bit for bit, as
one run without (tested). The session's ``decoder`` is then the cache's: the next session of that cache resets
it, so read what you need of it (or its ``state_dict()``) before running the next.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from app.experiment.records import ArmScene, LapseKind, Session, TrialRecord
from app.experiment.scenarios import CENTER_OUT_TASK, TWO_TARGET_TASK, Scenario
from app.experiment.seeds import derived_seed
from app.experiment.threads import apply_thread_policy
from decoder import DEFAULT_DECODER, QKTD, Decoder
from decoder import make_decoder as make_named_decoder
from sim import TWO_TARGETS, Arm, ArmConfig, CenterOutConfig, CenterOutEnv, TwoTargetEnv, center_out_targets

# Independent streams of one session seed: the environment (subject, holds), the target order, the decoder.
_STREAM_TARGETS, _STREAM_DECODER = 1, 2

_LAPSE_KINDS = {kind.value: kind for kind in LapseKind}


def _lapse_kind(value: str) -> LapseKind:
    """``LapseKind(value)``, by a dict lookup for the known kinds (the enum's constructor is a few microseconds)."""
    try:
        return _LAPSE_KINDS[value]
    except KeyError:
        return LapseKind(value)  # raises its own ValueError


def make_env(
    scenario: Scenario, target_order: np.ndarray | None, *, shared_arm: Arm | None = None
) -> TwoTargetEnv | CenterOutEnv:
    """The scenario's environment (``target_order`` planned, or None: given at the first reset)."""
    targets = None if target_order is None else [int(k) for k in target_order]
    if scenario.task == TWO_TARGET_TASK:
        return TwoTargetEnv(scenario.subject, targets=targets, shared_arm=shared_arm)
    if scenario.task == CENTER_OUT_TASK:
        task = CenterOutConfig(n_targets=scenario.n_targets, max_steps=scenario.max_steps)
        return CenterOutEnv(scenario.subject, task=task, targets=targets, shared_arm=shared_arm)
    raise ValueError(f"unknown task {scenario.task!r}")


def _target_angles(scenario: Scenario) -> tuple[float, ...]:
    if scenario.task == TWO_TARGET_TASK:
        return tuple(spec.angle_rad for spec in TWO_TARGETS)
    if scenario.task == CENTER_OUT_TASK:
        return tuple(spec.angle_rad for spec in center_out_targets(scenario.n_targets))
    raise ValueError(f"unknown task {scenario.task!r}")


def _decoder_key(scenario: Scenario, n_actions: int) -> tuple[Any, ...]:
    settings = dict(scenario.decoder)
    settings.pop("seed", None)
    return (n_actions, tuple(sorted((k, repr(v)) for k, v in settings.items())))


class SessionCache:
    """What sessions in one process can share instead of rebuilding (module docstring): arms, environments
    and decoders, each keyed by what it depends on. ``close()`` (or a ``with`` block) releases them; a closed
    cache builds afresh if used again."""

    def __init__(self) -> None:
        self._arms: dict[tuple[Any, ...], Arm] = {}
        self._envs: dict[tuple[Any, ...], TwoTargetEnv | CenterOutEnv] = {}
        self._decoders: dict[tuple[Any, ...], QKTD] = {}  # Q-KTD only: the decoder with a tested reset
        self.hits = 0
        """Lookups served from the cache."""
        self.builds = 0
        """Objects built (arms, environments, decoders)."""

    def arm(self, scenario: Scenario) -> Arm:
        """The arm of the scenario's task (by arm settings and target directions)."""
        angles = _target_angles(scenario)
        key = (ArmConfig(), angles)
        arm = self._arms.get(key)
        if arm is None or arm.closed:
            arm = self._arms[key] = Arm(ArmConfig(), target_angles_rad=angles)
            self.builds += 1
        else:
            self.hits += 1
        return arm

    def env(self, scenario: Scenario) -> TwoTargetEnv | CenterOutEnv:
        """The environment of the scenario's task and subject, on the shared arm; its next reset must give a seed
        and the session's targets (``trials`` does)."""
        key = (scenario.task, scenario.n_targets, scenario.max_steps, scenario.subject)
        env = self._envs.get(key)
        if env is None:
            env = self._envs[key] = make_env(scenario, None, shared_arm=self.arm(scenario))
            self.builds += 1
        else:
            self.hits += 1
        return env

    def decoder(self, scenario: Scenario, seed: int, n_actions: int) -> Decoder:
        """A decoder with the scenario's settings, reset and seeded as ``make_decoder`` seeds a new one (a Q-KTD,
        whose ``reset`` is tested bit for bit; the other decoders are built afresh, they cost little to build)."""
        key = _decoder_key(scenario, n_actions)
        decoder = self._decoders.get(key)
        if decoder is None:
            built = make_decoder(scenario, seed, n_actions)
            self.builds += 1
            if not isinstance(built, QKTD):
                return built
            decoder = self._decoders[key] = built
        else:
            decoder.reset(seed=_decoder_seed(scenario, seed))
            self.hits += 1
        return decoder

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        for arm in self._arms.values():
            arm.close()
        self._envs.clear()
        self._arms.clear()
        self._decoders.clear()

    def __enter__(self) -> SessionCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def target_order(scenario: Scenario, seed: int) -> np.ndarray:
    """The session's targets: the scenario's counts per target (or a balanced split), shuffled with the seed."""
    if scenario.target_counts is not None:
        counts = np.asarray(scenario.target_counts)
    else:
        counts = np.full(scenario.n_targets, scenario.n_trials // scenario.n_targets)
        counts[: scenario.n_trials % scenario.n_targets] += 1
    order = np.repeat(np.arange(len(counts)), counts)
    return np.random.default_rng(derived_seed(seed, _STREAM_TARGETS)).permutation(order)


def _decoder_seed(scenario: Scenario, seed: int) -> int:
    return scenario.decoder.get("seed", derived_seed(seed, _STREAM_DECODER))


def make_decoder(scenario: Scenario, seed: int, n_actions: int) -> Decoder:
    """The scenario's decoder: ``scenario.decoder["decoder"]`` names it (default Q-KTD), the rest are its settings."""
    settings = dict(scenario.decoder)
    name = settings.pop("decoder", DEFAULT_DECODER)
    settings["seed"] = _decoder_seed(scenario, seed)
    return make_named_decoder(name, n_actions=n_actions, **settings)


def session_size(scenario: Scenario) -> tuple[int, int]:
    """(units of a state, the most centres the dictionary can reach): what the thread policy is chosen by."""
    steps = scenario.max_steps if scenario.task == CENTER_OUT_TASK else 1
    return scenario.subject.population.n_neurons, scenario.n_trials * steps


def trials(
    scenario: Scenario, seed: int, *, decoder: Decoder | None = None, cache: SessionCache | None = None
) -> Iterator[tuple[TrialRecord, Decoder, Session]]:
    """Run the closed loop, yielding each trial as soon as the decoder has learned from it.

    The generator form lets a caller stop between trials (an interrupt) with every finished trial intact. With
    ``cache``, the environment and decoder come from it (reset, not rebuilt) and stay open afterwards. The
    process's thread policy (``app.experiment.threads``) is applied for the session's size.
    """
    units, centers = session_size(scenario)
    apply_thread_policy(n_units=units, n_centers=centers)
    order = target_order(scenario, seed)
    env = make_env(scenario, order) if cache is None else cache.env(scenario)
    first_options = None if cache is None else {"targets": [int(k) for k in order]}
    try:
        names = tuple(env.action_names)
        if decoder is not None:
            dec = decoder
        elif cache is not None:
            dec = cache.decoder(scenario, seed, len(names))
        else:
            dec = make_decoder(scenario, seed, len(names))
        session = Session(scenario, seed, names, tuple(env.target_labels), dec, arm_scene=_arm_scene(env))
        for number in range(1, scenario.n_trials + 1):
            first = number == 1
            record = _run_trial(
                env, dec, number, seeded=seed if first else None, options=first_options if first else None
            )
            session.trials.append(record)
            yield record, dec, session
    finally:
        if cache is None:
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


def _run_trial(
    env: TwoTargetEnv | CenterOutEnv,
    dec: Decoder,
    number: int,
    *,
    seeded: int | None,
    options: dict[str, Any] | None = None,
) -> TrialRecord:
    state, info = env.reset(seed=seeded, options=options)
    # Only a decoder that is not a reinforcement learner is told the true target (the supervised reference).
    told = {} if dec.reinforcement else {"target": int(info["target_index"])}
    states, actions, td_errors, infos = [], [], [], []
    q0 = dec.q_of(state)  # the decoded state's Q values, before the update (Fig. 2); act reuses the sum
    while True:
        action = dec.act(state)
        next_state, reward, terminated, truncated, step_info = env.step(action)
        done = terminated or truncated
        if isinstance(env, TwoTargetEnv):
            td = dec.update(state, action, reward, **told)  # eq. (3): a single-step trial
        else:
            # eq. (2); a truncated trial bootstraps on the state it stopped at, a reached target is terminal.
            td = dec.learn_step(
                state, action, reward, next_state=None if terminated else next_state, terminal=done, **told
            )
        states.append(state)
        actions.append(action)
        td_errors.append(td)
        infos.append(step_info)
        if done:
            break
        state = next_state
    last = infos[-1]
    events = last.get("events")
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
        lapse_kind=_lapse_kind(info["lapse_kind"]),
        states=np.array(states),  # the equal-length states stacked, as np.stack would, at a fraction of its cost
        actions=np.asarray(actions),
        td_errors=np.asarray(td_errors),
        infos=infos,
        events=events,
        motions=tuple(step["trajectory"] for step in infos if step.get("trajectory") is not None),
        led=str(info.get("led", "")),
        led_intervals=tuple(last.get("led_intervals") or ()),
        go_cue_secs=None if events is None else float(events.go_secs),
    )


def run_session(
    scenario: Scenario,
    *,
    seed: int,
    on_trial: Callable[[TrialRecord, Decoder, Session], None] | None = None,
    cache: SessionCache | None = None,
) -> Session:
    """Run a whole scenario; ``on_trial`` sees every trial (and the decoder after its update) as it ends.

    ``cache``: reuse its environment and decoder (module docstring); the session is the same as without."""
    session = None
    for record, dec, session in trials(scenario, seed, cache=cache):
        if on_trial is not None:
            on_trial(record, dec, session)
    assert session is not None
    return session
