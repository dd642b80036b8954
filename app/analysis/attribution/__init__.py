"""Who failed, the subject or the decoder: the attribution of every failed trial (issue 22).

Modules:

- ``model``: the generative model of a session's states (a time-varying mixture with label noise: engaged,
  wrong-target lapse, disengaged) and its structured covariance, whose rank the held-out likelihood chooses;
- ``fits``: its hindsight fit (EM of the whole session, each trial left out of its means) and causal fit (online,
  the trials before t);
- ``variance``: the class-dependent count variance (a unit's variance follows its class mean);
- ``runs``: the lapses' runs, a two-state Markov chain on the label noise (forward-backward in hindsight, the
  forward filter causally) that turns the fits' per-trial likelihoods into p_user;
- ``scores``: what the fits report per trial (``Posterior``) and the label scores that choose the temperature and
  the reach plane;
- ``verdict``: ``TrialAttribution`` and the one undetermined rule;
- ``inputs``: what the attribution reads of a session, the checks of its inputs, ``SessionAttribution``.

Every consumer takes the same attribution of a session: the causal form as the run goes (``causal_attributor``),
both forms at the end (``attribute_session``, ``attribute_forms``), the epochs of a replay. Scoring it against the
simulator's ground truth is ``app.experiment.scoring``; the subject's separability and the performance series are
``app.analysis.separability``; the method the app used before is the tests' reference
(``tests/reference_attribution.py``; both methods' validation in docs/attribution.md).
"""

from __future__ import annotations

from typing import Any

# Re-exported (``import X as X``) besides the entry points below: the names every consumer of the package reads.
from app.analysis.attribution.forms import CausalMixtureAttributor, mixture_forms
from app.analysis.attribution.inputs import (
    TIME_CONSTANT_TRIALS,
    Session,
    check_min_states,
    check_positive,
    session_inputs,
)
from app.analysis.attribution.inputs import SessionAttribution as SessionAttribution
from app.analysis.attribution.inputs import session_arrays as session_arrays
from app.analysis.attribution.verdict import FORMS as FORMS
from app.analysis.attribution.verdict import MIN_STATES_PER_TARGET
from app.analysis.attribution.verdict import TrialAttribution as TrialAttribution


def attribute_forms(
    states: Any,
    targets: Any,
    success: Any,
    *,
    trials: Any = None,
    forms: tuple[str, ...] = FORMS,
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
) -> dict[str, list[TrialAttribution]]:
    """``forms``' attributions of every failed trial ({form: list in trial order}; default both forms: the one
    causal pass serves the causal form and starts the hindsight EM).

    ``states`` (n, d), ``targets`` (n,) assigned target indices, ``success`` (n,) bools, ``trials`` (n,) trial
    numbers (default 1..n). Hindsight: the references of trial t are all other trials; causal: trials before t.
    """
    if not forms or any(form not in FORMS for form in forms):
        raise ValueError(f"forms must be some of {FORMS}, got {forms!r}")
    x, y, ok, _, numbers = session_inputs(states, targets, success, forms[0], trials)
    min_states = check_min_states(min_states_per_target)
    tau = check_positive("time_constant_trials", time_constant_trials)
    return mixture_forms(x, y, ok, numbers, forms=forms, tau=tau, min_states=min_states)


def attribute_failures(
    states: Any, targets: Any, success: Any, *, form: str = "hindsight", **settings: Any
) -> list[TrialAttribution]:
    """The attribution of every failed trial of a session (trial order) in one ``form`` (``attribute_forms``)."""
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    return attribute_forms(states, targets, success, forms=(form,), **settings)[form]


def attribute_session(session: Session, **settings: Any) -> SessionAttribution:
    """Hindsight and causal attribution of every failed trial of ``session`` (``attribute_forms``, one pass)."""
    states, targets, success, numbers = session_arrays(session)
    forms = attribute_forms(states, targets, success, trials=numbers, **settings)
    return SessionAttribution(
        trials=numbers,
        hindsight={a.trial: a for a in forms["hindsight"]},
        causal={a.trial: a for a in forms["causal"]},
    )


def causal_attributor(
    *,
    n_targets: int = 0,
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
) -> CausalMixtureAttributor:
    """The causal form, live: ``observe(state, target=, success=, trial=)`` gives a failed trial's verdict from the
    trials before it, the one ``attribute_forms`` gives it in the causal form (with ``defer=True`` it may come later,
    with its block: then in ``verdicts``, or after ``flush()``). ``n_targets``: the session's number of targets (the
    mixture's classes from the start; 0: those assigned so far, as the batch form does when the last target is
    assigned at least once)."""
    min_states = check_min_states(min_states_per_target)
    tau = check_positive("time_constant_trials", time_constant_trials)
    return CausalMixtureAttributor(tau=tau, min_states=min_states, n_targets=n_targets)
