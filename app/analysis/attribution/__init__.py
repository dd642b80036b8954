"""Who failed, the subject or the decoder: the attribution of every failed trial (issue 22).

Modules:

- ``model``: the generative model of a session's states (a time-varying mixture with label noise: engaged,
  wrong-target lapse, disengaged) and its structured covariance, whose rank the held-out likelihood chooses;
- ``fits``: its hindsight fit (EM of the whole session, each trial left out of its means) and causal fit (online,
  the trials before t);
- ``verdict``: ``TrialAttribution``, the one undetermined rule, the calibration (ECE, reliability diagram);
- ``scoring``: scores against the simulator's ground truth;
- ``reference``: the method the app has used so far (a trimmed LDA class model, pointing scores, off-axis test),
  still the default (``DEFAULT_METHOD``): on seeds not tuned on the mixture is below its balanced accuracy on
  ``lapses``, ``near-targets`` and ``reorganization`` (docs/attribution.md has both methods' validation).
  ``attribute_failures(method="mixture")`` / ``attribute_forms(method="mixture")`` select the new model
  (``benchmarks/attribution.py --method``).
"""

from __future__ import annotations

from typing import Any

from app.analysis.attribution import reference
from app.analysis.attribution.fits import mixture_forms
from app.analysis.attribution.reference import (
    DENSE_MAX_UNITS,
    REFERENCE_WINDOW_TRIALS,
    TIME_CONSTANT_TRIALS,
    CausalAttributor,
    PerformanceSeries,
    SessionAttribution,
    TargetModel,
    attribute_session,
    attribute_state,
    fit_target_model,
    ledoit_wolf_covariance,
    performance_series,
    reference_attribute_failures,
    separability,
    separability_series,
    session_arrays,
    session_performance,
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
    "PerformanceSeries",
    "SessionAttribution",
    "TargetModel",
    "TrialAttribution",
    "attribute_failures",
    "attribute_forms",
    "attribute_session",
    "attribute_state",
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
DEFAULT_METHOD = "reference"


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
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    kwargs = {"min_states_per_target": min_states_per_target, "time_constant_trials": time_constant_trials}
    if method == "reference":
        return reference.attribute_failures(states, targets, success, form=form, trials=trials, **kwargs)
    x, y, ok, form, numbers = reference._session_inputs(states, targets, success, form, trials)
    min_states = reference._check_min_states(min_states_per_target)
    tau = reference._check_positive("time_constant_trials", time_constant_trials)
    return mixture_forms(x, y, ok, numbers, forms=(form,), tau=tau, min_states=min_states)[form]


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
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    kwargs = {"min_states_per_target": min_states_per_target, "time_constant_trials": time_constant_trials}
    if method == "reference":
        return {
            form: reference.attribute_failures(states, targets, success, form=form, trials=trials, **kwargs)
            for form in FORMS
        }
    x, y, ok, _, numbers = reference._session_inputs(states, targets, success, "hindsight", trials)
    min_states = reference._check_min_states(min_states_per_target)
    tau = reference._check_positive("time_constant_trials", time_constant_trials)
    return mixture_forms(x, y, ok, numbers, forms=FORMS, tau=tau, min_states=min_states)
