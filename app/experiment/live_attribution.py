"""Who failed, as a run goes (``LiveAttribution``: the causal attribution of each failed trial and the performance
series a recording shows), and the session's closing summary (``summary_markdown``). Used by every command that
runs trials: ``rlbmi run`` / ``replay`` and ``rlbmi live``, through the session pipeline's ``app.runs.observers``.
"""

from __future__ import annotations

import math

import numpy as np

from app.analysis.attribution import SessionAttribution, TrialAttribution, causal_attributor, session_arrays
from app.analysis.attribution.inputs import session_inputs
from app.analysis.separability import separability
from app.experiment.records import NO_GROUND_TRUTH, AttributionSnapshot, Session, TrialLabel, TrialRecord
from app.experiment.verdicts import UNDETERMINED_RULE, Verdict, count_verdicts, label_of, verdict_of

__all__ = ["SEPARABILITY_WINDOW_TRIALS", "LiveAttribution", "summary_markdown"]


SEPARABILITY_WINDOW_TRIALS = 1000
"""The live separability is cross-validated on at most this many most recent states (bounded cost)."""


class LiveAttribution:
    """Who failed, as the run goes: the causal attribution of each failed trial and the performance series.

    The causal verdicts made as it goes are those ``attribute_forms`` gives the whole session in the causal form
    (``n_targets``: the session's number of targets); the hindsight ones are made at the end. ``immediate``: each
    failure is judged at its trial (what a recording or a live table shows); otherwise with its block (the same
    verdicts, several failures judged at once), and the series and forms asked for judge what still waits."""

    def __init__(self, *, n_targets: int = 0, immediate: bool = True) -> None:
        self._attributor = causal_attributor(n_targets=n_targets)
        self.immediate = immediate
        self.causal: dict[int, TrialAttribution] = {}
        self._labels: list[TrialLabel] = []
        self._confidence: list[float] = []  # per trial: the verdict's confidence (1 on success, 0 undetermined)
        self._index: dict[int, int] = {}  # per failure not judged yet (deferred): its trial's index in the series
        self._states: list[np.ndarray] = []
        self._targets: list[int] = []
        self._successes = 0
        self._separability = math.nan

    def observe(self, record: TrialRecord) -> TrialAttribution | None:
        """The trial's causal attribution, or None when it succeeded (or, not ``immediate``, is not judged yet)."""
        self._states.append(record.state)
        self._targets.append(record.target)
        self._successes += int(record.success)
        self._labels.append(TrialLabel.SUCCESS if record.success else TrialLabel.UNDETERMINED)
        self._confidence.append(1.0 if record.success else 0.0)
        if not record.success:
            self._index[record.trial] = len(self._labels) - 1
        made = len(self._attributor.verdicts)
        result = self._attributor.observe(
            record.state, target=record.target, success=record.success, trial=record.trial, defer=not self.immediate
        )
        self._take(made)
        return result

    def _take(self, made: int) -> None:
        """The verdicts made since the first ``made``: into ``causal`` and the series."""
        for result in self._attributor.verdicts[made:]:
            self.causal[result.trial] = result
            at = self._index.pop(result.trial)
            self._labels[at] = label_of(result)
            confidence = verdict_of(result).confidence
            self._confidence[at] = 0.0 if math.isnan(confidence) else confidence

    def _judge_waiting(self) -> None:
        """The failures not judged yet (not ``immediate``) judged now, from the trials before each."""
        if self._index:
            made = len(self._attributor.verdicts)
            self._attributor.flush()
            self._take(made)

    def live(self, *, with_separability: bool) -> AttributionSnapshot:
        """What the recording shows at this trial: labels of every trial so far and the series' values."""
        self._judge_waiting()
        if with_separability:
            window = slice(-SEPARABILITY_WINDOW_TRIALS, None)
            self._separability = separability(np.stack(self._states[window]), np.asarray(self._targets[window]))
        labels = np.asarray(self._labels, dtype=np.int8)
        counts = np.bincount(labels, minlength=len(TrialLabel))
        user, decoder, undetermined = (
            int(counts[k]) for k in (TrialLabel.USER, TrialLabel.DECODER, TrialLabel.UNDETERMINED)
        )
        judged = self._successes + decoder + undetermined  # the trials not blamed on the user
        return AttributionSnapshot(
            labels=labels,
            confidence=np.asarray(self._confidence, dtype=np.float64),
            user_failures=user,
            decoder_failures=decoder,
            decoder_success=self._successes / judged if judged else math.nan,
            separability=self._separability,
            undetermined_failures=undetermined,
        )

    def session_attribution(self, session: Session) -> SessionAttribution:
        """Both forms for the whole session: the causal ones kept from the run, the hindsight ones now."""
        self._judge_waiting()
        states, targets, success, trials = session_arrays(session)
        x, y, ok, _, numbers = session_inputs(states, targets, success, "hindsight", trials)
        hindsight = self._attributor.hindsight(x, y, ok, numbers)  # its EM started from the run's causal pass
        return SessionAttribution(trials=numbers, hindsight={a.trial: a for a in hindsight}, causal=dict(self.causal))

    def causal_only(self, session: Session) -> SessionAttribution:
        """The causal form alone (the hindsight one skipped): the table's hindsight cells stay empty."""
        self._judge_waiting()
        _, _, _, numbers = session_arrays(session)
        return SessionAttribution(trials=numbers, hindsight={}, causal=dict(self.causal))


def _verdict_cell(found: TrialAttribution | None) -> str:
    """A summary cell: the trial's verdict (``app.experiment.verdicts``) and its confidence, "" when not judged."""
    verdict = verdict_of(found)
    if verdict.word in (Verdict.SUCCESS, Verdict.UNDETERMINED):
        return str(verdict.word)
    return f"{verdict.word} ({verdict.confidence:.2f})"


def summary_markdown(session: Session, attribution: SessionAttribution) -> str:
    """The recording's closing text: outcome, and who failed (hindsight and causal, and the ground truth)."""
    n = len(session.trials)
    wins = sum(t.success for t in session.trials)
    rows = []
    for record in session.trials:
        if record.success:
            continue
        cells = [_verdict_cell(form.get(record.trial)) for form in (attribution.hindsight, attribution.causal)]
        truth = "" if record.lapse_kind == NO_GROUND_TRUTH else ("lapse" if record.lapse else "engaged")
        rows.append(f"| {record.trial} | {session.target_labels[record.target]} | {cells[0]} | {cells[1]} | {truth} |")
    hindsight, causal = count_verdicts(attribution.hindsight), count_verdicts(attribution.causal)

    return "\n".join(
        [
            f"# Summary: {session.scenario.name}, seed {session.seed}",
            "",
            f"- **Success**: {wins}/{n} ({wins / n:.0%}); {n - wins} failed trials.",
            f"- **Who failed** (hindsight): the user {hindsight.user}, the decoder {hindsight.decoder}, "
            f"undetermined {hindsight.undetermined}; causal (live): the user {causal.user}, the decoder "
            f"{causal.decoder}, undetermined {causal.undetermined} ({UNDETERMINED_RULE}).",
            f"- **Decoder**: {session.decoder.status()}.",
            "",
            "| trial | target | hindsight (confidence) | causal (confidence) | ground truth |",
            "|---|---|---|---|---|",
            *rows,
        ]
    )
