"""Learning from a recorded dataset over many epochs and Monte Carlo runs, with a held-out test set.

Labs evaluate RL decoders offline this way (docs/references.md, "Bae lab Q-KTD code"): the trials of a recording
are presented for E epochs, each in a shuffled order, over R independent Monte Carlo runs, and the learning
curve (success per epoch, mean and spread over runs) is reported. Here:

- Run r (1..R) has its own streams, drawn from ``EpochPlan.seed`` and r (numpy ``SeedSequence``): the held-out
  split, the trial orders and the decoder's own generator. Runs share nothing; the same plan gives the same
  runs bit for bit, and run r is the same whatever R is.
- Held-out test (``test_fraction`` F > 0): once per run a stratified split (scikit-learn's
  ``train_test_split`` with ``stratify`` = targets) sets ceil(F n) trials aside, in the proportions of the
  targets. They are never learned from: after each epoch they are decoded greedily in one batch
  (``QKTD.q_values``, argmax, ties to the lowest action; no exploration, no update, the decoder untouched), so
  the test curve sits beside the training curve.
- Orders (``order``): ``"epoch"`` draws a permutation of the training trials for every epoch (the default for
  more than one pass); ``"run"`` draws one per run and keeps it for every epoch (the lab's code,
  ``trialIndex = randperm`` once per Monte Carlo run); ``"file"`` keeps the file's order (a single pass: exactly
  ``app.experiment.replay``).
- Within a run the decoder carries over from epoch to epoch. Trials are numbered from 1 within the run over every
  epoch (the ``trial`` of the table and the Rerun timeline: the decoder's learning step); ``file_trial`` is the
  trial's number in the file. A test row carries the ``trial`` of the last training trial before it.
- Exploration decays per epoch when ``epsilon_decay_epochs`` N > 0: at the start of every epoch whose number is
  a multiple of N, ``QKTD.decay_epsilon`` multiplies the current epsilon by the decoder's ``epsilon_decay``
  (the lab: 0.5 every 50th epoch, i.e. epochs 50-99 run at half the initial rate, epoch 100 at a quarter). The
  rate starts again from the decoder's epsilon in every run (the lab's code keeps the decayed value into the
  next run; we do not: runs are independent).
- Rewards: ``rewards`` = (success, failure); the paper's +1 / -1 by default; the lab's code uses
  (n_targets - 1, -1) (``LAB2022``).

Per epoch and split, ``EpochScore`` is the success rate (successful / n). ``summarize`` gives mean, min and max
over runs per epoch and split.

Who failed (``app.analysis.attribution``) is computed by default on each run's last epoch
(``attribution="last-epoch"``): that epoch's training trials are judged as one session, causal in their order and
in hindsight, with the decoder the runs end with. Not every epoch by default, for two reasons: every epoch
replays the same recorded states, so a state's evidence for the user (is it typical of its assigned target?) is
the same each epoch and only which trials the decoder fails changes, and the last epoch's are those of the
decoder a lab compares; and each epoch's attribution costs about what the last one does, so every epoch would
multiply it by the number of epochs (``benchmarks/epochs.py`` prints the cost: on the 800-trial, 98-unit,
8-target synthetic replay, 95-160 s per epoch with the reference method against 0.5 s for the decoder's epoch,
measured on the shared machine with the reference method). ``"every-epoch"`` judges each epoch's training trials
(one session each), ``"none"`` skips it (the opt-out: the table's attribution columns stay empty).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from app.experiment.loop import make_decoder
from app.experiment.records import NO_GROUND_TRUTH
from app.experiment.replay import ReplayedTrial, replay_scenario, replay_step
from app.recordings import RecordedSession, RecordingError
from decoder import QKTD

__all__ = [
    "ATTRIBUTION_CHOICES",
    "LAB2022",
    "ORDERS",
    "PROTOCOLS",
    "SPLITS",
    "TEST",
    "TRAIN",
    "EpochEnd",
    "EpochPlan",
    "EpochScore",
    "EpochSummary",
    "EpochTrial",
    "Protocol",
    "epoch_loop",
    "heldout_split",
    "summarize",
]

TRAIN, TEST = "train", "test"
SPLITS = (TRAIN, TEST)
ORDERS = ("auto", "epoch", "run", "file")
"""Trial orders: auto = file for a single pass, else epoch (module docstring)."""
ATTRIBUTION_CHOICES = ("none", "last-epoch", "every-epoch")
"""What a multi-epoch replay attributes (module docstring)."""

# Streams of one run, under SeedSequence([seed, _STREAM, run, k]).
_STREAM = 14
_SPLIT, _ORDER, _DECODER = 0, 1, 2


def _stream(seed: int, run: int, k: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([seed, _STREAM, run, k])


@dataclass(frozen=True)
class EpochPlan:
    """How a recording is presented: epochs, runs, held-out fraction, orders, rewards."""

    epochs: int = 1
    """E: passes over the training trials per run, >= 1."""
    runs: int = 1
    """R: independent Monte Carlo runs, >= 1."""
    test_fraction: float = 0.0
    """F in [0, 1): share of the trials held out per run (stratified by target); 0 = no test set."""
    seed: int = 0
    """Seed of every run's split, orders and decoder generator."""
    order: str = "auto"
    """One of ``ORDERS``."""
    epsilon_decay_epochs: int = 0
    """N: decay the decoder's epsilon at the start of every N-th epoch; 0 = never (the decoder may still decay
    it per trial with its own ``epsilon_decay_every``)."""
    rewards: tuple[float, float] = (1.0, -1.0)
    """(success, failure) rewards; the paper's (+1, -1)."""
    attribution: str = "last-epoch"
    """One of ``ATTRIBUTION_CHOICES``: which epochs' training trials a multi-epoch replay attributes."""

    def __post_init__(self) -> None:
        for name, low in (("epochs", 1), ("runs", 1), ("seed", 0), ("epsilon_decay_epochs", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        fraction = self.test_fraction
        if isinstance(fraction, bool) or not isinstance(fraction, int | float) or not 0.0 <= fraction < 1.0:
            raise ValueError(f"test_fraction must be a number in [0, 1), got {fraction!r}")
        if self.order not in ORDERS:
            raise ValueError(f"order must be one of {', '.join(ORDERS)}, got {self.order!r}")
        if self.attribution not in ATTRIBUTION_CHOICES:
            raise ValueError(f"attribution must be one of {', '.join(ATTRIBUTION_CHOICES)}, got {self.attribution!r}")
        rewards = tuple(self.rewards)
        if len(rewards) != 2 or not all(isinstance(r, int | float) and math.isfinite(r) for r in rewards):
            raise ValueError(f"rewards must be two finite numbers (success, failure), got {self.rewards!r}")
        if rewards[0] <= rewards[1]:
            raise ValueError(f"the success reward must exceed the failure reward, got {self.rewards!r}")
        object.__setattr__(self, "rewards", (float(rewards[0]), float(rewards[1])))

    @property
    def trial_order(self) -> str:
        """The order actually used: ``order``, with auto resolved."""
        if self.order != "auto":
            return self.order
        return "file" if self.epochs == 1 and self.runs == 1 else "epoch"

    @property
    def single_pass(self) -> bool:
        """One pass in file order, all trials learned, the paper's rewards: exactly today's ``rlbmi replay``."""
        return (
            self.epochs == 1
            and self.runs == 1
            and self.test_fraction == 0.0
            and self.trial_order == "file"
            and self.epsilon_decay_epochs == 0
            and self.rewards == (1.0, -1.0)
        )


@dataclass(frozen=True)
class Protocol:
    """A named set of decoder settings and plan defaults (``--protocol``); explicit flags override it."""

    name: str
    summary: str
    decoder: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments of ``decoder.QKTD``."""
    epochs: int = 1
    runs: int = 1
    order: str = "auto"
    epsilon_decay_epochs: int = 0
    reward_success_is_targets_minus_one: bool = False
    """The success reward is n_targets - 1 (the lab's ``RLpreward = ntarget - 1``) instead of +1."""

    def rewards(self, n_targets: int) -> tuple[float, float]:
        return (float(n_targets - 1), -1.0) if self.reward_success_is_targets_minus_one else (1.0, -1.0)


LAB2022 = Protocol(
    name="lab2022",
    summary=(
        "the Bae lab's public Q-KTD code (EMBC 2022): 100 epochs, 10 Monte Carlo runs, one order per run, "
        "inputs min-max normalized to [-1, 1] per trial, kernel size 0.3 x RMS distance to the dictionary, "
        "random ties, epsilon 0.01 halved every 50th epoch, quantization at squared distance 0.1, "
        "step size 0.5, rewards (n_targets - 1, -1)"
    ),
    decoder={
        "step_size": 0.5,
        "kernel_size": "adaptive",
        "kernel_size_rule": "lab",
        "kernel_size_factor": 0.3,
        "tie_breaking": "random",
        "epsilon": 0.01,
        "epsilon_decay": 0.5,
        "normalization": "minmax",
        # The lab merges when ||x - c||^2 < 0.1 (normalized units); QKTD's quantization is a distance.
        "quantization": math.sqrt(0.1),
    },
    epochs=100,
    runs=10,
    order="run",
    epsilon_decay_epochs=50,
    reward_success_is_targets_minus_one=True,
)
"""The lab's protocol; docs/references.md ("Bae lab Q-KTD code") for the source of every number."""

PAPER = Protocol(name="paper", summary="the paper's decoder (Section IV) and one pass in file order")

PROTOCOLS = {protocol.name: protocol for protocol in (PAPER, LAB2022)}


@dataclass
class EpochTrial(ReplayedTrial):
    """A trial of a multi-epoch replay: a ``ReplayedTrial`` with its run, epoch, split and place in the file."""

    run: int = 1
    """Monte Carlo run, from 1."""
    epoch: int = 1
    """Epoch within the run, from 1."""
    split: str = TRAIN
    """``TRAIN`` (learned from) or ``TEST`` (held out, decoded greedily after the epoch, never learned from)."""
    file_trial: int = 0
    """The trial's number in the recording, from 1."""


@dataclass(frozen=True)
class EpochScore:
    """Success of one split in one epoch of one run."""

    run: int
    epoch: int
    split: str
    success: float
    """Share of successful trials (NaN when n = 0)."""
    n: int
    """Trials decoded."""


@dataclass
class EpochEnd:
    """What an epoch ends with: its scores, the held-out trials decoded after it, the decoder."""

    run: int
    epoch: int
    trial: int
    """The run's trial count at the end of the epoch."""
    scores: list[EpochScore]
    """One per split present (train; test when there is a test set)."""
    test_trials: list[EpochTrial]
    decoder: QKTD
    last: bool
    """The last epoch of its run."""


@dataclass(frozen=True)
class EpochSummary:
    """Mean, min and max over runs of one split's success in one epoch."""

    epoch: int
    split: str
    mean: float
    low: float
    high: float
    runs: int


def heldout_split(
    targets: np.ndarray, fraction: float, *, seed: np.random.SeedSequence | int
) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) trial indices (sorted), the test set stratified by target; fraction 0: (all, empty).

    Raises ``RecordingError`` when a target has too few trials to be split (scikit-learn's message, one line).
    """
    n = targets.shape[0]
    everything = np.arange(n)
    if fraction == 0.0:
        return everything, everything[:0]
    state = seed if isinstance(seed, int) else int(seed.generate_state(1)[0])
    try:
        # scikit-learn (a second to import) only when a held-out set is drawn: a single-pass replay never needs it.
        from sklearn.model_selection import train_test_split

        train, test = train_test_split(everything, test_size=fraction, stratify=targets, random_state=state)
    except ValueError as error:
        raise RecordingError(f"cannot hold out {fraction:g} of the trials per target: {error}") from None
    return np.sort(train), np.sort(test)


def epoch_loop(
    recording: RecordedSession,
    plan: EpochPlan,
    *,
    decoder_settings: Mapping[str, Any] | None = None,
) -> Iterator[EpochTrial | EpochEnd]:
    """Yield every training trial as the decoder has learned from it, and an ``EpochEnd`` after each epoch.

    Each run starts a fresh decoder, ``app.experiment.loop.make_decoder`` of ``replay_scenario(recording,
    decoder=decoder_settings)`` seeded from the run's stream. A caller may stop between items.
    """
    # One kernel sum per step is too small for threads: on this 2-core machine under load, torch's default two
    # threads made a step 20x slower (2.7 ms against 0.13 ms for an addmv over ~1,000 centres).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield from _epochs(recording, plan, decoder_settings)
    finally:
        torch.set_num_threads(threads)


def _epochs(
    recording: RecordedSession, plan: EpochPlan, decoder_settings: Mapping[str, Any] | None
) -> Iterator[EpochTrial | EpochEnd]:
    scenario = replay_scenario(recording, decoder=decoder_settings)
    n_targets = len(recording.target_labels)
    order = plan.trial_order
    for run in range(1, plan.runs + 1):
        train, test = heldout_split(recording.targets, plan.test_fraction, seed=_stream(plan.seed, run, _SPLIT))
        order_rng = np.random.default_rng(_stream(plan.seed, run, _ORDER))
        decoder_seed = int(_stream(plan.seed, run, _DECODER).generate_state(1)[0])
        decoder = make_decoder(scenario, decoder_seed, n_targets)
        run_order = order_rng.permutation(train) if order == "run" else train
        count = 0
        for epoch in range(1, plan.epochs + 1):
            if plan.epsilon_decay_epochs and epoch % plan.epsilon_decay_epochs == 0:
                decoder.decay_epsilon()
            sequence = order_rng.permutation(train) if order == "epoch" else run_order
            wins = 0
            for k in sequence:
                count += 1
                record = replay_step(recording, decoder, int(k), trial=count, rewards=plan.rewards)
                wins += int(record.success)
                yield _epoch_trial(record, run=run, epoch=epoch, split=TRAIN, file_trial=int(k) + 1)
            scores = [EpochScore(run, epoch, TRAIN, wins / len(sequence), len(sequence))]
            test_trials = heldout_trials(recording, decoder, test, trial=count, rewards=plan.rewards)
            for t in test_trials:
                t.run, t.epoch = run, epoch
            if test.size:
                scores.append(EpochScore(run, epoch, TEST, sum(t.success for t in test_trials) / test.size, test.size))
            yield EpochEnd(run, epoch, count, scores, test_trials, decoder, last=epoch == plan.epochs)


def heldout_trials(
    recording: RecordedSession,
    decoder: QKTD,
    indices: np.ndarray,
    *,
    trial: int,
    rewards: tuple[float, float] = (1.0, -1.0),
) -> list[EpochTrial]:
    """The held-out trials decoded greedily in one batch, without learning (the decoder is not changed).

    Action = argmax of Q, ties to the lowest index; ``td_error`` is the error the trial would have had,
    reward - Q_a(x); kernel size and dictionary size are the decoder's.
    """
    if indices.size == 0:
        return []
    states = np.asarray(recording.states[indices], dtype=np.float64)
    q = decoder.q_values(states)
    actions = np.argmax(q, axis=1)
    names = recording.action_names
    out = []
    for row, k in enumerate(indices):
        target = int(recording.targets[k])
        action = int(actions[row])
        success = action == target
        reward = rewards[0] if success else rewards[1]
        td_error = reward - float(q[row, action])
        recorded = None if recording.outcomes is None else bool(recording.outcomes[k])
        out.append(
            EpochTrial(
                trial=trial,
                target=target,
                action=action,
                reward=reward,
                success=success,
                td_error=td_error,
                q=q[row].copy(),
                kernel_size=decoder.kernel_size_,
                n_centers=decoder.n_centers,
                lapse=False,
                lapse_kind=NO_GROUND_TRUTH,
                states=states[row][None, :].copy(),
                actions=np.array([action]),
                td_errors=np.array([td_error]),
                infos=[
                    {
                        "trial": trial,
                        "target": recording.target_labels[target],
                        "target_index": target,
                        "action": action,
                        "action_name": names[action],
                        "success": success,
                        "recorded_success": recorded,
                        "go_cue_secs": None,
                    }
                ],
                recorded_success=recorded,
                split=TEST,
                file_trial=int(k) + 1,
            )
        )
    return out


def _epoch_trial(record: ReplayedTrial, *, run: int, epoch: int, split: str, file_trial: int) -> EpochTrial:
    fields = {name: getattr(record, name) for name in record.__dataclass_fields__}
    return EpochTrial(**fields, run=run, epoch=epoch, split=split, file_trial=file_trial)


def summarize(scores: list[EpochScore]) -> list[EpochSummary]:
    """Mean, min and max over runs per (epoch, split), in epoch then split order."""
    groups: dict[tuple[int, str], list[float]] = {}
    for score in scores:
        groups.setdefault((score.epoch, score.split), []).append(score.success)
    out = []
    for (epoch, split), values in sorted(groups.items(), key=lambda item: (item[0][0], SPLITS.index(item[0][1]))):
        array = np.asarray(values)
        out.append(EpochSummary(epoch, split, float(array.mean()), float(array.min()), float(array.max()), len(values)))
    return out
