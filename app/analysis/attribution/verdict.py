"""The verdict on one failed trial: its record (``TrialAttribution``) and the rule that makes it.

``verdict`` turns a posterior ``p_user`` into the attribution: ``user`` when p_user > 0.5. It is *undetermined*
(one rule, ``is_undetermined``) when the model has too little data (fewer than ``MIN_STATES_PER_TARGET`` states of
the assigned target, or of every other one), or when the posterior is within ``UNDETERMINED_MARGIN`` of 0.5. The
first case has no posterior to give: ``p_user`` is then ``PRIOR_P_USER``, the share of failures that are the
user's before the model has seen anything, and the call is ``decoder`` (early failures are mostly the decoder's:
it has not learned yet, as the paper's experiment 1 shows). In the second the posterior stands as computed and the
call follows it; ``determined`` only flags it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

__all__ = [
    "ATTRIBUTIONS",
    "DECODER",
    "EVIDENCE",
    "FORMS",
    "MIN_STATES_PER_TARGET",
    "USER",
    "Attribution",
    "TrialAttribution",
    "is_undetermined",
    "verdict",
]


class Attribution(StrEnum):
    """Who failed a trial. A ``StrEnum``: members compare equal to, and write as, "user" and "decoder"."""

    USER = "user"
    """The subject's state points elsewhere (another target, or none)."""
    DECODER = "decoder"
    """The state is typical of its target: the decoder had not learned it (also the call while undetermined)."""


USER = Attribution.USER
"""The subject's state points elsewhere (another target, or none)."""
DECODER = Attribution.DECODER
"""The state is typical of its target: the decoder had not learned it."""
ATTRIBUTIONS = (USER, DECODER)
FORMS = ("hindsight", "causal")
"""hindsight: every other trial of the session is a reference; causal: only the trials before."""
EVIDENCE = ("other_target", "no_target", "own_target", "too_few_states")
"""What the state looks like: the likeliest of the three pointing hypotheses, or too few references to tell."""


@dataclass(frozen=True)
class TrialAttribution:
    """The attribution of one failed trial."""

    trial: int
    """Trial number (from 1, the paper's Fig. 2 axis)."""
    target: int
    """Assigned target index."""
    form: str
    """"hindsight" or "causal" (see ``FORMS``)."""
    attribution: Attribution
    """``USER`` or ``DECODER``."""
    p_user: float
    """Posterior probability that the failure is the user's, in [0, 1]."""
    confidence: float
    """Posterior probability of ``attribution``: max(p_user, 1 - p_user), in [0.5, 1]."""
    determined: bool
    """False when ``is_undetermined``: too few reference states (then ``DECODER``, p_user = ``PRIOR_P_USER``) or a
    posterior near 0.5."""
    evidence: str
    """The likeliest hypothesis for the state: "own_target", "no_target", "other_target" (or "too_few_states")."""
    pointing: float
    """u = z / m(t): 1 = typical of its target, 0 = no preference, -1 = typical of the competitor (NaN if
    undetermined)."""
    competitor: int
    """The target the state points to most among the others (-1 if undetermined)."""
    n_references: int
    """Reference states the model was fitted on."""

    @property
    def is_user(self) -> bool:
        return self.attribution == USER


MIN_STATES_PER_TARGET = 3
"""Fewest reference states of a target for the model to judge a state of it (and of some other target)."""
UNDETERMINED_MARGIN = 0.1
"""A posterior within this of 0.5 is undetermined (flagged; the call still follows it)."""
PRIOR_P_USER = 0.1
"""p_user of a failure judged with too little data: the prior share of the user's failures early in a session."""


def is_undetermined(p_user: float, *, enough_data: bool) -> bool:
    """The one rule: too little data, or a posterior too near 0.5 to call."""
    return not enough_data or abs(p_user - 0.5) < UNDETERMINED_MARGIN


def verdict(
    trial: int,
    target: int,
    form: str,
    p_user: float,
    *,
    enough_data: bool = True,
    evidence: str = "own_target",
    pointing: float = math.nan,
    competitor: int = -1,
    n_references: int = 0,
) -> TrialAttribution:
    """The ``TrialAttribution`` of a failure from its posterior (``enough_data`` False: too few states)."""
    if not enough_data:
        p_user, evidence, pointing, competitor = PRIOR_P_USER, "too_few_states", math.nan, -1
    return TrialAttribution(
        trial=int(trial),
        target=int(target),
        form=form,
        attribution=USER if p_user > 0.5 else DECODER,
        p_user=float(p_user),
        confidence=float(max(p_user, 1.0 - p_user)),
        determined=not is_undetermined(p_user, enough_data=enough_data),
        evidence=evidence,
        pointing=float(pointing),
        competitor=int(competitor),
        n_references=int(n_references),
    )
