"""The one verdict on a trial: the word it gets (user / decoder / undetermined) and its confidence.

Every output that says who failed a trial takes its word from ``verdict_of``: the per-trial table's
``attribution`` / ``attribution_causal`` cells, the recording's halos (through the ``TrialLabel`` of
``label_of``), the report's U / D / ? glyphs and its counts, and ``rlbmi compare``'s summary and PNGs, so that
the four cannot disagree on a trial.

The rule is the attribution's own (``app.analysis.attribution.verdict.is_undetermined``): a failure is
*undetermined* when the model had too little data to judge it (``TrialAttribution.determined`` False) or its
posterior ``p_user`` is too near 0.5 to call; otherwise it is the model's call, ``user`` or ``decoder``, with the
posterior probability of that call as its confidence. ``UNDETERMINED_RULE`` is that rule in words, the one text
the recording's legend and the report print.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from app.analysis.attribution.verdict import (
    MIN_STATES_PER_TARGET,
    UNDETERMINED_MARGIN,
    USER,
    TrialAttribution,
    is_undetermined,
)
from app.experiment.records import TrialLabel

__all__ = [
    "GLYPHS",
    "UNDETERMINED_RULE",
    "FailureCounts",
    "TrialVerdict",
    "Verdict",
    "count_verdicts",
    "form_pair",
    "label_of",
    "verdict_of",
    "verdict_words",
    "word_of",
]


class Verdict(StrEnum):
    """The word a trial gets. A ``StrEnum``: it writes as its value in the table ("" on a success)."""

    USER = "user"
    """Failed, the user's: the state points elsewhere (another target, or none)."""
    DECODER = "decoder"
    """Failed, the decoder's: the state is typical of its target."""
    UNDETERMINED = "undetermined"
    """Failed, and the model cannot say whose (``UNDETERMINED_RULE``)."""
    SUCCESS = ""
    """Succeeded (or not judged): nobody to blame."""


GLYPHS: dict[Verdict, str] = {Verdict.USER: "U", Verdict.DECODER: "D", Verdict.UNDETERMINED: "?"}
"""The glyph the report and compare's PNGs print beside a failure."""

UNDETERMINED_RULE = (
    f"undetermined = too little data to judge (fewer than {MIN_STATES_PER_TARGET} states of the target, or of every "
    f"other) or p_user within {UNDETERMINED_MARGIN:g} of 0.5"
)
"""The undetermined rule in words: the one text of the recording's legend and the report."""

_LABELS = {
    Verdict.SUCCESS: TrialLabel.SUCCESS,
    Verdict.USER: TrialLabel.USER,
    Verdict.DECODER: TrialLabel.DECODER,
    Verdict.UNDETERMINED: TrialLabel.UNDETERMINED,
}

_WORDS = {label: word for word, label in _LABELS.items()}


@dataclass(frozen=True)
class TrialVerdict:
    """What a trial is called, and how sure the call is."""

    word: Verdict
    """user, decoder, undetermined, or SUCCESS ("": a success, or a form not computed)."""
    confidence: float
    """The posterior probability of ``word``'s call, max(p_user, 1 - p_user), in [0.5, 1]; NaN when undetermined
    or on a success."""
    p_user: float
    """The posterior that the failure is the user's (NaN on a success or a form not computed)."""


_NO_VERDICT = TrialVerdict(Verdict.SUCCESS, math.nan, math.nan)


def verdict_of(found: TrialAttribution | None) -> TrialVerdict:
    """The verdict on one trial from its attribution (None: a success, or a form that was not computed)."""
    if found is None:
        return _NO_VERDICT
    p_user = float(found.p_user)
    if not found.determined or is_undetermined(p_user, enough_data=True):
        return TrialVerdict(Verdict.UNDETERMINED, math.nan, p_user)
    word = Verdict.USER if found.attribution == USER else Verdict.DECODER
    return TrialVerdict(word, max(p_user, 1.0 - p_user), p_user)


def label_of(found: TrialAttribution | None) -> TrialLabel:
    """The recording's small-integer label of a trial (``TrialLabel``), from its verdict."""
    return _LABELS[verdict_of(found).word]


def verdict_words(attributions: Mapping[int, TrialAttribution], trials: Iterable[int]) -> tuple[str, ...]:
    """Per trial of ``trials``: the verdict's word of one form's attributions (by trial number), "" where none."""
    return tuple(str(verdict_of(attributions.get(int(t))).word) for t in trials)


def word_of(label: int) -> Verdict:
    """The verdict a recording's ``TrialLabel`` stands for (``label_of``'s inverse)."""
    return _WORDS[TrialLabel(label)]


def form_pair(attribution: Any, trial: int) -> tuple[TrialAttribution | None, TrialAttribution | None]:
    """(hindsight, causal) attribution of ``trial`` in a ``SessionAttribution`` (None where there is none)."""
    return attribution.hindsight.get(trial), attribution.causal.get(trial)


@dataclass(frozen=True)
class FailureCounts:
    """Failures by verdict."""

    user: int = 0
    decoder: int = 0
    undetermined: int = 0

    @property
    def not_user(self) -> int:
        """Failures not blamed on the user (the decoder's and the undetermined): the decoder's success counts
        them against it."""
        return self.decoder + self.undetermined


def count_verdicts(attributions: Mapping[int, TrialAttribution] | Iterable[TrialAttribution]) -> FailureCounts:
    """How many failures each verdict got, of one form's attributions (a mapping by trial, or the records)."""
    found = attributions.values() if isinstance(attributions, Mapping) else attributions
    words = [verdict_of(a).word for a in found]
    return FailureCounts(
        user=words.count(Verdict.USER),
        decoder=words.count(Verdict.DECODER),
        undetermined=words.count(Verdict.UNDETERMINED),
    )
