"""Lapses come in runs: a two-state Markov prior on engaged / lapsed over consecutive trials.

The label-noise model (``model``) draws each trial's lapse independently given its outcome. A distracted subject
stays distracted a few trials (the simulator's lapses follow a two-state chain, mean runs of 2-3 trials; real
disengagement lasts too), so a trial between two lapses is likelier one itself. Here the lapse indicator z_t
(z = 1: the class is not the assigned target) is a two-state hidden Markov chain (an HMM on the label noise):

    P(z_t = 1 | z_t-1 = 0) = a,   P(z_t = 0 | z_t-1 = 1) = b
    p(x_t, s_t | z_t) = p(x_t | z_t) P(s_t | z_t),   P(failure | z = 1) = f_1,  P(failure | z = 0) = f_0

p(x_t | z_t = 1) / p(x_t | z_t = 0) is the mixture's likelihood ratio of the state (``lapse_log_evidence``: the
lapse classes weighted by their label-noise shares, the log-likelihoods at the reported temperature), from its
fit with independent lapses (the chain does not refit the states' model: one O(n) pass on top of it). What the
chain adds is the neighbours' evidence: p_user is P(z_t = 1 | all the session) in hindsight (forward-backward,
Rabiner 1989; a, b, f_1, f_0 fitted by its EM, Baum-Welch, with Beta priors) and P(z_t = 1 | trials up to t) in
the causal form (the forward filter; a, b, f_1, f_0 from the filtered two-slice posteriors of the trials before,
the online EM of Cappe & Moulines 2009 without revision). A trial with too little data for the mixture carries
its outcome alone.

Assumptions: the runs' lengths are geometric (a first-order chain); the state's likelihood ratio given z does not
depend on the neighbours (the states are independent given the classes).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["EVIDENCE_BOUND", "RUN_PRIORS", "RunsFilter", "lapse_log_evidence", "posterior_evidence", "smoothed_lapses"]

RUN_PRIORS = {"a": (1.0, 19.0), "b": (2.0, 3.0), "f1": (3.0, 1.0), "f0": (1.0, 3.0)}
"""Beta priors (pseudo-counts: event, other) of a = P(lapse after engaged), b = P(engaged after lapse), f_1 =
P(failure | lapse) and f_0 = P(failure | engaged): runs of about 2.5 lapses, 5% of engaged trials starting one,
a lapse mostly failing."""
BAUM_WELCH_ITERATIONS = 10
"""At most this many EM passes of the chain's parameters (hindsight), until none moves by 1e-3."""
EVIDENCE_BOUND = 5.0
"""|log-likelihood ratio| of one state is bounded by this (nats; a ratio of about 150): every class contaminated by
about 1/150 of states from anywhere, i.e. the model of one state is not trusted beyond that (a session's states
are not the model's exactly: Poisson units, a moving gain). Chosen on seeds 0-9 by the worst ECE of the eight
cells other than ``reorganization``'s (0.047 at 30 nats, 0.039 at 5, 0.045 at 4); balanced accuracy unchanged.
Several lapses in a run still take p_user to 1."""


def lapse_log_evidence(
    log_likelihood: np.ndarray, log_prior: np.ndarray, targets: np.ndarray, temperature: np.ndarray, enough: np.ndarray
) -> np.ndarray:
    """(n,) log p(x_t | lapse) - log p(x_t | engaged) of each trial (0 where ``enough`` is False): the classes of a
    lapse weighted by P(c | lapse) = P(c | s) / eps(s) (the label-noise prior, ``log_prior``), the log-likelihoods
    divided by the reported temperature."""
    n = len(log_likelihood)
    rows = np.arange(n)
    scaled = log_likelihood / temperature[:, None] + log_prior
    own = scaled[rows, targets]
    others = scaled.copy()
    others[rows, targets] = -np.inf
    top = others.max(axis=1)
    lapse = top + np.log(np.exp(others - top[:, None]).sum(axis=1))
    eps = np.where(enough, -np.expm1(log_prior[rows, targets]), 1.0)  # 1 - (1 - eps); a row not judged: unused
    evidence = lapse - np.log(eps) - (own - log_prior[rows, targets])
    return np.where(enough, np.clip(evidence, -EVIDENCE_BOUND, EVIDENCE_BOUND), 0.0)


def posterior_evidence(posterior: Any) -> np.ndarray:
    """``lapse_log_evidence`` of a ``fits.Posterior`` (its rows' log-likelihoods, priors, targets, temperatures)."""
    return lapse_log_evidence(
        posterior.log_likelihood, posterior.log_prior, posterior.targets, posterior.temperature, posterior.enough
    )


def _beta_mean(events: float, total: float, prior: tuple[float, float]) -> float:
    return (events + prior[0]) / (total + prior[0] + prior[1])


def _softplus(v: float) -> float:
    """log(1 + e^v), without overflow."""
    return v + math.log1p(math.exp(-v)) if v > 0 else math.log1p(math.exp(v))


def _sigmoid(v: float) -> float:
    return 1.0 / (1.0 + math.exp(-v)) if v >= 0 else math.exp(v) / (1.0 + math.exp(v))


def _logit(p: float) -> float:
    return math.log(p) - math.log1p(-p)


def _emission(evidence: float, failed: bool, f1: float, f0: float) -> float:
    """log p(x, s | lapse) - log p(x, s | engaged)."""
    return evidence + (math.log(f1 / f0) if failed else math.log((1.0 - f1) / (1.0 - f0)))


def _pair_posteriors(last: float, v: float, a: float, b: float) -> list[float]:
    """P(z_t-1 = i, z_t = j | ...) for (i, j) = 00, 01, 10, 11, given the log odds ``last`` of z_t-1 and the log
    ratio ``v`` of everything z_t's side of the pair adds (its emission, and in hindsight its backward message)."""
    log0, log1 = -_softplus(last), -_softplus(-last)  # log P(z_t-1 = 0), log P(z_t-1 = 1)
    logs = [log0 + math.log1p(-a), log0 + math.log(a) + v, log1 + math.log(b), log1 + math.log1p(-b) + v]
    top = max(logs)
    weights = [math.exp(x - top) for x in logs]
    total = sum(weights)
    return [w / total for w in weights]


class RunsFilter:
    """The forward filter of the chain, one trial at a time (the causal form, live and in batch alike):
    ``observe(evidence, failed)`` gives P(z_t = 1 | trials up to t), then learns the trial (its two-slice posterior
    into the transition counts, its filtered posterior into the outcome counts)."""

    def __init__(self) -> None:
        self.log_odds: float | None = None
        """log odds of z = 1 given the trials so far, of the last trial (None before the first)."""
        self.transitions = [0.0, 0.0, 0.0, 0.0]
        """Expected transitions 0->0, 0->1, 1->0, 1->1 (filtered two-slice posteriors)."""
        self.outcomes = [0.0, 0.0, 0.0, 0.0]
        """Expected failures and trials of lapses, then of engaged trials."""

    def parameters(self) -> tuple[float, float, float, float]:
        """(a, b, f_1, f_0) from the counts so far and ``RUN_PRIORS``."""
        e0, e1, l0, l1 = self.transitions
        fail1, all1, fail0, all0 = self.outcomes
        return (
            _beta_mean(e1, e0 + e1, RUN_PRIORS["a"]),
            _beta_mean(l0, l0 + l1, RUN_PRIORS["b"]),
            _beta_mean(fail1, all1, RUN_PRIORS["f1"]),
            _beta_mean(fail0, all0, RUN_PRIORS["f0"]),
        )

    def observe(self, evidence: float, failed: bool) -> float:
        a, b, f1, f0 = self.parameters()
        emission = _emission(float(evidence), bool(failed), f1, f0)
        if self.log_odds is None:
            predicted = a / (a + b)  # the chain's stationary lapse rate
        else:
            last = _sigmoid(self.log_odds)
            predicted = last * (1.0 - b) + (1.0 - last) * a
            pairs = _pair_posteriors(self.log_odds, emission, a, b)
            self.transitions = [c + p for c, p in zip(self.transitions, pairs, strict=True)]
        self.log_odds = _logit(predicted) + emission
        q = _sigmoid(self.log_odds)
        self.outcomes[0] += q * failed
        self.outcomes[1] += q
        self.outcomes[2] += (1.0 - q) * failed
        self.outcomes[3] += 1.0 - q
        return q


def smoothed_lapses(evidence: np.ndarray, failed: np.ndarray) -> np.ndarray:
    """(n,) P(z_t = 1 | the whole session): forward-backward of the chain, its parameters fitted by Baum-Welch
    (``BAUM_WELCH_ITERATIONS``, ``RUN_PRIORS``), in the log-odds form of a two-state chain (scalar recursions)."""
    evidence, failed = np.asarray(evidence, dtype=np.float64), np.asarray(failed, dtype=bool)
    a, b, f1, f0 = (_beta_mean(0.0, 0.0, RUN_PRIORS[key]) for key in ("a", "b", "f1", "f0"))
    smoothed = np.zeros(len(evidence))
    for _ in range(BAUM_WELCH_ITERATIONS):
        emission = evidence + np.where(failed, math.log(f1 / f0), math.log((1.0 - f1) / (1.0 - f0)))
        previous = smoothed
        smoothed, pairs = _forward_backward(emission.tolist(), a, b)
        a = _beta_mean(pairs[1], pairs[0] + pairs[1], RUN_PRIORS["a"])
        b = _beta_mean(pairs[2], pairs[2] + pairs[3], RUN_PRIORS["b"])
        f1 = _beta_mean(float(smoothed[failed].sum()), float(smoothed.sum()), RUN_PRIORS["f1"])
        f0 = _beta_mean(float((1 - smoothed)[failed].sum()), float((1 - smoothed).sum()), RUN_PRIORS["f0"])
        if np.abs(smoothed - previous).max() < 1e-3:
            break
    return smoothed


def _forward_backward(emission: list[float], a: float, b: float) -> tuple[np.ndarray, list[float]]:
    """(P(z_t = 1 | all), expected transitions [0->0, 0->1, 1->0, 1->1]) of the chain with log-likelihood ratios
    ``emission`` (bounded: ``EVIDENCE_BOUND`` and the outcome's ratio, so their exponentials are safe): the scaled
    forward and backward messages in probabilities (one multiply-add recursion each), the two-slice posteriors of
    every pair of neighbours in one array operation."""
    n = len(emission)
    like = np.exp(np.clip(emission, -700.0, 700.0)).tolist()  # p(x, s | lapse) / p(x, s | engaged)
    forward = [0.0] * n  # P(z_t = 1 | up to t)
    p = a / (a + b)
    for t in range(n):
        lapse = p * like[t]
        q = lapse / (lapse + 1.0 - p)
        forward[t] = q
        p = q * (1.0 - b) + (1.0 - q) * a
    backward = [0.5] * n  # beta_t(1) / (beta_t(0) + beta_t(1)), each message scaled
    for t in range(n - 2, -1, -1):
        one = backward[t + 1] * like[t + 1]
        zero = 1.0 - backward[t + 1]
        stay, leave = (1.0 - a) * zero + a * one, b * zero + (1.0 - b) * one
        backward[t] = leave / (stay + leave)
    f, r = np.array(forward), np.array(backward)
    smoothed = f * r / (f * r + (1.0 - f) * (1.0 - r))
    # P(z_t-1 = i, z_t = j | all) proportional to P(z_t-1 = i | up to t-1) T_ij e_j(t) beta_t(j)
    prev, nxt = f[:-1, None], np.stack([1.0 - r[1:], r[1:] * np.asarray(like[1:])], axis=1)
    pairs = np.concatenate([(1.0 - prev) * np.array([1.0 - a, a]) * nxt, prev * np.array([b, 1.0 - b]) * nxt], axis=1)
    pairs /= pairs.sum(axis=1, keepdims=True)
    return smoothed, pairs.sum(axis=0).tolist()
