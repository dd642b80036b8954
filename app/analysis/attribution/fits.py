"""The fits of the model (``model``): hindsight (the whole session, EM) and causal (online, the trials before t).

Both fit the same model. The M-step's weight of a state in a class is its posterior times its Student t
precision (dof + d) / (dof + m), m its Mahalanobis distance (``model.component_logpdf``): a far state counts less
in the means and the covariance, which keeps lapses from widening the covariance that should expose them.

Hindsight (``hindsight_posteriors``): EM on the whole session, ``EM_ITERATIONS`` passes. E-step: each trial's class
posterior; M-step: the time-weighted class means (two-sided exponential weights, the trial itself left out
exactly: a state never enters its own class means nor its own disengaged mean), the covariance of the leave-one-out
residuals (rank chosen by held-out likelihood), the disengaged mean and width lam, the label-noise rates. The
covariance and the rates include the trial itself: one state of n, the bound of the approximation is its weight
(1/n) in those pooled estimates. EM starts from one online pass (the causal fit): its posteriors of the failures,
the labels of the successes (started from the labels alone, EM stays where lapses widened the covariance and hide;
started from the online posteriors of the successes too, it keeps the online pass's early mistakes). Cost O(n K d)
per pass plus an eigendecomposition per fold and rank candidate: flat per failure in the session's length.

Causal (``CausalMixture``): the model fitted online (Titterington 1984; Cappe & Moulines 2009, online EM): each
arriving state gets its posterior under the model of the trials before it (its verdict, if it failed), and that
posterior is its weight in the sufficient statistics: one-sided exponentially weighted class sums, the residuals'
two-fold scatter, the disengaged sums, the rate counts; O(K d + d^2) per trial, the covariance refitted from the
scatter now and then (``REFIT_SHARE``). Online, a responsibility is never revised, so a failure mode EM corrects by
itself would stay: after a reorganization every state looks like no target and nothing would teach the targets'
new means. So a success enters its own target's sums with weight 1 (the reward says it reached its target) and
never the disengaged sums. Against a batch EM of the trials before t, the difference is that past posteriors are
not revised (tests: within ``CAUSAL_BOUND``).

p_user, reported: hindsight, the posterior; causal, the posterior with the log-likelihoods divided by
``CAUSAL_TEMPERATURE`` (= 3): on the simulated sessions the online fit's likelihood ratios are overconfident (its
few early states, a model the cortex-like units do not follow exactly). Chosen on seeds 0-9 of the four fast
validation scenarios among 1, 1.5, 2, 3, 4, 6: the smallest worst-scenario ECE (1: 0.160, 3: 0.092), the pooled
log-loss near its minimum (0.443 -> 0.294). On sessions drawn from the model itself it is not needed (tests).
"""

from __future__ import annotations

import math

import numpy as np

from app.analysis.attribution.model import Covariance, Scatter, component_logpdf, select_rank
from app.analysis.attribution.verdict import TrialAttribution, verdict

__all__ = ["CAUSAL_BOUND", "EM_ITERATIONS", "CausalMixture", "Posterior", "hindsight_posteriors", "mixture_failures"]

EM_ITERATIONS = 8
DOF = 10.0
"""Degrees of freedom of the Student t emissions (Poisson counts, gain fluctuations and a moving target make far
states commoner than a Gaussian says; measured on seeds 0-9, the t took near-targets' hindsight balanced accuracy
from 0.88 to 0.96)."""
MEAN_PRIOR_STATES = 0.5
"""Pseudo-states at the session's mean state in every class mean (a class with no state yet has a mean)."""
LAMBDA_PRIOR = (8.0, 2.0)
"""The width lam of a state disengaged elsewhere: its prior value and weight in pseudo-states."""
FAILURE_LAPSE_PRIOR = (1.0, 3.0)
"""Beta prior (lapses, engaged) of eps(failure), in pseudo-trials."""
SUCCESS_LAPSE_PRIOR = (0.5, 10.0)
"""Beta prior of eps(success)."""
LAPSE_RATE_MAX = np.array([0.8, 0.2])
"""The largest eps(failure), eps(success): the labels are mostly right, a success's above all (without the bound,
EM may find a session whose targets swap identities in part, most successes lapses and most failures engaged)."""
COVARIANCE_TIME_CONSTANT_TRIALS = 300.0
"""Causal form: the scatter of residuals forgets with this time constant (drift of the noise, bounded memory)."""
REFIT_SHARE = 0.05
"""Causal form: the covariance is refitted from the scatter (one eigendecomposition) once the trials since the last
refit reach this share of the scatter's memory, min(n, 300): every trial early, every 15 in a long session; its
rank is re-chosen at trials 16, 32, 64, ... and every 256."""
CAUSAL_TEMPERATURE = 3.0
"""The causal p_user divides the log-likelihoods by this (module docstring); the fit itself does not."""
CAUSAL_BOUND = 0.1
"""Tested bound on |p_user(online) - p_user(batch EM of the trials before t)| (most failures; the verdicts agree)."""


class Posterior:
    """Per trial: the class posterior (n, K + 2; columns K and K + 1: no target, at baseline and elsewhere) and what
    the verdict reports."""

    def __init__(
        self,
        post: np.ndarray,
        log_likelihood: np.ndarray,
        log_prior: np.ndarray,
        targets: np.ndarray,
        enough: np.ndarray,
        *,
        temperature: float = 1.0,
    ) -> None:
        n, k2 = post.shape
        k = k2 - 2
        rows = np.arange(n)
        self.post = post
        reported = post if temperature == 1.0 else _normalize(log_likelihood / temperature + log_prior)
        self.p_user = 1.0 - reported[rows, targets]
        others = np.where(np.arange(k)[None, :] == targets[:, None], -np.inf, post[:, :k])
        self.competitor = others.argmax(axis=1)
        other = log_likelihood.copy()
        other[rows, targets] = -np.inf
        # pointing: the log-likelihood ratio (nats) of its own target against the likeliest other class
        self.pointing = log_likelihood[rows, targets] - other.max(axis=1)
        likeliest = log_likelihood.argmax(axis=1)
        self.evidence = np.where(
            likeliest == targets, "own_target", np.where(likeliest >= k, "no_target", "other_target")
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
        out[start : start + len(chunk)] = np.cumsum(chunk / p, axis=0) * p + decay * p * carry
        carry = out[start + len(chunk) - 1]
    return out


def _two_sided(values: np.ndarray, decay: float) -> np.ndarray:
    """sum_{s != t} decay^|t - s| v_s: the time-weighted sums that leave each trial out."""
    return _exp_sums(values, decay) + _exp_sums(values[::-1], decay)[::-1] - 2.0 * values


Rates = tuple[np.ndarray, float, float]
"""(eps by outcome [failure, success], omega: the wrong-target share of lapses, rho: the baseline share of the
disengaged)."""


def _rates(post: np.ndarray, targets: np.ndarray, success: np.ndarray) -> Rates:
    """The label-noise rates from the posteriors (M-step with the Beta priors)."""
    k = post.shape[1] - 2
    lapse = 1.0 - post[np.arange(len(targets)), targets]
    sums = np.array([lapse[~success].sum(), lapse[success].sum()])
    counts = np.array([np.count_nonzero(~success), np.count_nonzero(success)])
    none = post[:, k:].sum(axis=0)
    return _bounded_rates(sums, counts, float(lapse.sum() - none.sum()), float(none[0]), float(none.sum()))


def _bounded_rates(lapses: np.ndarray, trials: np.ndarray, wrong: float, baseline: float, none: float) -> Rates:
    (a_f, b_f), (a_s, b_s) = FAILURE_LAPSE_PRIOR, SUCCESS_LAPSE_PRIOR
    eps = (lapses + np.array([a_f, a_s])) / (trials + np.array([a_f + b_f, a_s + b_s]))
    omega = (wrong + 1.0) / (float(lapses.sum()) + 2.0)
    return np.minimum(eps, LAPSE_RATE_MAX), omega, (baseline + 1.0) / (none + 2.0)


def _log_prior(targets: np.ndarray, success: np.ndarray, k: int, rates: Rates) -> np.ndarray:
    eps, omega, rho = rates
    e = eps[success.astype(np.int64)][:, None]
    prior = np.broadcast_to(e * omega / max(k - 1, 1), (len(targets), k + 2)).copy()
    prior[:, k] = e[:, 0] * (1.0 - omega) * rho
    prior[:, k + 1] = e[:, 0] * (1.0 - omega) * (1.0 - rho)
    prior[np.arange(len(targets)), targets] = 1.0 - e[:, 0]
    return np.log(prior)


def _normalize(log_joint: np.ndarray) -> np.ndarray:
    post = np.exp(log_joint - log_joint.max(axis=1, keepdims=True))
    return post / post.sum(axis=1, keepdims=True)


def _lambda(weighted_maha: float, weight: float, d: int) -> float:
    value, prior = LAMBDA_PRIOR
    return max(1.0, (weighted_maha + prior * value * d) / (d * (weight + prior)))


def hindsight_posteriors(
    states: np.ndarray, targets: np.ndarray, success: np.ndarray, *, tau: float, min_states: int
) -> Posterior:
    """EM of the whole session (module docstring); the posteriors of every trial, each left out of its means."""
    x = states
    n, d = x.shape
    k = int(targets.max()) + 1
    decay = math.exp(-1.0 / tau)
    post = _online_start(x, targets, success, k, tau=tau, min_states=min_states)
    folds = np.arange(n) % 2
    grand = x.mean(axis=0)
    rates = _rates(post, targets, success)
    rank = None
    robust = np.ones_like(post)  # the t precisions of each state in each class
    for iteration in range(EM_ITERATIONS):
        learnt = post * robust
        weights = learnt[:, :k]
        counts = _two_sided(weights, decay) + MEAN_PRIOR_STATES
        sums = _two_sided(weights[:, :, None] * x[:, None, :], decay) + MEAN_PRIOR_STATES * grand
        squares = _two_sided(weights**2, decay**2) + MEAN_PRIOR_STATES**2
        inflation = 1.0 + squares / counts**2  # 1 + 1 / n_eff
        residuals = x[:, None, :] - sums / counts[:, :, None]  # (n, K, d)
        used = weights > 1e-2
        scaled = residuals[used] / np.sqrt(inflation[used])[:, None]
        scatter = Scatter.of(scaled, weights[used], np.broadcast_to(folds[:, None], used.shape)[used])
        if rank is None or iteration == EM_ITERATIONS // 2:
            rank = select_rank(scatter)
        covariance = scatter.fit(rank)
        r0, wide = learnt[:, k:].sum(axis=1), learnt[:, k + 1]
        none_mean = ((r0 @ x) - r0[:, None] * x + MEAN_PRIOR_STATES * grand) / (r0.sum() - r0 + MEAN_PRIOR_STATES)[
            :, None
        ]
        lam = _lambda(float(wide @ covariance.mahalanobis(x - none_mean)), float(wide.sum()), d)
        log_likelihood = np.empty((n, k + 2))
        log_likelihood[:, :k], robust[:, :k] = component_logpdf(covariance, residuals, inflation, DOF)
        for column, width in ((k, 1.0), (k + 1, lam)):
            log_likelihood[:, column], robust[:, column] = component_logpdf(
                covariance, x - none_mean, np.array(width), DOF
            )
        log_prior = _log_prior(targets, success, k, rates)
        post = _normalize(log_likelihood + log_prior)
        rates = _rates(post, targets, success)
    labels = np.bincount(targets, minlength=k)
    enough = (labels[targets] - 1 >= min_states) & ((labels >= min_states).sum() - (labels[targets] >= min_states) >= 1)
    return Posterior(post, log_likelihood, log_prior, targets, enough)


def _online_start(
    states: np.ndarray, targets: np.ndarray, success: np.ndarray, k: int, *, tau: float, min_states: int
) -> np.ndarray:
    """EM's start: the online pass's posterior of each failure (``CausalMixture``), the label of each success."""
    post = np.zeros((len(states), k + 2))
    post[np.arange(len(states)), targets] = 1.0
    live = CausalMixture(tau=tau, min_states=min_states, n_targets=k)
    for i in range(len(states)):
        result = live.observe(states[i], int(targets[i]), bool(success[i]))
        if result is not None and not success[i]:
            post[i] = result.post[0]
    return post


class CausalMixture:
    """The model fitted online, trial by trial (module docstring): ``observe`` gives the posterior of a state from
    the trials before it, then adds the state to the sufficient statistics."""

    def __init__(self, *, tau: float, min_states: int, n_targets: int = 0) -> None:
        self.decay = math.exp(-1.0 / tau)
        self.cov_decay = math.exp(-1.0 / COVARIANCE_TIME_CONSTANT_TRIALS)
        self.min_states = min_states
        self.n_targets = n_targets
        self.n = 0
        self.d: int | None = None

    def _start(self, d: int) -> None:
        self.d = d
        self.sums = np.zeros((0, d))
        self.counts, self.squares = np.zeros(0), np.zeros(0)
        self.labels = np.zeros(0, dtype=np.int64)
        self.grand_sum = np.zeros(d)
        self.none_sum, self.none_weight, self.none_maha = np.zeros(d), 0.0, 0.0
        self.lapse, self.trials, self.wrong = np.zeros(2), np.zeros(2), 0.0  # per outcome [failure, success]
        self.baseline, self.none, self.wide_weight = 0.0, 0.0, 0.0
        self.scatter = Scatter.empty(d)
        self.rank, self.refitted, self.reselect = 0, 0, False
        self.covariance: Covariance | None = None
        self._grow(self.n_targets)

    def _grow(self, k: int) -> None:
        extra = k - len(self.counts)
        if extra > 0:
            self.sums = np.vstack([self.sums, np.zeros((extra, self.d))])
            self.counts = np.append(self.counts, np.zeros(extra))
            self.squares = np.append(self.squares, np.zeros(extra))
            self.labels = np.append(self.labels, np.zeros(extra, dtype=np.int64))

    def observe(self, x: np.ndarray, target: int, success: bool) -> Posterior | None:
        """The posterior of ``x`` from the trials before it (None while the model cannot judge it); then it is
        learnt."""
        if self.d is None:
            self._start(x.size)
        self._grow(target + 1)
        k, d = len(self.counts), x.size
        enough = self.labels[target] >= self.min_states and int((self.labels >= self.min_states).sum()) >= 2
        result = None
        post = np.zeros(k + 2)
        post[target] = 1.0
        learnt = post.copy()
        if self.n:
            grand = self.grand_sum / self.n
            counts = self.counts + MEAN_PRIOR_STATES
            means = (self.sums + MEAN_PRIOR_STATES * grand) / counts[:, None]
            inflation = 1.0 + (self.squares + MEAN_PRIOR_STATES**2) / counts**2
            residuals = x - means
            if enough:
                due = max(1.0, REFIT_SHARE * min(self.n, COVARIANCE_TIME_CONSTANT_TRIALS))
                if self.covariance is None or self.n - self.refitted >= due:
                    self._refit()
                covariance = self.covariance
                none_mean = (self.none_sum + MEAN_PRIOR_STATES * grand) / (self.none_weight + MEAN_PRIOR_STATES)
                lam = _lambda(self.none_maha, self.wide_weight, d)
                log_likelihood = np.empty((1, k + 2))
                robust = np.empty(k + 2)
                log_likelihood[0, :k], robust[:k] = component_logpdf(covariance, residuals, inflation, DOF)
                none_log, none_robust = component_logpdf(
                    covariance, (x - none_mean)[None, :], np.array([1.0, lam]), DOF
                )
                log_likelihood[0, k:], robust[k:] = none_log, none_robust
                log_prior = _log_prior(np.array([target]), np.array([success]), k, self._rates())
                post = _normalize(log_likelihood + log_prior)[0]
                result = Posterior(
                    post[None, :], log_likelihood, log_prior, np.array([target]), np.array([True]),
                    temperature=CAUSAL_TEMPERATURE,
                )  # fmt: skip
                if not success:  # (a success is its target's: module docstring)
                    learnt = post * robust
                    self.none_maha += learnt[k + 1] * float(covariance.mahalanobis(x - none_mean))
                    self.wide_weight += learnt[k + 1]
            self._add_residuals(residuals / np.sqrt(inflation)[:, None], learnt[:k])
        self._learn(x, target, success, post, learnt)
        return result

    def _rates(self) -> Rates:
        return _bounded_rates(self.lapse, self.trials, self.wrong, self.baseline, self.none)

    def _add_residuals(self, scaled: np.ndarray, weights: np.ndarray) -> None:
        self.scatter.decay(self.cov_decay)
        for j in np.flatnonzero(weights > 1e-2):
            self.scatter.add(scaled[j], float(weights[j]), self.n % 2)

    def _refit(self) -> None:
        if self.reselect or self.covariance is None:
            self.rank, self.reselect = select_rank(self.scatter), False
        if self.scatter.weight.sum() > 0.0:
            self.covariance = self.scatter.fit(self.rank)
        else:  # no residual yet: unit variances
            self.covariance = Covariance(np.ones(self.d), np.zeros((self.d, 0)), np.zeros(0), 1.0, 0.0)
        self.refitted = self.n

    def _learn(self, x: np.ndarray, target: int, success: bool, post: np.ndarray, learnt: np.ndarray) -> None:
        """Add ``x`` to the statistics: the sums with the M-step's weights ``learnt``, the rates with ``post``."""
        k = len(self.counts)
        self.sums = self.decay * self.sums + learnt[:k, None] * x
        self.counts = self.decay * self.counts + learnt[:k]
        self.squares = self.decay**2 * self.squares + learnt[:k] ** 2
        self.labels[target] += 1
        self.grand_sum += x
        self.none_sum += learnt[k:].sum() * x
        self.none_weight += learnt[k:].sum()
        lapse = 1.0 - post[target]
        self.lapse[int(success)] += lapse
        self.trials[int(success)] += 1.0
        self.wrong += lapse - post[k:].sum()
        self.baseline += post[k]
        self.none += post[k:].sum()
        self.n += 1
        if self.n >= 16 and (self.n & (self.n - 1) == 0 or self.n % 256 == 0):
            self.reselect = True  # a rank re-selection is due at the next refit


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


def causal_verdict(result: Posterior | None, trial: int, target: int, n_refs: int) -> TrialAttribution:
    """The causal verdict of ``CausalMixture.observe``'s result (None: too few states)."""
    if result is None:
        return verdict(trial, target, "causal", 0.5, enough_data=False, n_references=n_refs)
    return _verdict_of(result, 0, trial, target, "causal", n_refs)


def mixture_failures(
    states: np.ndarray, targets: np.ndarray, success: np.ndarray, numbers: np.ndarray, *, form: str, tau: float,
    min_states: int,
) -> list[TrialAttribution]:  # fmt: skip
    """The verdict on every failed trial of a session in ``form`` (checked arrays; trial numbers ``numbers``)."""
    if form == "hindsight":
        posterior = hindsight_posteriors(states, targets, success, tau=tau, min_states=min_states)
        return [
            _verdict_of(posterior, i, int(numbers[i]), int(targets[i]), form, len(states) - 1)
            for i in np.flatnonzero(~success).tolist()
        ]
    live = CausalMixture(tau=tau, min_states=min_states)
    out = []
    for i in range(len(states)):
        result = live.observe(states[i], int(targets[i]), bool(success[i]))
        if not success[i]:
            out.append(causal_verdict(result, int(numbers[i]), int(targets[i]), i))
    return out
