"""Replay a recorded session through the decoder, as if in closed loop, so real data gets the same analysis.

The states of a ``RecordedSession`` (``app.recordings``) are fed in their recorded order to a decoder (the
paper's Q-KTD unless another is named; any ``decoder.base.Decoder``) exactly
as ``app.experiment.loop`` does in the two-target task: the decoder acts (eq. (3)), the reward is +1 when the decoded
action is the recorded target and -1 otherwise, and the decoder learns from it. The replayed trials are
``TrialRecord`` objects, so the Section III analysis, the attribution, the Rerun views and the metrics table of
``rlbmi run`` apply unchanged. Where the file also holds the outcome of the session as it was run, each replayed
trial keeps it (``recorded_success``). Real data has no ground truth of lapses: a replayed trial has ``lapse=False``
and ``lapse_kind=NO_GROUND_TRUTH``, for which the metrics table leaves the lapse cells empty.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.experiment.loop import make_decoder
from app.experiment.records import NO_GROUND_TRUTH, Session, TrialRecord
from app.experiment.scenarios import PAPER_DECODER, REPLAY_TASK, Scenario
from app.experiment.threads import apply_thread_policy
from app.recordings import RecordedSession
from decoder import Decoder

__all__ = [
    "ReplayedTrial",
    "decide",
    "learn_trial",
    "replay_loop",
    "replay_scenario",
    "replay_session",
    "replay_step",
    "replay_summary_line",
    "replay_trials",
]


@dataclass
class ReplayedTrial(TrialRecord):
    """A ``TrialRecord`` of a replay: ``recorded_success`` is the outcome the trial had when it was recorded (None
    when the file has no outcomes), ``go_cue_secs`` its recorded go cue (NWB); no events, arm motion or LEDs."""


# ---------------------------------------------------------------------- replay
def replay_scenario(recording: RecordedSession, *, decoder: Mapping[str, Any] | None = None) -> Scenario:
    """The ``Scenario`` a replay's ``Session`` carries: the file's name, trial and target counts, decoder settings.

    ``decoder`` overrides the paper's settings (``app.scenarios.PAPER_DECODER``), as the ``run`` flags do. The
    subject field is the default one and means nothing here; ``task`` is ``REPLAY_TASK`` (no environment).
    """
    counts = ", ".join(
        f"{n} {label}" for label, n in zip(recording.target_labels, recording.target_counts, strict=True)
    )
    name = recording.source.name
    return Scenario(
        name=f"replay-{recording.source.stem}",  # also names files (recordings/<name>-seed<seed>.rrd)
        summary=f"replay of {name}: {recording.n_trials} trials ({counts}), {recording.n_units} units",
        purpose=(
            f"A recorded session ({recording.format.upper()}, {name}) replayed through the decoder as if in closed "
            "loop: reward +1 when the decoded action is the recorded target. Recorded outcomes, where the file has "
            "them, are shown beside the replayed ones; real data has no ground truth of lapses."
        ),
        task=REPLAY_TASK,
        n_trials=recording.n_trials,
        target_counts=recording.target_counts,
        n_targets=len(recording.target_labels),
        decoder=dict(PAPER_DECODER),
    ).with_overrides(decoder=dict(decoder or {}))


def replay_trials(recording: RecordedSession, decoder: Decoder) -> Iterator[ReplayedTrial]:
    """Run ``decoder`` through the recorded trials in order, yielding each trial once the decoder learned from it.

    Each trial is what ``app.experiment.loop`` does in the two-target task: Q values before the update, act (eq. (3)),
    reward +1 if the action is the recorded target else -1, ``update`` (eq. (3), single-step). The decoder needs
    one action per target label; it may already have learned (a checkpoint) if its states have the file's units.
    ``infos`` holds one dict per trial with the step-info keys that mean something without an environment
    (trial, target, target_index, action, action_name, success, recorded_success, go_cue_secs: NWB, else None).
    """
    n_labels = len(recording.target_labels)
    if decoder.n_actions != n_labels:
        raise ValueError(
            f"the decoder has {decoder.n_actions} actions, the recording {n_labels} targets "
            f"({', '.join(recording.target_labels)})"
        )
    if decoder.n_features is not None and decoder.n_features != recording.n_units:
        raise ValueError(f"the decoder's states have {decoder.n_features} units, the recording's {recording.n_units}")
    if decoder.in_trial:
        raise ValueError("the decoder is in the middle of a multi-step trial")
    return _replay(recording, decoder)  # checked now, not at the first next()


def _replay(recording: RecordedSession, decoder: Decoder) -> Iterator[ReplayedTrial]:
    for k in range(recording.n_trials):
        yield replay_step(recording, decoder, k, trial=k + 1)


def replay_step(
    recording: RecordedSession,
    decoder: Decoder,
    k: int,
    *,
    trial: int,
    rewards: tuple[float, float] = (1.0, -1.0),
) -> ReplayedTrial:
    """Decode and learn the recording's trial ``k`` (from 0) as the ``trial``-th of the replay (``decide`` then
    ``learn_trial``): reward ``rewards[0]`` if the action is the recorded target else ``rewards[1]`` (the paper:
    +1 / -1)."""
    state = np.array(recording.states[k], dtype=np.float64)  # a writable copy per record
    q, action = decide(decoder, state)
    return learn_trial(
        decoder,
        state,
        q=q,
        action=action,
        trial=trial,
        target=int(recording.targets[k]),
        target_labels=recording.target_labels,
        action_names=recording.action_names,
        recorded_success=None if recording.outcomes is None else bool(recording.outcomes[k]),
        go_cue_secs=None if recording.go_cue_times is None else float(recording.go_cue_times[k]),
        rewards=rewards,
    )


def decide(decoder: Decoder, state: np.ndarray) -> tuple[np.ndarray, int]:
    """The first half of a replayed (or live) trial: the Q values before the update and the action (eq. (3))."""
    q = decoder.q_of(state)  # before the update, as app.experiment.loop records it; act and update reuse the kernel sum
    return q, decoder.act(state)


def learn_trial(
    decoder: Decoder,
    state: np.ndarray,
    *,
    q: np.ndarray,
    action: int,
    trial: int,
    target: int,
    target_labels: tuple[str, ...],
    action_names: tuple[str, ...],
    recorded_success: bool | None = None,
    go_cue_secs: float | None = None,
    rewards: tuple[float, float] = (1.0, -1.0),
) -> ReplayedTrial:
    """The second half: reward ``rewards[0]`` (+1) when ``action`` is ``target`` else ``rewards[1]`` (-1),
    ``update`` (eq. (3), single-step), record.

    ``state`` is kept by the record (pass a copy the caller will not change).
    """
    success = action == target
    reward = float(rewards[0] if success else rewards[1])
    told = {} if decoder.reinforcement else {"target": target}  # the supervised reference learns the target
    td_error = decoder.update(state, action, reward, **told)  # eq. (3): a single-step trial
    # The keys of the environment's step info that have a meaning here; no events, trajectory or LEDs.
    info = {
        "trial": trial,
        "target": target_labels[target],
        "target_index": target,
        "action": action,
        "action_name": action_names[action],
        "success": success,
        "recorded_success": recorded_success,
        "go_cue_secs": go_cue_secs,
    }
    return ReplayedTrial(
        trial=trial,
        target=target,
        action=action,
        reward=reward,
        success=success,
        td_error=td_error,
        q=q,
        kernel_size=decoder.kernel_size_,
        n_centers=decoder.n_centers,
        lapse=False,
        lapse_kind=NO_GROUND_TRUTH,
        states=state[None, :],
        actions=np.array([action]),
        td_errors=np.array([td_error]),
        infos=[info],
        go_cue_secs=go_cue_secs,
        recorded_success=recorded_success,
    )


def replay_loop(
    recording: RecordedSession,
    *,
    seed: int = 0,
    decoder: Decoder | None = None,
    decoder_settings: Mapping[str, Any] | None = None,
) -> Iterator[tuple[ReplayedTrial, Decoder, Session]]:
    """The replay's counterpart of ``app.experiment.loop.trials``: yields (record, decoder, session) as each trial ends.

    Without ``decoder``, a fresh decoder (Q-KTD with the paper's settings, or the one ``decoder_settings["decoder"]``
    names) with those settings overridden by ``decoder_settings``, seeded from
    ``seed`` as ``rlbmi run`` seeds its decoder (the seed only matters when epsilon > 0). The session's scenario
    is ``replay_scenario(recording, decoder=decoder_settings)`` and its action names the recording's. A caller
    may stop between trials with every finished trial intact in the session. The process's thread policy
    (``app.experiment.threads``) is applied for the recording's size.
    """
    scenario = replay_scenario(recording, decoder=decoder_settings)
    apply_thread_policy(n_units=recording.n_units, n_centers=recording.n_trials)
    dec = decoder if decoder is not None else make_decoder(scenario, seed, len(recording.target_labels))
    session = Session(scenario, seed, recording.action_names, recording.target_labels, dec)
    for record in replay_trials(recording, dec):
        session.trials.append(record)
        yield record, dec, session


def replay_session(
    recording: RecordedSession,
    *,
    seed: int = 0,
    decoder: Decoder | None = None,
    decoder_settings: Mapping[str, Any] | None = None,
    on_trial: Callable[[TrialRecord, Decoder, Session], None] | None = None,
) -> Session:
    """Replay a whole recording, as ``app.experiment.loop.run_session`` runs a scenario; ``on_trial`` sees every
    trial."""
    loop = replay_loop(recording, seed=seed, decoder=decoder, decoder_settings=decoder_settings)
    session = None
    for record, dec, session in loop:
        if on_trial is not None:
            on_trial(record, dec, session)
    assert session is not None  # a recording has at least 2 trials
    return session


def replay_summary_line(session: Session) -> str:
    """``Session.summary_line`` for a replay: no lapse counts (no ground truth), recorded outcomes beside."""
    n, wins = len(session.trials), sum(t.success for t in session.trials)
    line = f"{session.scenario.name}: replayed {wins}/{n} successful ({session.success_rate:.0%})"
    recorded = [t.recorded_success for t in session.trials if isinstance(t, ReplayedTrial)]
    if recorded and all(r is not None for r in recorded):
        agree = sum(t.success == t.recorded_success for t in session.trials)
        line += f"; recorded {sum(recorded)}/{n} ({sum(recorded) / n:.0%}), same outcome on {agree}/{n}"
    return f"{line}; {session.decoder.status()}"
