"""The attribution method the app used before the label-noise mixture (trimmed LDA class model, pointing scores,
off-axis test), kept as the reference the tests and ``benchmarks/attribution.py`` (``--method reference``,
``--changes``, ``--compare``) compare the app's method (``app.analysis.attribution``) against; its history is in
docs/attribution.md ("The reference method's history").

Who failed, the subject or the decoder: a measured attribution of every failed trial.

The paper ([Bae2013] in docs/references.md) states its aim as "to quantify the individual performance
of the subject and of the computer agent" (abstract), but argues it from a picture (Section IV, Fig. 3): "most
of the neural states that are misclassified appear to be closer to the states corresponding to the opposite
target ... This supports the idea that failure during these trials is mainly due to the monkey's behavior and
not to the decoder." This module turns that argument into a classifier, and ``validate`` measures how often it
is right against the simulator's ground truth (the lapse of ``sim.subject``).

Attribution of a failed trial t with assigned target k and state x (the state the decoder decoded; for
multi-step trials its first one):

- ``user``: the subject's state itself points elsewhere: toward another target, or toward no target at all
  (an untuned, off-task state).
- ``decoder``: the state is typical of its target; the decoder had not learned it (yet).

Method. Only the states and their *assigned* targets are used (the lab knows the assigned target; it does not
know whether the subject attended), never the decoder, and never trial t itself (leave-one-out):

1. Target model (``fit_target_model``): the reference states (hindsight: every other trial of the session;
   causal: the trials before t, as a live experiment has them) give each target's mean and one pooled
   within-target covariance, shrunk by Ledoit-Wolf (14 channels and a few dozen states: the sample covariance
   would be noisy or singular). This is the class model of linear discriminant analysis. Lapses (~15% of the
   trials) are themselves in the labelled data and would drag a target's mean toward the other's, so the fit
   is trimmed: it is repeated (``iterations`` times) on the reference states that point to their own target,
   i.e. whose z (step 2) is at least half the typical pointing m at their own trial (step 3).
2. Pointing score z: the position of x along the discriminant direction between k and a competing target j,
   P (mu_k - mu_j) with P the pooled precision, scaled so that mu_k sits at +1, mu_j at -1 and the LDA boundary
   between them (no preference) at 0; with several targets, the smallest z over the competitors j (the state
   must point to k against every other target). Deviations orthogonal to the discriminant directions do not
   count: they do not make the state point elsewhere, and a full Mahalanobis outlier test is unreliable with
   14 channels and a few dozen states (docs/attribution.md, "The reference method's history").
3. Typical pointing: the subject co-adapts (its modulation grows over tens of trials) and drifts, so how
   strongly a target's states point to it changes during a session. z is divided by m(t), the median pointing
   of the kept reference states, weighted by exp(-|t' - t| / tau) with ``time_constant_trials`` tau = 30
   trials (the scale of the co-adaptation model a(t) = a_base (1 - exp(-t/50)) of
   [simulation anchors] in docs/references.md; a session-wide m called weak early engaged states the user's).
   u = z / m(t): 1 is a typical state of target k at that time of the session, 0 no preference, about -1 a
   typical state of the competing target. Their spread s is the weighted median absolute deviation of the kept
   reference states' u around 1 (times 1.4826, floored at ``MIN_SPREAD`` = 0.05).
4. Probability. Two hypotheses with even prior odds: decoder, u ~ t_nu(1, s); user, u from the equal mixture
   of t_nu(0, s) (points to no target) and t_nu(-1, s) (points to the competing target). The Student t is the
   predictive distribution of one more state given n reference states (nu = n_eff - 1 degrees of freedom,
   scale s * sqrt(1 + 1/n_eff), n_eff the weights' effective sample size): with few references it is wide
   and the probability stays moderate. ``p_user`` is the posterior probability of the user hypothesis;
   the attribution is ``user`` when ``p_user > 0.5``; ``confidence`` is the posterior probability of the
   attribution given, max(p_user, 1 - p_user), in [0.5, 1]; its calibration is measured by
   ``benchmarks/attribution.py --method reference``.

5. Off the axes (the incremental form): a state can point to no target without lying between the targets,
   e.g. a subject reaching in another direction when two targets are close (scenario ``near-targets``): along
   the discriminant it may even look more typical of its target than its target's states. Its squared
   Mahalanobis distance to its target's mean, less the part within the span of the discriminant directions
   (the off-axis distance), is compared with that of the kept references near t (within ``REJUDGE_TRIALS``),
   each as if left out of the fit (Sherman-Morrison on the rank-one part it added), scaled so that their
   time-weighted median is chi-square's with d - (K - 1) degrees of freedom; a tail probability p below
   ``OFF_AXIS_ALPHA`` (0.00001) makes the state the user's with p_user at least 1 - p / (2 alpha) (evidence
   ``no_target``). Needs ``OFF_AXIS_MIN_STATES_PER_UNIT`` (0.5) kept references per unit. And the user's split
   between no target (u ~ 0) and the competing target (u ~ -1) is not even but fitted to the references near t
   that pass the off-axis test: the weights of the three step-4 densities in their u, by EM, with one
   pseudo-state each (two targets 180 degrees apart put untuned states at u = 0; close ones put nothing there but
   the weak tail of engaged states, which even odds would call the user's).

Incremental form (``attribute_failures``, ``CausalAttributor``; ``attribute_state`` and ``fit_target_model`` are the
batch form for one state, and the reference it is tested against). The references of a trial are those within
``REFERENCE_WINDOW_TRIALS`` of it; one pass in trial order keeps the states of that window and, per target, the
count of states and of kept states (``_Window``): each state enters and leaves once, and a fit reads the means
and the Ledoit-Wolf pooled covariance off the window's kept states, O(n d^2 + d^3) with n at most the window's
states, whatever the session's length (one product of the residuals: measured faster at 98 units than keeping
sums of outer products updated state by state, and free of their floating-point drift).
The trimming carries each state's kept flag from one failure to the next: a state enters kept (as in the first fit
of the batch form) and each failure re-judges the states within ``REJUDGE_TRIALS`` of it and those never judged
before (typical pointing on a grid every ``TRIM_GRID_TRIALS`` near it, at their own trials farther) and refits once
if a flag changed, instead of three fits from scratch; the others keep the flags of their last judgement.
Hindsight leaves the trial itself out by a rank-one downdate. The causal form keeps only the window's states: memory
and cost per trial stay bounded over 10^5 trials. The typical pointing m(t) of step 3 is the intercept at t of the
time-weighted least-squares line of the kept references' z against their trial, and the spread that of z / line - 1
(``_typical_trend``): a one-sided window (the session's first trials, the causal form) then follows a subject whose
modulation grows instead of averaging it. The failed state is judged by a fit without it, so the kept references' z are
taken as if left out of the fit too (``_Fit.pointing_left_out``); the trimming also drops the references that fail
the off-axis test; every state is judged when it first falls in a failure's window (``_Engine.judged``). The cases
and the figures behind each of these are in docs/attribution.md ("The reference method's history"). States wider
than ``DENSE_MAX_UNITS`` (256) units use a diagonal model (per-unit pooled variances, shrunk by the diagonal form of
Ledoit-Wolf): O(d) memory besides the states, so 100,000 units fit in memory. On the validation scenarios (10 seeds
each) its balanced accuracy is within 0.01 of the batch form's, or above it (``benchmarks/attribution.py --compare``).

Why this design: the decision is the paper's own picture, made quantitative (is the missed state closer to
the other target's states, or to none, than to its own target's), the model is the one the lab could fit live
(LDA is the standard decoder of two-target BMI work), and each step is a well-understood estimator (LDA,
Ledoit-Wolf, trimmed refit, weighted median, Student t predictive).

Undetermined. While fewer than ``min_states_per_target`` (3) reference states exist of the assigned target or
of every other target (the causal form's first trials; a hindsight session with a single state of a target),
there is no model to judge by: the attribution is then ``decoder`` (early in a session the decoder has not
learned yet, which is what the paper's experiment 1 shows: only the first trial of each target failed) with
``p_user = 0.5``, ``confidence = 0.5`` and ``determined = False``; the table column is always filled on
failed trials. Targets with fewer reference states than that are left out of the competitors.

Pure numpy / scipy; it reads the app's inputs (``app.analysis.attribution.inputs``) and the shrinkage of the
separability (``app.analysis.separability``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from statistics import NormalDist
from typing import Any

import numpy as np

from app.analysis.attribution.inputs import (
    DENSE_MAX_UNITS,
    TIME_CONSTANT_TRIALS,
    as_states,
    as_targets,
    check_form,
    check_min_states,
    check_positive,
    session_inputs,
)
from app.analysis.attribution.verdict import DECODER, FORMS, MIN_STATES_PER_TARGET, USER, TrialAttribution
from app.analysis.separability import _pooled_covariance, shrunk_precision

__all__ = [
    "REFERENCE_WINDOW_TRIALS",
    "CausalAttributor",
    "TargetModel",
    "attribute_failures",
    "attribute_forms",
    "attribute_state",
    "fit_target_model",
    "reference_attribute_failures",
]


TRIM_ITERATIONS = 3
MIN_SPREAD = 0.05
_MAD_TO_SD = 1.4826  # the median absolute deviation of a Gaussian is 0.6745 SD
REFERENCE_WINDOW_TRIALS = 300
"""References of a trial are the trials within this many of it (hindsight: on both sides; causal: before it).
Ten time constants: the time weights beyond it are below e^-10, so a session up to this long is judged exactly
as with every trial; a long session costs O(window^2) per failure instead of O(n^2), and the target model
follows a drifting subject."""


# --------------------------------------------------------------------------- the target model
@dataclass(frozen=True, eq=False)
class TargetModel:
    """Each modelled target's mean and the pooled within-target covariance (an LDA class model), trimmed.

    ``pointing`` gives the discriminant position z of states (step 2 of the module docstring), ``typical``
    the typical pointing and its spread at a trial (step 3).
    """

    targets: np.ndarray
    """(K,) the target indices modelled (those with enough reference states)."""
    means: np.ndarray
    """(K, d) mean state of each modelled target, over its kept reference states."""
    covariance: np.ndarray
    """(d, d) pooled within-target covariance, Ledoit-Wolf shrunk."""
    precision: np.ndarray
    """(d, d) its inverse."""
    reference_pointing: np.ndarray
    """(n,) pointing score z of each reference state toward its own target (NaN: target not modelled)."""
    reference_trials: np.ndarray
    """(n,) trial numbers of the reference states (for the time weights)."""
    kept: np.ndarray
    """(n,) bool, the reference states the final fit used (those that point to their own target)."""
    time_constant_trials: float
    """tau of the time weights exp(-|t' - t| / tau) of the typical pointing."""

    def has_target(self, target: int) -> bool:
        return bool(np.any(self.targets == target))

    def pointing(self, states: Any, targets: Any) -> tuple[np.ndarray, np.ndarray]:
        """(z, competitor) of each state toward its target: z = +1 at its target's mean, -1 at the competitor's,
        0 on the LDA boundary between them; competitor = the modelled target with the smallest z.

        States whose target is not modelled get z = NaN and competitor -1.
        """
        return _pointing(self.targets, self.means, self.precision, states, targets)

    def typical(self, trial: float) -> tuple[float, float, float]:
        """(m, s, n_eff) at ``trial``: the time-weighted median pointing m of the kept reference states, the
        spread s of their u = z / m around 1 (1.4826 x weighted median absolute deviation, floored at
        ``MIN_SPREAD``) and the weights' effective sample size. s is NaN when m <= 0 (no typical direction)."""
        kept = self.kept & np.isfinite(self.reference_pointing)
        weights = _time_weights(np.array([float(trial)]), self.reference_trials[kept], self.time_constant_trials)[0]
        return _typical(self.reference_pointing[kept], weights)


def _typical_trend(z: np.ndarray, offset: np.ndarray, weights: np.ndarray, tau: float) -> tuple[float, float, float]:
    """``_typical`` with a linear trend in time: m(t) is the intercept at t of the time-weighted least-squares
    line of the kept references' z against their trial (a one-sided window, the session's first trials or the
    causal form, follows a subject whose modulation grows); the spread is that of z / line - 1."""
    sw = weights.sum()
    n_eff = float(sw**2 / (weights**2).sum())
    x = offset / tau
    sx, sxx = weights @ x, weights @ (x * x)
    sz, sxz = weights @ z, weights @ (x * z)
    det = sw * sxx - sx * sx
    if not det > 1e-9 * sw * sw:
        return _typical(z, weights)
    slope = (sw * sxz - sx * sz) / det
    intercept = (sz - slope * sx) / sw
    line = intercept + slope * x
    if not intercept > 0.0 or (line <= 0.0).any():
        return _typical(z, weights)
    deviation = np.abs(z / line - 1.0)
    spread = max(_MAD_TO_SD * _weighted_median(deviation, weights), MIN_SPREAD)
    return float(intercept), spread, n_eff


def _typical(z: np.ndarray, weights: np.ndarray) -> tuple[float, float, float]:
    """(m, s, n_eff) of ``TargetModel.typical`` from the kept references' pointing ``z`` and time weights."""
    typical = _weighted_median(z, weights)
    n_eff = float(weights.sum() ** 2 / (weights**2).sum())
    if not typical > 0.0:
        return typical, math.nan, n_eff
    deviation = np.abs(z / typical - 1.0)
    spread = max(_MAD_TO_SD * _weighted_median(deviation, weights), MIN_SPREAD)
    return typical, spread, n_eff


def _pointing(
    modelled: np.ndarray, means: np.ndarray, precision: np.ndarray, states: Any, targets: Any
) -> tuple[np.ndarray, np.ndarray]:
    x = np.atleast_2d(np.asarray(states, dtype=np.float64))
    y = np.atleast_1d(np.asarray(targets, dtype=np.int64))
    z = np.full(len(x), np.nan)
    competitor = np.full(len(x), -1, dtype=np.int64)
    for a, k in enumerate(modelled):
        rows = np.flatnonzero(y == k)
        if rows.size == 0:
            continue
        best = np.full(rows.size, np.inf)
        best_j = np.full(rows.size, -1, dtype=np.int64)
        for b, j in enumerate(modelled):
            if b == a:
                continue
            delta = means[a] - means[b]
            direction = precision @ delta
            scale = float(delta @ direction)
            if not scale > 0.0:  # identical means: no discriminant direction
                continue
            zj = 2.0 * ((x[rows] - means[b]) @ direction) / scale - 1.0
            better = zj < best
            best[better], best_j[better] = zj[better], j
        found = best_j >= 0
        z[rows[found]], competitor[rows[found]] = best[found], best_j[found]
    return z, competitor


def _time_weights(at: np.ndarray, trials: np.ndarray, tau: float) -> np.ndarray:
    """(m, n) weights exp(-|at_i - trials_j| / tau)."""
    # In place, one (m, n) array: the trimming's grid makes it the largest array of a failure's judgement.
    # |d| / -tau is -|d| / tau bit for bit (IEEE division is sign-symmetric), one pass fewer.
    weights = np.subtract.outer(at, trials, dtype=np.float64)
    np.abs(weights, out=weights)
    np.divide(weights, -tau, out=weights)
    return np.exp(weights, out=weights)


def _weighted_medians(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(m,) weighted median of ``values`` (n,) under each row of ``weights`` (m, n): the smallest value at
    which the cumulative weight reaches half."""
    order = values.argsort(kind="stable")
    return _reaching_half(values[order], weights[:, order].cumsum(axis=1))


def _reaching_half(ordered: np.ndarray, cumulative: np.ndarray) -> np.ndarray:
    """(m,) the first of the sorted ``ordered`` values (n,) at which each row of ``cumulative`` (m, n), the
    cumulative weights in that order, reaches half its total: the weighted medians."""
    return ordered[(cumulative >= 0.5 * cumulative[:, -1:]).argmax(axis=1)]


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """``_weighted_medians`` of one row of ``weights`` (n,), as a float. The cumulative weight never decreases
    (the weights are >= 0), so its first index reaching half is found by bisection instead of a full comparison."""
    order = values.argsort(kind="stable")
    cumulative = weights[order].cumsum()
    return float(values[order[cumulative.searchsorted(0.5 * cumulative[-1])]])


def _sorted_unique(values: np.ndarray) -> np.ndarray:
    """``np.unique`` of 1-D ``values`` without NaN (sorted, each value once), without its ~10 us of generic
    overhead."""
    values = np.sort(values)
    if values.size < 2:
        return values
    return values[np.concatenate(([True], values[1:] != values[:-1]))]


def _time_weighted_medians(values: np.ndarray, trials: np.ndarray, at: np.ndarray, tau: float) -> np.ndarray:
    """(m,) ``_weighted_medians`` of ``values`` (n,) at trials ``trials`` under the time weights at each of ``at``
    (m,): the weights are made directly in the values' sorted order (no (m, n) reordering copy)."""
    order = values.argsort(kind="stable")
    return _reaching_half(values[order], _time_weights(at, trials[order], tau).cumsum(axis=1))


def fit_target_model(
    states: Any,
    targets: Any,
    *,
    trials: Any = None,
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
    iterations: int = TRIM_ITERATIONS,
) -> TargetModel | None:
    """The trimmed LDA class model of the reference ``states`` labelled with their assigned ``targets``.

    ``trials`` are their trial numbers (default 1..n). Only targets with at least ``min_states_per_target``
    states are modelled; None when fewer than two are. Each of ``iterations`` refits keeps the states whose
    pointing toward their own target is at least half the typical pointing at their own trial (the decision
    rule: they point to their target, not elsewhere); a target left with fewer than 2 kept states keeps its
    previous ones.
    """
    x = as_states(states)
    y = as_targets(targets, len(x))
    numbers = np.arange(1, len(x) + 1, dtype=np.float64) if trials is None else np.asarray(trials, dtype=np.float64)
    if numbers.shape != (len(x),):
        raise ValueError(f"trials must have one entry per state ({len(x)}), got shape {numbers.shape}")
    min_states = check_min_states(min_states_per_target)
    tau = check_positive("time_constant_trials", time_constant_trials)
    if not isinstance(iterations, int | np.integer) or iterations < 1:
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    counts = np.bincount(y, minlength=1)
    modelled = np.flatnonzero(counts >= min_states)
    if modelled.size < 2:
        return None
    kept = np.isin(y, modelled)
    weights = _time_weights(numbers, numbers, tau)
    for iteration in range(int(iterations)):
        means = np.stack([x[kept & (y == k)].mean(axis=0) for k in modelled])
        covariance = _pooled_covariance(x[kept] - means[np.searchsorted(modelled, y[kept])])
        precision = np.linalg.inv(covariance)
        z, _ = _pointing(modelled, means, precision, x, y)
        if iteration == iterations - 1:
            break
        typical = _weighted_medians(z[kept], weights[:, kept])  # at each reference's own trial
        new = np.where(typical > 0.0, np.isfinite(z) & (z >= 0.5 * typical), kept)
        for k in modelled:
            if np.count_nonzero(new & (y == k)) < 2:
                new[y == k] = kept[y == k]
        if np.array_equal(new, kept):
            break
        kept = new
    return TargetModel(modelled, means, covariance, precision, z, numbers, kept, tau)


def attribute_state(
    state: Any,
    target: int,
    reference_states: Any,
    reference_targets: Any,
    *,
    trial: int,
    reference_trials: Any = None,
    form: str = "hindsight",
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
) -> TrialAttribution:
    """Attribute one failed trial's ``state`` (assigned ``target``) from reference states that exclude it.

    ``reference_trials`` are the references' trial numbers (default 1..n) for the time weights of the typical
    pointing; ``form`` only labels the result (the caller chooses the references).
    """
    form = check_form(form)
    tau = check_positive("time_constant_trials", time_constant_trials)
    min_states = check_min_states(min_states_per_target)
    refs = np.empty((0, np.size(state))) if np.size(reference_states) == 0 else as_states(reference_states)
    ref_y = as_targets(reference_targets, len(refs), "reference_targets")
    x = np.asarray(state, dtype=np.float64).ravel()
    if refs.shape[0] and x.shape[0] != refs.shape[1]:
        raise ValueError(f"state has dimension {x.shape[0]}, the reference states have {refs.shape[1]}")
    if not np.isfinite(x).all():
        raise ValueError("state contains NaN or infinite values")
    if isinstance(target, bool) or not isinstance(target, int | np.integer) or target < 0:
        raise ValueError(f"target must be a target index >= 0, got {target!r}")
    target = int(target)
    ref_t = (
        np.arange(1, len(refs) + 1, dtype=np.float64)
        if reference_trials is None
        else np.asarray(reference_trials, dtype=np.float64)
    )
    if ref_t.shape != (len(refs),):
        raise ValueError(f"reference_trials must have one entry per reference state ({len(refs)})")

    n_refs = len(refs)
    model = (
        fit_target_model(refs, ref_y, trials=ref_t, min_states_per_target=min_states, time_constant_trials=tau)
        if n_refs
        else None
    )
    if model is None or not model.has_target(target):
        return _undetermined(trial, target, form, n_refs)
    z, competitor = model.pointing(x[None, :], np.array([target]))
    if not np.isfinite(z[0]) or np.count_nonzero(model.kept) < 2:
        return _undetermined(trial, target, form, n_refs)

    # Step 3: the typical pointing at this time of the session and its spread, time-weighted.
    typical, spread, n_eff = model.typical(float(trial))
    if not typical > 0.0:
        return _undetermined(trial, target, form, n_refs)
    return _verdict(trial, target, form, float(z[0] / typical), spread, n_eff, int(competitor[0]), n_refs)


def _t_logpdfs(u: float, dof: float, locs: tuple[float, ...], scale: float) -> tuple[float, ...]:
    """log density of Student's t with ``dof`` degrees of freedom at ``u``, for each location of ``locs``
    (scipy.stats.t.logpdf, written out: scipy's per-call overhead is most of a failure's cost in the incremental
    form): lgamma((dof + 1) / 2) - lgamma(dof / 2) - log(dof pi) / 2 - log(scale) - (dof + 1) / 2 log1p(r^2 / dof),
    r = (u - loc) / scale, summed left to right; the terms that do not depend on the location computed once."""
    constant = math.lgamma(0.5 * (dof + 1.0)) - math.lgamma(0.5 * dof) - 0.5 * math.log(dof * math.pi) - math.log(scale)
    out = []
    for loc in locs:
        r = (u - loc) / scale
        out.append(constant - 0.5 * (dof + 1.0) * math.log1p(r * r / dof))
    return tuple(out)


def _verdict(
    trial: int,
    target: int,
    form: str,
    u: float,
    spread: float,
    n_eff: float,
    competitor: int,
    n_refs: int,
    *,
    none_share: float = 0.5,
    off_axis_p: float = 1.0,
) -> TrialAttribution:
    """Step 4: the Student t predictive under each hypothesis; even prior odds user / decoder, the user's split
    ``none_share`` : 1 - ``none_share`` between no target (u ~ 0) and the competing target (u ~ -1); then step 5,
    the off-axis test's p-value ``off_axis_p`` (1: not tested)."""
    dof, scale = max(n_eff - 1.0, 1.0), spread * math.sqrt(1.0 + 1.0 / n_eff)
    log_own, log_none, log_other = _t_logpdfs(u, dof, (1.0, 0.0, -1.0), scale)
    if none_share == 0.5:
        log_user = float(np.logaddexp(log_none, log_other)) - math.log(2.0)
    else:
        log_user = float(np.logaddexp(log_none + math.log(none_share), log_other + math.log1p(-none_share)))
    p_user = float(1.0 / (1.0 + math.exp(min(log_own - log_user, 700.0))))
    logs = (log_own, log_none, log_other)
    evidence = ("own_target", "no_target", "other_target")[logs.index(max(logs))]  # the first largest, as np.argmax
    if off_axis_p < OFF_AXIS_ALPHA:
        p_off = 1.0 - 0.5 * off_axis_p / OFF_AXIS_ALPHA
        if p_off > p_user:
            p_user, evidence = p_off, "no_target"
    attribution = USER if p_user > 0.5 else DECODER
    return TrialAttribution(
        trial=trial,
        target=target,
        form=form,
        attribution=attribution,
        p_user=p_user,
        confidence=max(p_user, 1.0 - p_user),
        determined=True,
        evidence=evidence,
        pointing=u,
        competitor=competitor,
        n_references=n_refs,
    )


def _undetermined(trial: int, target: int, form: str, n_references: int) -> TrialAttribution:
    return TrialAttribution(
        trial=trial,
        target=target,
        form=form,
        attribution=DECODER,
        p_user=0.5,
        confidence=0.5,
        determined=False,
        evidence="too_few_states",
        pointing=math.nan,
        competitor=-1,
        n_references=n_references,
    )


# --------------------------------------------------------------------------- the incremental model
REJUDGE_TRIALS = 60
"""Each failure re-judges (trims) the kept flags of the reference states within this many trials of it (two time
constants: the states that dominate its typical pointing and its off-axis calibration) and of those never judged
before; farther ones keep their flags from the last failure near them (a state starts kept, as in the first fit of
the batch form). Also the reach of the references that calibrate the failed state's off-axis test and fit the
user's split."""
TRIM_GRID_TRIALS = 5
"""Spacing of the times at which the typical pointing is evaluated to trim (linear interpolation between them;
a sixth of the time constant)."""


class _Fit:
    """One fit of the windowed statistics: the LDA class model in projection form."""

    __slots__ = (
        "column",
        "diag",
        "kept_counts",
        "leave_one_out",
        "means",
        "modelled",
        "mpm",
        "n_states",
        "pm",
        "precision",
        "scale",
        "scale_by_competitor",
        "span",
    )

    def __init__(self, modelled: np.ndarray, means: np.ndarray, precision: np.ndarray) -> None:
        self.modelled = modelled  # (K,) target indices
        self.means = means  # (K, d)
        self.precision = precision  # (d, d), or (d,) for the diagonal model
        self.pm = precision @ means.T if precision.ndim == 2 else means.T * precision[:, None]  # (d, K)
        self.mpm = means @ self.pm  # (K, K)
        self.span: np.ndarray | None = None
        self.column: np.ndarray | None = None  # per target index: its column in ``modelled`` or -1 (set by the fit)
        self.diag = diag = self.mpm.diagonal()  # mu_k' P mu_k
        # (mu_a - mu_b)' P (mu_a - mu_b) for every pair
        self.scale = diag[:, None] + diag[None, :] - self.mpm - self.mpm.T
        self.scale_by_competitor = np.ascontiguousarray(self.scale.T)  # [b, a]: ``pointing_left_out``'s layout

    def pointing(self, states: np.ndarray, column: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(z, competitor) of ``states`` (m, d) toward their targets' columns in ``modelled`` (m,) (step 2)."""
        if len(column) == 1:
            return self._pointing_one(states, int(column[0]))
        rows = np.arange(len(column))
        proj = states @ self.pm  # (m, K): x' P mu_k
        own = proj[rows, column]
        # z_ab = 2 (x - mu_b)' P (mu_a - mu_b) / scale_ab - 1, a = own column, b = each competitor
        # (take: a faster gather than fancy indexing)
        numerator = own[:, None] - proj - self.mpm.take(column, axis=1).T + self.diag
        scale = self.scale.take(column, axis=0)  # (m, K)
        valid = scale > 0.0
        valid[rows, column] = False
        # No np.errstate needed (it costs as much as the arithmetic here): the divisor is 1 where not valid.
        z = np.where(valid, 2.0 * numerator / np.where(valid, scale, 1.0) - 1.0, np.inf)
        best = z.argmin(axis=1)
        zmin = z[rows, best]
        found = np.isfinite(zmin)
        return np.where(found, zmin, np.nan), np.where(found, self.modelled[best], -1)

    def _pointing_one(self, state: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray]:
        """``pointing`` of one state (1, d) of column ``a`` (the failed state): the same product, then the same
        arithmetic on Python floats (IEEE doubles, as numpy's), a competitor at a time: a few numpy calls on (1, K)
        arrays cost more than the arithmetic."""
        proj = (state @ self.pm)[0].tolist()
        mpm, diag, scale = self.mpm[:, a].tolist(), self.diag.tolist(), self.scale[a].tolist()
        best, best_z = -1, math.inf
        for b in range(len(proj)):
            if b == a or not scale[b] > 0.0:
                continue
            z = 2.0 * (proj[a] - proj[b] - mpm[b] + diag[b]) / scale[b] - 1.0
            if z < best_z:  # the first smallest, as argmin
                best, best_z = b, z
        if best < 0 or not math.isfinite(best_z):
            return np.array([math.nan]), np.array([-1])
        return np.array([best_z]), np.array([int(self.modelled[best])])

    def pointing_left_out(self, states: np.ndarray, column: np.ndarray, in_fit: np.ndarray) -> np.ndarray:
        """(m,) z of ``states`` (of the modelled targets in ``column``); those ``in_fit`` (kept) each as if left
        out of it: its target's mean without it, mu_a - r / (n_a - 1) (r = x - mu_a), and (dense) the pooled
        covariance less the rank-one part it added, (1 - shrinkage) n_a / (n_a - 1) r r' / n (Sherman-Morrison,
        the shrinkage held), as the failed state is judged by a fit without it (module docstring, step 3). The
        others are not in the fit: their z is ``pointing``'s (both corrections are zero, exactly)."""
        m = len(column)
        rows = np.arange(m)
        residuals = states - self.means.take(column, axis=0)  # (take: a faster row gather than fancy indexing)
        weighted = residuals * self.precision if self.precision.ndim == 1 else residuals @ self.precision
        rpr = np.einsum("ij,ij->i", weighted, residuals)  # r' P r
        # The pairs below are laid out (K, m), competitor by state: each per-state factor then broadcasts, and the
        # minimum over competitors runs, along the long axis (in (m, K), with K = 2, numpy's per-row inner loops
        # took most of the time). Elementwise, the arithmetic is the same.
        rp = np.ascontiguousarray((residuals @ self.pm).T)  # (K, m): r' P mu_k
        n_a = self.kept_counts[column]
        # A lone kept state (n_a = 1) is left as is; the maximum only keeps its 1 / 0 out of the unused branch
        # (instead of an np.errstate, which costs more than this arithmetic).
        e = np.where(in_fit & (n_a > 1.0), 1.0 / np.maximum(n_a - 1.0, 1.0), 0.0)  # (m,)
        gamma = self.leave_one_out * n_a * e if self.precision.ndim == 2 else np.zeros(m)
        g = gamma / np.maximum(1.0 - gamma * rpr, 1e-3)
        # b = each competitor; delta = mu_a' - mu_b = (mu_a - mu_b) - e r
        rp_ab = rp[column, rows] - rp  # r' P (mu_a - mu_b)
        pair_scale = self.scale_by_competitor.take(column, axis=1)  # (mu_a - mu_b)' P (mu_a - mu_b)
        xb_p_ab = rp_ab + pair_scale  # (x - mu_b)' P (mu_a - mu_b)
        xb_p_r = rpr + rp_ab  # (x - mu_b)' P r
        r_p_delta = rp_ab - e * rpr
        numerator = xb_p_ab - e * xb_p_r + g * xb_p_r * r_p_delta
        scale = pair_scale - 2.0 * e * rp_ab + e * e * rpr + g * r_p_delta**2
        valid = (pair_scale > 0.0) & (scale > 0.0)
        valid[column, rows] = False
        z = np.where(valid, 2.0 * numerator / np.where(valid, scale, 1.0) - 1.0, np.inf)  # divisor 1 where not valid
        zmin = z.min(axis=0)
        return np.where(np.isfinite(zmin), zmin, np.nan)

    def _span_matrix(self) -> np.ndarray:
        """(K, K) W with r' P r's part within the span of the discriminant directions = (r' P mu) W (r' P mu)'
        (``off_axis``), computed once per fit. The span of the differences mu_a - mu_b (b != a) is the affine
        span of the means whatever a, so one matrix serves every target: with M the Gram
        matrix mu' P mu of the means, and the differences D from any one target: W = D (D' M D)^-1 D'."""
        if self.span is None:
            k = len(self.modelled)
            differences = _differences(k)
            gram = differences.T @ self.mpm @ differences
            if k == 2 and gram[0, 0] != 0.0:
                inverse = 1.0 / gram  # what np.linalg.inv gives a 1 x 1 matrix, bit for bit, without its overhead
            else:
                try:
                    inverse = np.linalg.inv(gram)
                except np.linalg.LinAlgError:  # two identical means: no direction between them
                    inverse = np.linalg.pinv(gram, hermitian=True)
            self.span = differences @ inverse @ differences.T
        return self.span

    def off_axis(self, states: np.ndarray, column: np.ndarray, *, in_fit: bool | np.ndarray = False) -> np.ndarray:
        """(m,) the squared Mahalanobis distance of each state to its target's mean, less its part within the
        span of the discriminant directions (the differences of the means, in the P metric): how far the state
        lies from its target in directions that point to no target (module docstring, step 5). ``in_fit``
        (one flag, or one per state): the states that are in the fit, whose distance is taken as if left out."""
        residuals = states - self.means.take(column, axis=0)
        weighted = residuals * self.precision if self.precision.ndim == 1 else residuals @ self.precision
        full = np.einsum("ij,ij->i", weighted, residuals)
        rp = weighted @ self.means.T  # (m, K): r' P mu_b
        # r' P (mu_a - mu_b) = (rp D)_b: the part within the span is rp W rp' (``_span_matrix``).
        out = full - np.einsum("ik,ik->i", rp @ self._span_matrix(), rp)
        np.maximum(out, 0.0, out=out)
        any_in_fit = in_fit.any() if isinstance(in_fit, np.ndarray) else in_fit  # (cheaper than np.any)
        if any_in_fit:
            # A state in the fit pulled the covariance toward itself: its distance as if left out (Sherman-Morrison
            # on the rank-one part it added, (1 - shrinkage) r r' / n), applied to the off-axis part alike. A state
            # not in it (trimmed) is as far as it is: the correction would inflate a far one without bound.
            out = np.where(in_fit, out / np.maximum(1.0 - self.leave_one_out * full, 1e-3), out)
        return out


@cache  # (one per number of targets, not one per fit)
def _differences(k: int) -> np.ndarray:
    """(k, k - 1) the differences from the first target, e_0 - e_b (b = 1..k-1): they span the same space as any
    other target's (``_Fit._span_matrix``). Read-only (shared)."""
    differences = np.zeros((k, k - 1))
    differences[0, :] = 1.0
    differences[np.arange(1, k), np.arange(k - 1)] = -1.0
    differences.setflags(write=False)
    return differences


def _reference_pointing(
    fit: _Fit, states: np.ndarray, columns: np.ndarray, kept: np.ndarray, modelled_rows: np.ndarray
) -> np.ndarray:
    """(n,) z of the reference ``states`` (NaN off the modelled targets): the kept ones, which are in ``fit``, each as
    if left out of it (``_Fit.pointing_left_out``), the others as they are (they are not in it)."""
    if modelled_rows.all():  # (the usual case: no copies)
        return fit.pointing_left_out(states, columns, kept)
    z = np.full(len(states), np.nan)
    if modelled_rows.any():
        rows = modelled_rows
        z[rows] = fit.pointing_left_out(states.compress(rows, axis=0), columns[rows], kept[rows])
    return z


class _Window:
    """Per-target counts of a sliding set of reference states, updated as states enter, leave or change their kept
    flag (all states, and the kept ones); a fit (``fit``) reads the class means and the pooled within-target
    covariance off the window's kept states: O(n d^2) (dense) or O(n d) (diagonal) per fit, one matrix product,
    and no running sums of outer products to update per state or to guard against drift."""

    def __init__(self, dim: int, *, min_states: int) -> None:
        self.dim = dim
        self.dense = dim <= DENSE_MAX_UNITS
        self.min_states = min_states
        self.counts = np.zeros(0, dtype=np.int64)  # all states per target
        self.kept_counts = np.zeros(0, dtype=np.int64)

    def _grow(self, target: int) -> None:
        if target >= len(self.counts):
            extra = np.zeros(target + 1 - len(self.counts), dtype=np.int64)
            self.counts = np.concatenate([self.counts, extra])
            self.kept_counts = np.concatenate([self.kept_counts, extra])

    def add(self, target: int, kept: bool) -> None:
        if target >= len(self.counts):  # (tested here: a call per state entering)
            self._grow(target)
        self.counts[target] += 1
        self.kept_counts[target] += kept

    def remove(self, target: int, kept: bool) -> None:
        self.counts[target] -= 1
        self.kept_counts[target] -= kept

    def set_kept(self, target: int, kept: bool) -> None:
        self.kept_counts[target] += 1 if kept else -1

    def modelled(self) -> np.ndarray:
        return (self.counts >= self.min_states).nonzero()[0]

    def fit(self, states: np.ndarray, targets: np.ndarray, kept: np.ndarray) -> _Fit | None:
        """The model of the window's kept states of the modelled targets (``states``/``targets``/``kept``: the
        window's members)."""
        modelled = self.modelled()
        if modelled.size < 2 or (self.kept_counts[modelled] < 1).any():
            return None
        column = np.full(len(self.counts), -1, dtype=np.int64)
        column[modelled] = np.arange(modelled.size)
        columns = column[targets]
        use = kept & (columns >= 0)
        x, y = states.compress(use, axis=0), columns[use]  # (compress, take: faster than indexing rows)
        counts = self.kept_counts[modelled].astype(np.float64)
        members = np.eye(modelled.size).take(y, axis=0)  # (n, K) one-hot rows (a gather: faster than comparing)
        means = (members.T @ x) / counts[:, None]
        residuals = x - means.take(y, axis=0)
        n = len(residuals)
        precision, shrinkage = shrunk_precision(residuals, dense=self.dense)
        fit = _Fit(modelled, means, precision)
        fit.leave_one_out = (1.0 - shrinkage) / n
        fit.n_states = n
        fit.kept_counts = counts
        fit.column = column
        return fit


class _Engine:
    """The attribution of failures as states arrive (module docstring, "Incremental form").

    Holds the reference states in a buffer (rows ``start:end``, in trial order), their kept flags and the
    ``_Window`` counts of those rows; ``append`` adds the next state, ``drop_before`` forgets the oldest ones,
    ``judge`` attributes a failed state from the current rows (less the row ``exclude``: leave-one-out).
    """

    def __init__(self, *, min_states: int, tau: float) -> None:
        self.min_states = min_states
        self.tau = tau
        self.window: _Window | None = None
        self.states = np.zeros((0, 0))
        self.targets = np.zeros(0, dtype=np.int64)
        self.trials = np.zeros(0)
        self.kept = np.zeros(0, dtype=bool)
        self.judged = np.zeros(0, dtype=bool)  # trimmed at least once (``_judge``)
        self.start = self.end = 0

    @property
    def size(self) -> int:
        return self.end - self.start

    @property
    def dim(self) -> int | None:
        return None if self.window is None else self.window.dim

    def append(self, x: np.ndarray, target: int, trial: float) -> None:
        if self.window is None:
            self.window = _Window(x.size, min_states=self.min_states)
            capacity = 16
            self.states = np.empty((capacity, x.size))
            self.targets = np.empty(capacity, dtype=np.int64)
            self.trials = np.empty(capacity)
            self.kept = np.empty(capacity, dtype=bool)
            self.judged = np.empty(capacity, dtype=bool)
        if self.end == len(self.targets):
            self._make_room()
        row = self.end
        self.states[row], self.targets[row], self.trials[row], self.kept[row] = x, target, trial, True
        self.judged[row] = False
        self.end += 1
        self.window.add(target, True)

    def _make_room(self) -> None:
        live = slice(self.start, self.end)
        if self.size > len(self.targets) // 2:  # more than half live: double the buffer
            capacity = 2 * len(self.targets)
            states = np.empty((capacity, self.states.shape[1]))
            targets, trials = np.empty(capacity, dtype=np.int64), np.empty(capacity)
            kept, judged = np.empty(capacity, dtype=bool), np.empty(capacity, dtype=bool)
        else:
            states, targets, trials, kept, judged = self.states, self.targets, self.trials, self.kept, self.judged
        n = self.size
        states[:n], targets[:n], trials[:n], kept[:n], judged[:n] = (
            self.states[live].copy(),
            self.targets[live].copy(),
            self.trials[live].copy(),
            self.kept[live].copy(),
            self.judged[live].copy(),
        )
        self.states, self.targets, self.trials, self.kept, self.judged = states, targets, trials, kept, judged
        self.start, self.end = 0, n

    def drop_before(self, trial: float) -> None:
        """Forget the rows of trials more than ``REFERENCE_WINDOW_TRIALS`` before ``trial``."""
        assert self.window is not None or self.start == self.end
        # (.item: a Python number, cheaper than a numpy scalar, as this runs at every trial)
        while self.start < self.end and trial - self.trials.item(self.start) > REFERENCE_WINDOW_TRIALS:
            row = self.start
            self.window.remove(self.targets.item(row), self.kept.item(row))
            self.start += 1

    def judge(
        self, x: np.ndarray, target: int, trial: int, *, form: str, exclude: int | None = None
    ) -> TrialAttribution:
        """The attribution of failed state ``x`` from the buffer's rows (less row ``exclude``)."""
        n_refs = self.size - (exclude is not None)
        window = self.window
        if window is None or n_refs <= 0:
            return _undetermined(trial, target, form, max(n_refs, 0))
        if exclude is not None:
            window.remove(self.targets.item(exclude), self.kept.item(exclude))
        try:
            return self._judge(x, target, trial, form=form, exclude=exclude, n_refs=n_refs)
        finally:
            if exclude is not None:
                window.add(self.targets.item(exclude), self.kept.item(exclude))

    def _judge(
        self, x: np.ndarray, target: int, trial: int, *, form: str, exclude: int | None, n_refs: int
    ) -> TrialAttribution:
        window = self.window
        assert window is not None
        rows = np.arange(self.start, self.end)
        if exclude is not None:
            rows = rows[rows != exclude]
        # (take, compress: row gathers faster than fancy indexing, here and below)
        states, targets, trials = self.states.take(rows, axis=0), self.targets[rows], self.trials[rows]
        kept = self.kept[rows]
        fit = window.fit(states, targets, kept)
        if fit is None or not self._models(fit, target):
            return _undetermined(trial, target, form, n_refs)
        column = fit.column
        columns = column[targets]  # each row's column in the fit (-1: target not modelled)
        modelled_rows = columns >= 0
        z = _reference_pointing(fit, states, columns, kept, modelled_rows)
        # The rows' time offsets, distances and weights, once: the steps below take their subsets.
        offset = trials - float(trial)
        distance = np.abs(offset)
        time_weights = np.exp(distance / -self.tau)  # exp(-|t' - t| / tau); |d| / -tau is -|d| / tau bit for bit
        within = distance <= REJUDGE_TRIALS

        # Trim: re-judge the kept flags near this trial, and those never judged, against the typical pointing at
        # their own trials and the off-axis test (step 5): a state that points to no target is the user's.
        near = modelled_rows & (within | ~self.judged[rows])
        finite = np.isfinite(z)  # (z is NaN off the modelled rows)
        use = kept & finite
        near_distances = None  # the off-axis distances of the near states under ``fit``, reused by step 5
        if near.any() and use.any():
            judged = near
            # The typical pointing on a grid every TRIM_GRID_TRIALS over the states near this trial, and exactly at
            # the trials of the farther ones not judged before (a few per failure: those that entered since).
            close_rows = judged & within
            far = trials[judged & ~within]
            if close_rows.any():
                close_trials = trials[close_rows]
                low, high = float(close_trials.min()), float(close_trials.max())
                grid = np.arange(low, high + TRIM_GRID_TRIALS, TRIM_GRID_TRIALS)
                if far.size:  # (the grid alone is sorted and unique already)
                    grid = _sorted_unique(np.concatenate((grid, far)))  # np.union1d(grid, far)
            else:
                grid = _sorted_unique(far)
            typical = np.interp(trials[judged], grid, _time_weighted_medians(z[use], trials[use], grid, self.tau))
            z_judged = z[judged]
            new = np.where(typical > 0.0, np.isfinite(z_judged) & (z_judged >= 0.5 * typical), kept[judged])
            outliers, near_distances = self._off_axis_outliers(
                fit, states.compress(near, axis=0), columns[near], kept[near], time_weights[near]
            )
            new &= ~outliers
            proposal = kept.copy()
            proposal[judged] = new
            # A target left with fewer than 2 kept states keeps its flags (one count of every target's).
            kept_per_target = np.bincount(targets[proposal], minlength=len(column))
            for k in fit.modelled[kept_per_target[fit.modelled] < 2]:
                mine = targets == k
                proposal[mine] = kept[mine]
            self.judged[rows[near]] = True
            changed = np.flatnonzero(proposal != kept)
            if changed.size:
                for j in changed:
                    window.set_kept(int(targets[j]), bool(proposal[j]))
                self.kept[rows[changed]] = proposal[changed]
                kept = proposal
                refit = window.fit(states, targets, kept)
                if refit is None or not self._models(refit, target):
                    return _undetermined(trial, target, form, n_refs)
                fit, near_distances = refit, None
                z = _reference_pointing(fit, states, columns, kept, modelled_rows)
                finite = np.isfinite(z)
                use = kept & finite

        z_state, competitor = fit.pointing(x[None, :], column[[target]])
        if not np.isfinite(z_state[0]) or np.count_nonzero(use) < 2:
            return _undetermined(trial, target, form, n_refs)
        typical, spread, n_eff = _typical_trend(z[use], offset[use], time_weights[use], self.tau)
        if not typical > 0.0:
            return _undetermined(trial, target, form, n_refs)
        # Step 5 and the user's split, from the references near this trial.
        close = finite & within
        weights = time_weights[close]
        distances = None if near_distances is None else near_distances[close[near]]  # close lies within near
        typical_axis, state_p = self._off_axis_p(
            fit, states.compress(close, axis=0), columns[close], use[close], weights, x, target, distances=distances
        )
        none_share = _none_share(z[close][typical_axis] / typical, weights[typical_axis], spread, n_eff)
        return _verdict(
            trial,
            target,
            form,
            float(z_state[0]) / typical,
            spread,
            n_eff,
            int(competitor[0]),
            n_refs,
            none_share=none_share,
            off_axis_p=state_p,
        )

    @staticmethod
    def _models(fit: _Fit, target: int) -> bool:
        """Whether ``fit`` models ``target``."""
        assert fit.column is not None
        return target < len(fit.column) and fit.column[target] >= 0

    def _off_axis_dof(self, fit: _Fit, kept: np.ndarray) -> int | None:
        """Chi-square's degrees of freedom of the off-axis test (step 5) under ``fit``, d - (K - 1); None where the
        test does not apply (too few ``kept`` references near the trial, or per unit)."""
        dof = self.dim - (len(fit.modelled) - 1)
        if dof < 1 or np.count_nonzero(kept) < 5 or fit.n_states < OFF_AXIS_MIN_STATES_PER_UNIT * self.dim:
            return None
        return dof

    def _off_axis_outliers(
        self, fit: _Fit, states: np.ndarray, columns: np.ndarray, kept: np.ndarray, weights: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(m,) bool: which of the reference ``states`` fail the off-axis test (step 5) calibrated on the kept ones
        (``weights``: their time weights); and their off-axis distances (None: the test does not apply)."""
        dof = self._off_axis_dof(fit, kept)
        if dof is None:
            return np.zeros(len(states), dtype=bool), None
        distances = fit.off_axis(states, columns, in_fit=kept)
        scale = _off_axis_scale(distances, kept, weights, dof)
        if scale is None:
            return np.zeros(len(states), dtype=bool), distances
        return distances * scale >= _chi2_quantile(1.0 - OFF_AXIS_ALPHA, dof), distances

    def _off_axis_p(
        self,
        fit: _Fit,
        states: np.ndarray,
        columns: np.ndarray,
        kept: np.ndarray,
        weights: np.ndarray,
        x: np.ndarray,
        target: int,
        *,
        distances: np.ndarray | None = None,
    ) -> tuple[np.ndarray, float]:
        """Step 5: which of ``states`` (references near the trial, in ``fit``'s columns) pass the off-axis test,
        and the p-value of the failed state ``x``, calibrated by the time-weighted median over the ``kept`` ones.
        ``distances``: the states' off-axis distances under ``fit`` when already known (the trimming's)."""
        dof = self._off_axis_dof(fit, kept)
        if dof is None:
            return np.ones(len(states), dtype=bool), 1.0
        if distances is None:
            distances = fit.off_axis(states, columns, in_fit=kept)
        scale = _off_axis_scale(distances, kept, weights, dof)
        if scale is None:
            return np.ones(len(states), dtype=bool), 1.0
        assert fit.column is not None
        own = float(fit.off_axis(x[None, :], fit.column[[target]])[0])
        return distances * scale < _chi2_quantile(1.0 - OFF_AXIS_ALPHA, dof), _chi2_tail(own * scale, dof)


def _off_axis_scale(distances: np.ndarray, kept: np.ndarray, weights: np.ndarray, dof: int) -> float | None:
    """The factor that puts the time-weighted median of the ``kept`` references' off-axis distances at
    chi-square's median with ``dof`` degrees of freedom (step 5's calibration); None when that median is not > 0."""
    median = _weighted_median(distances[kept], weights[kept])
    return _chi2_median(dof) / median if median > 0.0 else None


# --------------------------------------------------------------------------- step 5 and the user's split
OFF_AXIS_ALPHA = 1e-5
"""Level of the off-axis test (step 5): a state farther from its target's mean, off the discriminant axes, than
this share of its target's states would be is the user's (it points to no target)."""
OFF_AXIS_MIN_STATES_PER_UNIT = 0.5
"""The off-axis test needs at least this many kept reference states per unit (a covariance from fewer is too
rough to call a state an outlier: early causal trials with many units go without it)."""


@cache  # (a session has one or two dof: computed once, not at every failure)
def _chi2_median(dof: float) -> float:
    """Median of chi-square with ``dof`` degrees of freedom (Wilson-Hilferty)."""
    return dof * (1.0 - 2.0 / (9.0 * dof)) ** 3


@cache
def _chi2_quantile(probability: float, dof: float) -> float:
    """The chi-square quantile (Wilson-Hilferty, the inverse of ``_chi2_tail``)."""
    score = NormalDist().inv_cdf(probability)
    return dof * (1.0 - 2.0 / (9.0 * dof) + score * math.sqrt(2.0 / (9.0 * dof))) ** 3


def _chi2_tail(value: float, dof: float) -> float:
    """P(chi2_dof > value), by the Wilson-Hilferty cube-root normal approximation (good to a few percent of the
    tail probability down to 1e-6 for dof >= 3; no scipy import on the headless path)."""
    if value <= 0.0:
        return 1.0
    spread = math.sqrt(2.0 / (9.0 * dof))
    score = ((value / dof) ** (1.0 / 3.0) - (1.0 - 2.0 / (9.0 * dof))) / spread
    return 0.5 * math.erfc(score / math.sqrt(2.0))


_COMPONENT_LOCATIONS = np.array([1.0, 0.0, -1.0])[:, None]
"""The step 4 densities' centres: own target, no target, competing target."""


def _none_share(u: np.ndarray, weights: np.ndarray, spread: float, n_eff: float, iterations: int = 10) -> float:
    """The user's split between no target and the competing target, from the references themselves: the weights
    of the three components (own at 1, none at 0, competitor at -1, the step 4 densities) of the time-weighted
    references' u, fitted by EM; share = (none + 1) / (none + competitor + 2) (one pseudo-state each)."""
    if u.size == 0:
        return 0.5
    dof, scale = max(n_eff - 1.0, 1.0), spread * math.sqrt(1.0 + 1.0 / n_eff)
    # The three Student t densities (common constant and scale dropped: only their ratios matter), (3, n).
    r = (u[None, :] - _COMPONENT_LOCATIONS) / scale
    log_density = -0.5 * (dof + 1.0) * np.log1p(r * r / dof)
    density = np.exp(log_density - log_density.max(axis=0))
    share = np.array([0.8, 0.1, 0.1])
    total = weights.sum()
    by = float(total)  # (dividing by a float is cheaper than by a numpy scalar; the same division)
    for _ in range(iterations):
        joint = share[:, None] * density
        np.divide(joint, joint.sum(axis=0), out=joint)
        new = joint @ weights / by
        # EM often reaches an exact floating-point fixed point within a few iterations (long-session: 93% of the
        # judgements, mostly at the third): the later ones would only repeat it, so stopping there gives the same
        # share, bit for bit.
        if new.tolist() == share.tolist():
            break
        share = new
    counts = share * float(total**2 / (weights @ weights))  # in effective states
    return float((counts[1] + 1.0) / (counts[1] + counts[2] + 2.0))


# --------------------------------------------------------------------------- a whole session
def attribute_failures(
    states: Any,
    targets: Any,
    success: Any,
    *,
    form: str = "hindsight",
    trials: Any = None,
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
) -> list[TrialAttribution]:
    """The attribution of every failed trial of a session (trial order), in one ``form``.

    ``states`` (n, d), ``targets`` (n,) assigned target indices, ``success`` (n,) bools, ``trials`` (n,) trial
    numbers (default 1..n). Hindsight: the references of trial t are all other trials; causal: trials before t.
    """
    x, y, ok, form, numbers = session_inputs(states, targets, success, form, trials)
    min_states = check_min_states(min_states_per_target)
    tau = check_positive("time_constant_trials", time_constant_trials)
    if form == "causal":
        live = CausalAttributor(min_states_per_target=min_states, time_constant_trials=tau)
        target_list, ok_list, number_list = y.tolist(), ok.tolist(), numbers.tolist()
        judged = (
            live.observe(x[i], target=target_list[i], success=ok_list[i], trial=number_list[i]) for i in range(len(x))
        )
        return [a for a in judged if a is not None]
    # Hindsight: the rows within the window on both sides of each failure, itself left out (one pass in trial
    # order: each state enters and leaves the window once).
    engine = _Engine(min_states=min_states, tau=tau)
    out = []
    added = 0
    target_list, number_list = y.tolist(), numbers.tolist()  # (Python ints: cheaper per trial than numpy scalars)
    for i in np.flatnonzero(~ok).tolist():
        while added < len(x) and number_list[added] - number_list[i] <= REFERENCE_WINDOW_TRIALS:
            engine.append(x[added], target_list[added], float(number_list[added]))
            added += 1
        engine.drop_before(float(number_list[i]))
        row = engine.end - (added - i)
        out.append(engine.judge(x[i], target_list[i], number_list[i], form=form, exclude=row))
    return out


def reference_attribute_failures(
    states: Any,
    targets: Any,
    success: Any,
    *,
    form: str = "hindsight",
    trials: Any = None,
    min_states_per_target: int = MIN_STATES_PER_TARGET,
    time_constant_trials: float = TIME_CONSTANT_TRIALS,
) -> list[TrialAttribution]:
    """``attribute_failures`` in the batch form (``attribute_state`` per failure on its window's references,
    three trimmed fits each, steps 1-4): the implementation the incremental form replaced, kept as its reference
    (tests, ``benchmarks/attribution.py --compare``). O(window^2) per failure."""
    x, y, ok, form, numbers = session_inputs(states, targets, success, form, trials)
    out = []
    for i in np.flatnonzero(~ok):
        near = np.flatnonzero(np.abs(numbers - numbers[i]) <= REFERENCE_WINDOW_TRIALS)
        refs = near[near < i] if form == "causal" else near[near != i]
        out.append(
            attribute_state(
                x[i],
                int(y[i]),
                x[refs],
                y[refs],
                trial=int(numbers[i]),
                reference_trials=numbers[refs],
                form=form,
                min_states_per_target=min_states_per_target,
                time_constant_trials=time_constant_trials,
            )
        )
    return out


class CausalAttributor:
    """The causal attribution, live: fed one trial at a time, it attributes a failed trial from the states
    before it, as the experiment could have (what a recording logs on the ``trial`` timeline).

    It keeps only the states within ``REFERENCE_WINDOW_TRIALS`` of the last trial and their counts (memory and
    cost per trial bounded however long the session runs); ``attribute_failures(form="causal")`` is this.
    """

    def __init__(
        self,
        *,
        min_states_per_target: int = MIN_STATES_PER_TARGET,
        time_constant_trials: float = TIME_CONSTANT_TRIALS,
    ) -> None:
        self.min_states_per_target = check_min_states(min_states_per_target)
        self.time_constant_trials = check_positive("time_constant_trials", time_constant_trials)
        self._engine = _Engine(min_states=self.min_states_per_target, tau=self.time_constant_trials)
        self._n_states = 0

    @property
    def n_states(self) -> int:
        """States observed so far."""
        return self._n_states

    @property
    def n_references(self) -> int:
        """States held as references now (at most the window's)."""
        return self._engine.size

    def observe(self, state: Any, *, target: int, success: bool, trial: int | None = None) -> TrialAttribution | None:
        """This trial's causal attribution (None when it succeeded); then its state joins the references."""
        x = np.asarray(state, dtype=np.float64).ravel()
        engine = self._engine
        dim = engine.dim
        if dim is not None and x.size != dim:
            raise ValueError(f"state has dimension {x.size}, earlier states have {dim}")
        if x.size == 0:
            raise ValueError("state must have at least one unit")
        if not np.isfinite(x).all():
            raise ValueError("state contains NaN or infinite values")
        if isinstance(target, bool) or not isinstance(target, (int, np.integer)) or target < 0:
            raise ValueError(f"target must be a target index >= 0, got {target!r}")
        number = self._n_states + 1 if trial is None else int(trial)
        engine.drop_before(float(number))
        result = None
        if not bool(success):
            result = engine.judge(x, int(target), number, form="causal")
        engine.append(x, int(target), float(number))
        self._n_states += 1
        return result


def attribute_forms(
    states: Any, targets: Any, success: Any, *, trials: Any = None, **settings: Any
) -> dict[str, list[TrialAttribution]]:
    """Both forms' ``attribute_failures`` ({form: list in trial order}), as the app's ``attribute_forms`` gives."""
    return {form: attribute_failures(states, targets, success, form=form, trials=trials, **settings) for form in FORMS}
