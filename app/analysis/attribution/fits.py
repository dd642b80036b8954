"""The fits of the model (``model``): hindsight (the whole session, EM) and causal (online, trials before t).

Hindsight (``hindsight_posteriors``): EM on the whole session. E-step: each trial's class posterior under the
model; M-step: the time-weighted class means (two-sided exponential weights; the trial itself left out exactly:
a state never enters its own means, its own disengaged mean nor, therefore, its own residual), the covariance of
the leave-one-out residuals (its rank chosen by held-out likelihood), the disengaged mean and width lam and the
label-noise rates eps(success), eps(failure), omega. The covariance and the rates include the trial itself (one
state of n: the bound of the approximation is its weight, 1/n, in those pooled estimates). ``EM_ITERATIONS``
passes, O(n K d) each with one d x d eigendecomposition per candidate rank: the cost per failure does not grow
with the session's length.

Causal (``CausalMixture``): the same model fitted online (Titterington 1984; Cappe & Moulines 2009): each arriving
state gets its posterior under the model of the trials before it, which is its verdict if it failed, and that
posterior is its responsibility in the sufficient statistics (one-sided exponentially weighted class sums, the
residuals' two-fold scatter, the disengaged sums, the rate counts), updated in O(K d + d^2) per trial; the
covariance is refitted from the scatter at each failure (one eigendecomposition) and its rank re-chosen at trials
16, 32, 64, ... and every 256 after. No refit from scratch: what differs from a batch EM of the trials before t is
that past responsibilities are not revised (tested within ``CAUSAL_BOUND`` of it on simulated sessions).
"""

from __future__ import annotations

import math

import numpy as np

from app.analysis.attribution.model import Covariance, Scatter, component_logpdf, select_rank
from app.analysis.attribution.verdict import TrialAttribution, verdict

__all__ = ["CAUSAL_BOUND", "EM_ITERATIONS", "CausalMixture", "Posterior", "hindsight_posteriors", "mixture_failures"]

EM_ITERATIONS = 8
MEAN_PRIOR_STATES = 0.5
"""Pseudo-states at the session's mean state in every class mean (a class with no state yet has a mean)."""
LAMBDA_PRIOR = (4.0, 2.0)
"""The disengaged width lam's prior: its value and weight in pseudo-states."""
FAILURE_LAPSE_PRIOR = (1.0, 3.0)
"""Beta prior (lapses, engaged) of eps(failure), in pseudo-trials."""
SUCCESS_LAPSE_PRIOR = (0.5, 10.0)
"""Beta prior of eps(success)."""
COVARIANCE_TIME_CONSTANT_TRIALS = 300.0
"""Causal form: the scatter of residuals forgets with this time constant (drift of the noise, bounded memory)."""
CAUSAL_BOUND = 0.1
"""Tested bound on |p_user(online) - p_user(batch EM of the trials before t)| (most failures; the verdicts agree)."""


class Posterior:
    """Per trial: the class posterior (n, K + 1; column K = no target) and what the verdict reports."""

    def __init__(self, post: np.ndarray, log_likelihood: np.ndarray, targets: np.ndarray, enough: np.ndarray) -> None:
        n, k1 = post.shape
        rows = np.arange(n)
        self.post = post
        self.p_user = 1.0 - post[rows, targets]
        other = log_likelihood.copy()
        other[rows, targets] = -np.inf
        self.competitor = np.where(np.arange(k1 - 1)[None, :] == targets[:, None], -np.inf, post[:, :-1]).argmax(1)
        best_other = other.max(axis=1)
        # pointing: the log-likelihood ratio (nats) of its own target against the likeliest other class
        self.pointing = log_likelihood[rows, targets] - best_other
        likeliest = log_likelihood.argmax(axis=1)
        self.evidence = np.where(
            likeliest == targets, "own_target", np.where(likeliest == k1 - 1, "no_target", "other_target")
        )
        self.enough = enough


def _exp_sums(values: np.ndarray, decay: float, *, block: int = 128) -> np.ndarray:
    """Inclusive S(t) = sum_{s <= t} decay^(t - s) v_s along axis 0 (blockwise cumulative sums: no overflow)."""
    out = np.empty_like(values)
    carry = np.zeros(values.shape[1:])
    powers = decay ** np.arange(block, dtype=np.float64)
    shape = (-1,) + (1,) * (values.ndim - 1)
    for start in range(0, len(values), block):
        chunk = values[start : start + block]
        p = powers[: len(chunk)].reshape(shape)
        sums = np.cumsum(chunk / p, axis=0) * p
        out[start : start + len(chunk)] = sums + decay * p * carry
        carry = out[start + len(chunk) - 1]
    return out


def _two_sided(values: np.ndarray, decay: float) -> np.ndarray:
    """sum_{s != t} decay^|t - s| v_s: the time-weighted sums that leave each trial out."""
    return _exp_sums(values, decay) + _exp_sums(values[::-1], decay)[::-1] - 2.0 * values


def _rates(post: np.ndarray, targets: np.ndarray, success: np.ndarray) -> tuple[np.ndarray, float]:
    """(eps by outcome [failure, success], omega) from the posteriors (M-step with the Beta priors)."""
    rows = np.arange(len(targets))
    lapse = 1.0 - post[rows, targets]
    eps = np.empty(2)
    for outcome, (a, b) in ((0, FAILURE_LAPSE_PRIOR), (1, SUCCESS_LAPSE_PRIOR)):
        chosen = success == outcome
        eps[outcome] = (lapse[chosen].sum() + a) / (chosen.sum() + a + b)
    wrong = lapse - post[:, -1]
    return eps, float((wrong.sum() + 1.0) / (lapse.sum() + 2.0))


def _log_prior(targets: np.ndarray, success: np.ndarray, k: int, eps: np.ndarray, omega: float) -> np.ndarray:
    e = eps[success.astype(np.int64)][:, None]
    prior = np.broadcast_to(e * omega / max(k - 1, 1), (len(targets), k + 1)).copy()
    prior[:, k] = e[:, 0] * (1.0 - omega)
    prior[np.arange(len(targets)), targets] = 1.0 - e[:, 0]
    return np.log(prior)


def _normalize(log_joint: np.ndarray) -> np.ndarray:
    post = np.exp(log_joint - log_joint.max(axis=1, keepdims=True))
    return post / post.sum(axis=1, keepdims=True)


def hindsight_posteriors(
    states: np.ndarray, targets: np.ndarray, success: np.ndarray, *, tau: float, min_states: int
) -> Posterior:
    """EM of the whole session (module docstring); the posteriors of every trial, each left out of its means.

    Two starts, the labels taken as true and one online pass (``CausalMixture``); the fit of the larger marginal
    likelihood is kept (EM finds a local maximum: lapses masked by a covariance they widened, or an online pass's
    early mistakes kept)."""
    k = int(targets.max()) + 1
    label_start = np.zeros((len(states), k + 1))
    label_start[np.arange(len(states)), targets] = 1.0
    online = _online_start(states, targets, success, k, tau=tau, min_states=min_states)
    fits = [_em(states, targets, success, start, tau=tau) for start in (label_start, online)]
    post, log_likelihood, _ = max(fits, key=lambda fit: fit[2])
    labels = np.bincount(targets, minlength=k)
    own = labels[targets] - 1
    enough = (own >= min_states) & ((labels >= min_states).sum() - (labels[targets] >= min_states) >= 1)
    return Posterior(post, log_likelihood, targets, enough)


def _em(
    x: np.ndarray, targets: np.ndarray, success: np.ndarray, post: np.ndarray, *, tau: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """(posteriors, log-likelihoods, marginal log-likelihood) of ``EM_ITERATIONS`` from the posteriors ``post``."""
    n, d = x.shape
    k = post.shape[1] - 1
    decay = math.exp(-1.0 / tau)
    folds = np.arange(n) % 2
    grand = x.mean(axis=0)
    eps, omega = _rates(post, targets, success)
    rank = None
    for iteration in range(EM_ITERATIONS):
        weights = post[:, :k]
        counts = _two_sided(weights, decay) + MEAN_PRIOR_STATES
        sums = _two_sided(weights[:, :, None] * x[:, None, :], decay) + MEAN_PRIOR_STATES * grand
        squares = _two_sided(weights**2, decay**2) + MEAN_PRIOR_STATES**2
        inflation = 1.0 + squares / counts**2  # 1 + 1 / n_eff
        residuals = x[:, None, :] - sums / counts[:, :, None]  # (n, K, d)
        scaled = residuals / np.sqrt(inflation)[:, :, None]
        used = weights > 1e-3
        scatter = Scatter.of(scaled[used], weights[used], np.broadcast_to(folds[:, None], used.shape)[used])
        if rank is None or iteration == EM_ITERATIONS // 2:
            rank = select_rank(scatter)
        covariance = scatter.fit(rank)
        r0 = post[:, k]
        left_out = (r0.sum() - r0 + MEAN_PRIOR_STATES)[:, None]
        none_mean = ((r0 @ x) - r0[:, None] * x + MEAN_PRIOR_STATES * grand) / left_out
        lam = _lambda(float(r0 @ covariance.mahalanobis(x - none_mean)), float(r0.sum()), d)
        log_likelihood = np.empty((n, k + 1))
        log_likelihood[:, :k] = component_logpdf(covariance, residuals, inflation)
        log_likelihood[:, k] = component_logpdf(covariance, x - none_mean, np.array(lam))
        log_joint = log_likelihood + _log_prior(targets, success, k, eps, omega)
        top = log_joint.max(axis=1, keepdims=True)
        marginal = float((np.log(np.exp(log_joint - top).sum(axis=1)) + top[:, 0]).sum())
        post = _normalize(log_joint)
        eps, omega = _rates(post, targets, success)
    return post, log_likelihood, marginal


def _online_start(
    states: np.ndarray, targets: np.ndarray, success: np.ndarray, k: int, *, tau: float, min_states: int
) -> np.ndarray:
    """EM's start: each trial's posterior from one online pass (``CausalMixture``), its label where none."""
    post = np.zeros((len(states), k + 1))
    post[np.arange(len(states)), targets] = 1.0
    live = CausalMixture(tau=tau, min_states=min_states)
    live._start(states.shape[1])
    live._grow(k)  # every target from the start: the posteriors have K + 1 columns
    for i in range(len(states)):
        result = live.observe(states[i], int(targets[i]), bool(success[i]))
        if result is not None:
            post[i] = result.post[0]
    return post


def _lambda(weighted_maha: float, weight: float, d: int) -> float:
    value, prior = LAMBDA_PRIOR
    return max(1.0, (weighted_maha + prior * value * d) / (d * (weight + prior)))


class CausalMixture:
    """The model fitted online, trial by trial (module docstring): ``observe`` gives the posterior of a state from
    the trials before it, then adds the state to the sufficient statistics."""

    def __init__(self, *, tau: float, min_states: int) -> None:
        self.decay = math.exp(-1.0 / tau)
        self.cov_decay = math.exp(-1.0 / COVARIANCE_TIME_CONSTANT_TRIALS)
        self.min_states = min_states
        self.n = 0
        self.d: int | None = None

    def _start(self, d: int) -> None:
        self.d = d
        self.sums = np.zeros((0, d))
        self.counts = np.zeros(0)
        self.squares = np.zeros(0)
        self.labels = np.zeros(0, dtype=np.int64)
        self.grand_sum = np.zeros(d)
        self.none_sum, self.none_weight, self.none_maha = np.zeros(d), 0.0, 0.0
        self.lapse = np.zeros(2)  # per outcome [failure, success]
        self.trials = np.zeros(2)
        self.wrong = 0.0
        self.scatter = Scatter.empty(d)
        self.rank = 0
        self.covariance: Covariance | None = None
        self.fresh = False

    def _grow(self, k: int) -> None:
        extra = k - len(self.counts)
        if extra > 0:
            self.sums = np.vstack([self.sums, np.zeros((extra, self.d))])
            self.counts, self.squares = (
                np.append(self.counts, np.zeros(extra)),
                np.append(self.squares, np.zeros(extra)),
            )
            self.labels = np.append(self.labels, np.zeros(extra, dtype=np.int64))

    def observe(self, x: np.ndarray, target: int, success: bool) -> Posterior | None:
        """The posterior of ``x`` from the trials before it (None while the model cannot judge it); then it is
        learnt."""
        if self.d is None:
            self._start(x.size)
        self._grow(target + 1)
        k, d = len(self.counts), x.size
        labels = self.labels
        enough = labels[target] >= self.min_states and int((labels >= self.min_states).sum()) >= 2
        result = None
        post = np.zeros(k + 1)
        post[target] = 1.0
        if self.n:
            grand = self.grand_sum / self.n
            counts = self.counts + MEAN_PRIOR_STATES
            means = (self.sums + MEAN_PRIOR_STATES * grand) / counts[:, None]
            inflation = 1.0 + (self.squares + MEAN_PRIOR_STATES**2) / counts**2
            residuals = x - means
            if enough:
                if self.covariance is None or (not success and not self.fresh):
                    self._refit()
                covariance = self.covariance
                none_mean = (self.none_sum + MEAN_PRIOR_STATES * grand) / (self.none_weight + MEAN_PRIOR_STATES)
                lam = _lambda(self.none_maha, self.none_weight, d)
                log_likelihood = np.empty((1, k + 1))
                log_likelihood[0, :k] = component_logpdf(covariance, residuals, inflation)
                log_likelihood[0, k] = component_logpdf(covariance, (x - none_mean)[None, :], np.array(lam))[0]
                eps, omega = self._rates()
                y, ok = np.array([target]), np.array([success])
                post = _normalize(log_likelihood + _log_prior(y, ok, k, eps, omega))[0]
                result = Posterior(post[None, :], log_likelihood, y, np.array([True]))
                self.none_maha += post[k] * float(covariance.mahalanobis(x - none_mean))
            self._add_residuals(residuals / np.sqrt(inflation)[:, None], post[:k])
        self._learn(x, target, success, post)
        return result

    def _rates(self) -> tuple[np.ndarray, float]:
        eps = np.empty(2)
        for outcome, (a, b) in ((0, FAILURE_LAPSE_PRIOR), (1, SUCCESS_LAPSE_PRIOR)):
            eps[outcome] = (self.lapse[outcome] + a) / (self.trials[outcome] + a + b)
        return eps, (self.wrong + 1.0) / (self.lapse.sum() + 2.0)

    def _add_residuals(self, scaled: np.ndarray, weights: np.ndarray) -> None:
        self.scatter.decay(self.cov_decay)
        fold = self.n % 2
        for j in np.flatnonzero(weights > 1e-3):
            self.scatter.add(scaled[j], float(weights[j]), fold)
        self.fresh = False

    def _refit(self) -> None:
        n = self.n
        if (n >= 16 and (n & (n - 1) == 0 or n % 256 == 0)) or self.covariance is None:
            self.rank = select_rank(self.scatter)
        if self.scatter.weight.sum() > 0.0:
            self.covariance = self.scatter.fit(self.rank)
        else:  # no residual yet: unit variances of the states themselves
            self.covariance = Covariance(
                np.sqrt(np.maximum(np.var(self.sums, axis=0), 1e-6)), np.zeros((self.d, 0)), np.zeros(0), 1.0, 0.0
            )
        self.fresh = True

    def _learn(self, x: np.ndarray, target: int, success: bool, post: np.ndarray) -> None:
        k = len(self.counts)
        weights = post[:k]
        self.sums = self.decay * self.sums + weights[:, None] * x
        self.counts = self.decay * self.counts + weights
        self.squares = self.decay**2 * self.squares + weights**2
        self.labels[target] += 1
        self.grand_sum += x
        self.none_sum += post[k] * x
        self.none_weight += post[k]
        lapse = 1.0 - post[target]
        self.lapse[int(success)] += lapse
        self.trials[int(success)] += 1.0
        self.wrong += lapse - post[k]
        self.n += 1
        if self.n >= 16 and (self.n & (self.n - 1) == 0 or self.n % 256 == 0):
            self.fresh = False  # a rank re-selection is due at the next refit


def _verdict_of(posterior: Posterior, row: int, trial: int, target: int, form: str, n_refs: int) -> TrialAttribution:
    return verdict(
        trial,
        target,
        form,
        float(posterior.p_user[row]),
        enough_data=bool(posterior.enough[row]),
        evidence=str(posterior.evidence[row]),
        pointing=float(posterior.pointing[row]),
        competitor=int(posterior.competitor[row]),
        n_references=n_refs,
    )


def mixture_failures(
    states: np.ndarray,
    targets: np.ndarray,
    success: np.ndarray,
    numbers: np.ndarray,
    *,
    form: str,
    tau: float,
    min_states: int,
) -> list[TrialAttribution]:
    """The verdict on every failed trial of a session in ``form`` (checked arrays; trial numbers ``numbers``)."""
    if form == "hindsight":
        posterior = hindsight_posteriors(states, targets, success, tau=tau, min_states=min_states)
        n = len(states)
        return [
            _verdict_of(posterior, i, int(numbers[i]), int(targets[i]), form, n - 1)
            for i in np.flatnonzero(~success).tolist()
        ]
    live = CausalMixture(tau=tau, min_states=min_states)
    out = []
    for i in range(len(states)):
        result = live.observe(states[i], int(targets[i]), bool(success[i]))
        if not success[i]:
            out.append(causal_verdict(result, int(numbers[i]), int(targets[i]), i))
    return out


def causal_verdict(result: Posterior | None, trial: int, target: int, n_refs: int) -> TrialAttribution:
    """The causal verdict of ``CausalMixture.observe``'s result (None: too few states)."""
    if result is None:
        return verdict(trial, target, "causal", 0.5, enough_data=False, n_references=n_refs)
    return _verdict_of(result, 0, trial, target, "causal", n_refs)
