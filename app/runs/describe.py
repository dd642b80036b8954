"""What a recording's description says of its session: the source, and the decoder actually used.

One function per source kind; the decoder's part is ``decoder_description`` for every decoder (its kind from its
declaration, then its settings), so no description names Q-KTD for another decoder.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from app.experiment.scenarios import DECODER_NAME, Scenario, decoder_name
from decoder.names import decoder_spec

if TYPE_CHECKING:
    from app.experiment.epochs import EpochPlan
    from app.recordings import RecordedSession

__all__ = ["decoder_description", "describe_epochs", "describe_replay", "describe_scenario"]


def decoder_description(settings: Mapping[str, Any]) -> str:
    """The decoder's kind (its declaration's description, ``decoder.specs``) and its settings, e.g.
    "Q-learning via KTD(lambda) ...; step_size = 0.5, ..."."""
    kind = decoder_spec(decoder_name(dict(settings))).description
    values = ", ".join(f"{k} = {v}" for k, v in settings.items() if k != DECODER_NAME)
    return f"{kind}; {values}" if values else kind


def describe_scenario(scenario: Scenario, seed: int) -> str:
    """The markdown description of a simulated closed-loop session."""
    return f"""# RLBMI closed loop: `{scenario.name}`, seed {seed}

{scenario.purpose}

- **Task**: {scenario.task}, {scenario.n_trials} trials.
- **Decoder**: {decoder_description(scenario.decoder)}.
- **Subject**: simulated; lapses (distraction) are ground truth the decoder never sees.

"""


def describe_replay(recording: RecordedSession, scenario: Scenario) -> str:
    """The markdown description of a replayed recording."""
    outcomes = "with its recorded outcomes beside the replayed ones" if recording.outcomes is not None else ""
    return f"""# Replay of `{recording.source.name}` ({recording.format.upper()})

{recording.n_trials} recorded trials of {recording.n_units} units, targets {", ".join(recording.target_labels)},
replayed through the decoder as if in closed loop (reward +1 when the decoded action is the recorded target)
{outcomes}. The state of a trial is each unit's firing rate over the window after its go cue.

- **Decoder**: {decoder_description(scenario.decoder)}.
- There is no ground-truth lapse for real data; no arm is simulated.
"""


def describe_epochs(recording: RecordedSession, plan: EpochPlan, scenario: Scenario) -> str:
    """The markdown description of a multi-epoch replay's recording."""
    test = (
        f"{plan.test_fraction:g} of the trials held out per run (stratified)" if plan.test_fraction else "no test set"
    )
    return f"""# Replay of `{recording.source.name}` over {plan.epochs} epochs x {plan.runs} runs

{recording.n_trials} recorded trials of {recording.n_units} units, targets {", ".join(recording.target_labels)};
{test}; order: {plan.trial_order}; rewards {plan.rewards[0]:g} / {plan.rewards[1]:g}; seed {plan.seed}.

- **Decoder**: {decoder_description(scenario.decoder)}.
- **Learning curves** (`epochs/success`): success per epoch of every run (a colour per run), training and
  held-out, on the `epoch` timeline, and their mean, min and max over runs (grey); y from 0 to 1.
- **Frame by frame**: the drawn runs' trials on the `trial` timeline (`run` and `epoch` timelines beside it);
  Fig. 3 (Q per action, policy) at the end of every epoch, over that epoch's states, beside the curves in the
  first tab (move the `epoch` cursor). Held-out trials: hollow squares in their target's colour on the planes.
"""
