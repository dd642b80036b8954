"""Who failed, the subject or the decoder: the attribution of every failed trial (issue 22).

Modules:

- ``model``: the generative model of a session's states (a time-varying mixture with label noise: engaged,
  wrong-target lapse, disengaged) and its structured covariance, whose rank the held-out likelihood chooses;
- ``fits``: its hindsight fit (EM of the whole session, each trial left out of its means) and causal fit (online,
  the trials before t);
- ``variance``: the class-dependent count variance (a unit's variance follows its class mean);
- ``runs``: the lapses' runs, a two-state Markov chain on the label noise (forward-backward in hindsight, the
  forward filter causally) that turns the fits' per-trial likelihoods into p_user;
- ``verdict``: ``TrialAttribution``, the one undetermined rule, the calibration (ECE, reliability diagram);
- ``scoring``: scores against the simulator's ground truth;
- ``reference``: the method the app used before (a trimmed LDA class model, pointing scores, off-axis test), kept
  as ``method="reference"`` (``benchmarks/attribution.py --method``).

``DEFAULT_METHOD`` is the mixture: on seeds 10-29 its balanced accuracy is above the reference's on average (0.910
against 0.891 over the five scenarios and both forms) and its calibration far better (mean ECE 0.062 against
0.154), and it costs 4-5x the decoder-only run against the reference's 7-37x (800 trials, 98 units, 8 targets), so
attribution can be on by default everywhere (docs/attribution.md has both methods' validation). Every consumer
takes the same method for a session: the causal form as the run goes (``causal_attributor``), both forms at the end
(``attribute_session``, ``attribute_forms``), the epochs of a replay.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from app.analysis.attribution import reference
from app.analysis.attribution.fits import CausalMixtureAttributor, mixture_forms
from app.analysis.attribution.reference import (
    DENSE_MAX_UNITS,
    REFERENCE_WINDOW_TRIALS,
    TIME_CONSTANT_TRIALS,
    CausalAttributor,
    PerformanceSeries,
    SessionAttribution,
    TargetModel,
    attribute_state,
    fit_target_model,
    ledoit_wolf_covariance,
    reference_attribute_failures,
    separability,
    separability_series,
    session_arrays,
    shrunk_precision,
)
from app.analysis.attribution.scoring import AttributionScore, score_attributions
from app.analysis.attribution.verdict import (
    ATTRIBUTIONS,
    DECODER,
    EVIDENCE,
    FORMS,
    MIN_STATES_PER_TARGET,
    USER,
    Attribution,
    TrialAttribution,
    expected_calibration_error,
    is_undetermined,
    reliability_figure,
)

if TYPE_CHECKING:
    from app.analysis.attribution.reference import Session

__all__ = [
    "ATTRIBUTIONS",
    "DECODER",
    "DEFAULT_METHOD",
    "DENSE_MAX_UNITS",
    "EVIDENCE",
    "FORMS",
    "METHODS",
    "MIN_STATES_PER_TARGET",
    "REFERENCE_WINDOW_TRIALS",
    "TIME_CONSTANT_TRIALS",
    "USER",
    "Attribution",
    "AttributionScore",
    "CausalAttributor",
    "CausalMixtureAttributor",
    "PerformanceSeries",
    "SessionAttribution",
    "TargetModel",
    "TrialAttribution",
    "attribute_failures",
    "attribute_forms",
    "attribute_session",
    "attribute_state",
    "causal_attributor",
    "expected_calibration_error",
    "fit_target_model",
    "is_undetermined",
    "ledoit_wolf_covariance",
    "performance_series",
    "reference_attribute_failures",
    "reliability_figure",
    "score_attributions",
    "separability",
    "separability_series",
    "session_arrays",
    "session_performance",
    "shrunk_precision",
]

METHODS = ("reference", "mixture")
"""reference: the trimmed-LDA method (``reference``); mixture: the label-noise mixture (``model``, ``fits``)."""
DEFAULT_METHOD = "mixture"
"""The method every consumer uses unless told otherwise (module docstring: why the mixture)."""


def _check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return method


def attribute_failures(
    states: Any,
    targets: Any,
    success: Any,
    *,
    form: str = "hindsight",
    trials: Any = None,
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
    method: str = DEFAULT_METHOD,
) -> list[TrialAttribution]:
    """The attribution of every failed trial of a session (trial order), in one ``form``, by ``method``.

    ``states`` (n, d), ``targets`` (n,) assigned target indices, ``success`` (n,) bools, ``trials`` (n,) trial
    numbers (default 1..n). Hindsight: the references of trial t are all other trials; causal: trials before t.
    """
    settings = {"min_states_per_target": min_states_per_target, "time_constant_trials": time_constant_trials}
    return _attribute(states, targets, success, (form,), trials=trials, method=method, **settings)[form]


def attribute_forms(
    states: Any,
    targets: Any,
    success: Any,
    *,
    trials: Any = None,
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
    method: str = DEFAULT_METHOD,
) -> dict[str, list[TrialAttribution]]:
    """Both forms' attributions of every failed trial ({form: list in trial order}), as ``attribute_failures``
    gives each; the mixture's one causal pass serves the causal form and starts the hindsight EM."""
    settings = {"min_states_per_target": min_states_per_target, "time_constant_trials": time_constant_trials}
    return _attribute(states, targets, success, FORMS, trials=trials, method=method, **settings)


def _attribute(
    states: Any,
    targets: Any,
    success: Any,
    forms: tuple[str, ...],
    *,
    trials: Any,
    min_states_per_target: int,
    time_constant_trials: float,
    method: str,
) -> dict[str, list[TrialAttribution]]:
    """``forms``' attributions by ``method`` (``forms``: one form, or ``FORMS``), the inputs checked once
    (``reference._session_inputs``)."""
    _check_method(method)
    if method == "reference":
        return {
            form: reference.attribute_failures(
                states,
                targets,
                success,
                form=form,
                trials=trials,
                min_states_per_target=min_states_per_target,
                time_constant_trials=time_constant_trials,
            )
            for form in forms
        }
    x, y, ok, _, numbers = reference._session_inputs(states, targets, success, forms[0], trials)
    min_states = reference._check_min_states(min_states_per_target)
    tau = reference._check_positive("time_constant_trials", time_constant_trials)
    return mixture_forms(x, y, ok, numbers, forms=forms, tau=tau, min_states=min_states)


def attribute_session(
    session: Session,
    *,
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
    method: str = DEFAULT_METHOD,
) -> SessionAttribution:
    """Hindsight and causal attribution of every failed trial of ``session`` (``attribute_forms``, one pass)."""
    states, targets, success, numbers = session_arrays(session)
    forms = attribute_forms(
        states,
        targets,
        success,
        trials=numbers,
        min_states_per_target=min_states_per_target,
        time_constant_trials=time_constant_trials,
        method=method,
    )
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
    method: str = DEFAULT_METHOD,
) -> CausalAttributor | CausalMixtureAttributor:
    """The causal form, live: ``observe(state, target=, success=, trial=)`` gives a failed trial's verdict from the
    trials before it, the one ``attribute_forms`` gives it in the causal form. ``n_targets``: the session's number
    of targets (the mixture's classes from the start; 0: those assigned so far, as the batch form does when the
    last target is assigned at least once)."""
    if _check_method(method) == "reference":
        return CausalAttributor(min_states_per_target=min_states_per_target, time_constant_trials=time_constant_trials)
    min_states = reference._check_min_states(min_states_per_target)
    tau = reference._check_positive("time_constant_trials", time_constant_trials)
    return CausalMixtureAttributor(tau=tau, min_states=min_states, n_targets=n_targets)


def performance_series(
    states: Any,
    targets: Any,
    success: Any,
    *,
    attributions: Any = None,
    form: str = "causal",
    trials: Any = None,
    window_trials: int = 10,
    folds: int = 5,
    method: str = DEFAULT_METHOD,
) -> PerformanceSeries:
    """Per-trial subject separability and decoder success (``reference.performance_series``); the failures blamed
    on the user are ``attributions`` (by trial number), by default ``method``'s in ``form``."""
    if attributions is None:
        found = attribute_failures(states, targets, success, form=form, trials=trials, method=method)
        attributions = {a.trial: a for a in found}
    return reference.performance_series(
        states, targets, success, attributions=attributions, form=form, trials=trials, window_trials=window_trials,
        folds=folds,
    )  # fmt: skip


def session_performance(
    session: Session,
    *,
    attribution: SessionAttribution | None = None,
    form: str = "causal",
    window_trials: int = 10,
    method: str = DEFAULT_METHOD,
) -> PerformanceSeries:
    """``performance_series`` of a ``Session`` (its attribution in ``form``, by ``method`` unless one is given)."""
    states, targets, success, numbers = session_arrays(session)
    chosen = None if attribution is None else attribution.of(form)
    return performance_series(
        states, targets, success, attributions=chosen, form=form, trials=numbers, window_trials=window_trials,
        method=method,
    )  # fmt: skip
