"""The ceiling of the attribution: the Bayes posterior of a lapse with the simulator's true parameters.

For every trial t of a simulated session the oracle knows what ``sim.subject`` drew the state from: the tuning in
force (``sim.truth.TuningSnapshot``: drifted baselines, depths and preferred directions after any reorganization,
the active channels, the co-adaptation gain of the trial), the noise model (spike counts over the decode window,
Poisson, or gamma-Poisson of Fano factor F: shape m / (F - 1), scale F - 1; the mean m scaled by a shared gain
exp(sd z - sd^2 / 2), z ~ N(0, 1)) and the lapses (the engaged/distracted Markov chain, the wrong-target share,
a wrong target drawn uniformly among the others, a disengaged state untuned or tuned to a direction drawn
uniformly on the arcs away from the targets). The likelihood of the trial's counts k under each class c:

    p(k | c) = integral over z of prod_i p(k_i | g(z) m_ci) N(z) dz     (Gauss-Hermite, ``GAIN_NODES`` nodes)
    p(k | lapse) = w / (K - 1) sum_{j != y} p(k | j) + (1 - w) p(k | disengaged)

with p(k | disengaged) averaged over ``DIRECTION_NODES`` directions (midpoint rule) when it is tuned. The state
judged is the trial's first (the one the attribution judges; a center-out trial's later states are not used).

Three posteriors of the lapse (``OracleForm``):

- ``per-trial``: P(lapse_t | k_t, y_t) with the chain's marginal P(lapse_t) as the prior: the best any method
  judging a trial's state alone can do (it ignores that lapses come in runs);
- ``hindsight``: P(lapse_t | k_1..n, y_1..n), the chain's forward-backward (Rabiner 1989) with the true
  transition probabilities: the runs used, every trial of the session seen;
- ``causal``: P(lapse_t | k_1..t, y_1..t), the forward filter alone.

The outcome adds nothing to these in the two-target task: the decoder's action is a function of the state and of
the trials before, so P(failure | k, y, lapse) = P(failure | k, y). In center-out the steps after the first also
decide the outcome, and the oracle does not use them (nor the outcome): there it is a bound for a method judging
the first state, not for one that also reads the trial's later states. States clipped at the ceiling rate are
taken as unclipped (no scenario reaches it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.polynomial.hermite_e import hermegauss
from scipy.special import gammaln, logsumexp

from app.experiment.loop import SessionCache, trials
from app.experiment.records import Session
from app.experiment.scenarios import TWO_TARGET_TASK, Scenario
from sim import Arm
from sim.truth import TuningSnapshot, disengaged_directions

__all__ = ["GAIN_NODES", "ORACLE_FORMS", "SessionTruth", "lapse_likelihoods", "oracle_posteriors", "run_with_truth"]

GAIN_NODES = 24
"""Gauss-Hermite nodes of the integral over the shared gain's log (exact to far below the posteriors' precision)."""
DIRECTION_NODES = 72
"""Midpoint nodes of the average over a tuned disengaged state's direction."""
ORACLE_FORMS = ("per-trial", "hindsight", "causal")
"""The oracle's posteriors (module docstring)."""


@dataclass(frozen=True, eq=False)
class SessionTruth:
    """What the simulator drew a session's states from (module docstring)."""

    snapshots: tuple[TuningSnapshot, ...]
    """The tuning in force on each trial."""
    target_directions_rad: np.ndarray
    """(K,) the direction a state tuned to each target intends (its first state, from the hand at home)."""
    disengaged_directions_rad: np.ndarray | None
    """Quadrature directions of a disengaged lapse (None: untuned, the baseline)."""
    window_secs: float
    """The decode window the counts are taken over."""
    fano_factor: float
    shared_gain_sd: float
    lapse_rate: float
    """The chain's stationary lapse rate."""
    p_engaged_to_distracted: float
    p_distracted_to_engaged: float
    wrong_target_share: float
    engaged_from_start: int


def run_with_truth(scenario: Scenario, seed: int, cache: SessionCache) -> tuple[Session, SessionTruth]:
    """Run the session as ``run_session`` does (the same records, from ``cache``) and read the subject's tuning
    after each trial (the gain: the trial's own, recorded in its step info)."""
    snapshots, session, env = [], None, None
    for record, _, current in trials(scenario, seed, cache=cache):
        session, env = current, cache.env(scenario) if env is None else env
        snapshots.append(TuningSnapshot.of(env.subject, gain=float(record.infos[0]["gain"])))
    assert session is not None and env is not None
    subject, config = env.subject, scenario.subject
    if scenario.task == TWO_TARGET_TASK:
        directions, window = subject.target_angles_rad, env.protocol_config.window_secs
    else:  # center-out: the first state intends the direction from the hand at home to the target
        arm = env.arm
        directions = np.array([Arm.plane_angle(arm.home_xyz_m, xyz) for xyz in arm.target_xyz_m])
        window = env.task_config.step_window_secs
    lapses = config.lapses
    away = None
    if lapses.disengaged_tuned:
        away = disengaged_directions(subject.target_angles_rad, lapses.disengaged_margin_rad, DIRECTION_NODES)
    truth = SessionTruth(
        snapshots=tuple(snapshots),
        target_directions_rad=np.asarray(directions, dtype=np.float64),
        disengaged_directions_rad=away,
        window_secs=float(window),
        fano_factor=config.population.fano_factor,
        shared_gain_sd=config.population.shared_gain_sd,
        lapse_rate=lapses.rate,
        p_engaged_to_distracted=lapses.p_engaged_to_distracted,
        p_distracted_to_engaged=lapses.p_distracted_to_engaged,
        wrong_target_share=lapses.wrong_target_share,
        engaged_from_start=lapses.engaged_from_start,
    )
    return session, truth


def count_log_likelihoods(counts: np.ndarray, means: np.ndarray, *, fano_factor: float, gain_sd: float) -> np.ndarray:
    """(C,) log p(counts | class c) of one trial's counts (n,) under each class's mean counts (C, n), the shared
    gain integrated out (module docstring); a count above 0 where the mean is 0 has likelihood 0."""
    k = np.asarray(counts, dtype=np.float64)
    if gain_sd > 0.0:
        nodes, weights = hermegauss(GAIN_NODES)
        log_gains = gain_sd * nodes - 0.5 * gain_sd**2
        log_weights = np.log(weights / math.sqrt(2.0 * math.pi))
    else:
        log_gains, log_weights = np.zeros(1), np.zeros(1)
    silent = means <= 0.0
    impossible = (silent & (k[None, :] > 0)).any(axis=1)
    safe = np.where(silent, 1.0, means)
    if fano_factor == 1.0:  # Poisson: sum_i k_i log(g m_i) - g m_i - log k_i!, one sum per class for every g
        first = np.where(silent, 0.0, k[None, :] * np.log(safe)).sum(axis=1)
        total = np.where(silent, 0.0, means).sum(axis=1)
        per_gain = k.sum() * log_gains[None, :] + first[:, None] - np.exp(log_gains)[None, :] * total[:, None]
        per_gain -= gammaln(k + 1.0).sum()
    else:  # gamma-Poisson: shape r = g m / e, success odds e / (1 + e) per count
        extra = fano_factor - 1.0
        per_gain = np.empty((len(means), len(log_gains)))
        for g, log_gain in enumerate(log_gains):
            r = safe * math.exp(log_gain) / extra
            terms = gammaln(k + r) - gammaln(r) - gammaln(k + 1.0) - r * math.log1p(extra)
            terms += k * math.log(extra / (1.0 + extra))
            per_gain[:, g] = np.where(silent, 0.0, terms).sum(axis=1)
    out = logsumexp(per_gain + log_weights[None, :], axis=1)
    return np.where(impossible, -np.inf, out)


def lapse_likelihoods(states: np.ndarray, targets: np.ndarray, truth: SessionTruth) -> np.ndarray:
    """(n, 2): log p(state_t | engaged), log p(state_t | lapse) of each trial (module docstring)."""
    k = len(truth.target_directions_rad)
    directions: list[float | None] = [float(a) for a in truth.target_directions_rad]
    away = truth.disengaged_directions_rad
    directions += [None] if away is None else [float(a) for a in away]
    out = np.empty((len(states), 2))
    w = truth.wrong_target_share
    for t, (state, snapshot) in enumerate(zip(states, truth.snapshots, strict=True)):
        counts = np.rint(state * truth.window_secs)
        means = snapshot.mean_rates_hz(directions) * truth.window_secs
        ll = count_log_likelihoods(counts, means, fano_factor=truth.fano_factor, gain_sd=truth.shared_gain_sd)
        y = int(targets[t])
        wrong = np.delete(ll[:k], y)
        disengaged = logsumexp(ll[k:]) - math.log(len(ll) - k)
        parts = [logsumexp(wrong) + math.log(w / (k - 1)) if w > 0 else -np.inf]
        parts.append(disengaged + math.log(1.0 - w) if w < 1 else -np.inf)
        out[t] = ll[y], logsumexp(parts)
    return out


def oracle_posteriors(log_likelihoods: np.ndarray, truth: SessionTruth) -> dict[str, np.ndarray]:
    """{form: (n,) P(lapse_t | ...)} for each of ``ORACLE_FORMS`` from the per-trial log-likelihoods (n, 2) of
    ``lapse_likelihoods``: the chain's marginal prior, its forward filter and its forward-backward."""
    n = len(log_likelihoods)
    forced = np.arange(n) < truth.engaged_from_start
    like = np.exp(log_likelihoods - log_likelihoods.max(axis=1, keepdims=True))
    like[forced, 1] = 0.0  # the first trials are engaged by construction
    a, b = truth.p_engaged_to_distracted, truth.p_distracted_to_engaged
    transition = np.array([[1.0 - a, a], [b, 1.0 - b]])
    first = np.array([1.0, 0.0]) if truth.engaged_from_start > 0 else np.array([1 - truth.lapse_rate, truth.lapse_rate])
    prior, filtered = np.empty((n, 2)), np.empty((n, 2))
    predicted = first
    for t in range(n):  # forward: prior[t] = P(c_t | k_1..t-1), filtered[t] = P(c_t | k_1..t)
        prior[t] = predicted
        joint = predicted * like[t]
        filtered[t] = joint / joint.sum()
        predicted = filtered[t] @ transition
    smoothed = filtered.copy()
    for t in range(n - 2, -1, -1):  # backward (Rauch-Tung-Striebel form of the two-state smoother)
        ratio = smoothed[t + 1] / np.maximum(filtered[t] @ transition, 1e-300)
        smoothed[t] = filtered[t] * (transition @ ratio)
        smoothed[t] /= smoothed[t].sum()
    marginal = np.empty((n, 2))
    state = first
    for t in range(n):  # the chain's marginal, no state seen (forced trials engaged)
        state = np.array([1.0, 0.0]) if forced[t] else state
        marginal[t] = state
        state = state @ transition
    joint = marginal * like
    return {
        "per-trial": joint[:, 1] / joint.sum(axis=1),
        "hindsight": smoothed[:, 1],
        "causal": filtered[:, 1],
    }
