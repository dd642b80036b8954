"""The fits of the model (``model``): hindsight (the whole session, EM) and causal (online, the trials before t).

Both fit the same model. The M-step's weight of a state in a class is its posterior times its Student t
precision (dof + d) / (dof + m), m its Mahalanobis distance (``model.component_logpdf``): a far state counts less
in the means and the covariance, which keeps lapses from widening the covariance that should expose them.

Hindsight (``hindsight_posteriors``): EM on the whole session, at most ``EM_ITERATIONS`` passes (until no
posterior moves by ``EM_TOLERANCE``). E-step: each trial's class posterior; M-step: the time-weighted class means
(two-sided exponential weights, the trial itself left out exactly: a state never enters its own class means nor its
own disengaged mean), the covariance of the leave-one-out residuals (rank chosen by held-out likelihood, the basis
then updated from the previous pass's), the disengaged mean and width lam, the label-noise rates. The covariance
and the rates include the trial itself: one state of n, the bound of the approximation is its weight (1/n) in those
pooled estimates. EM starts from the causal pass: its posteriors of the failures, the labels of the successes
(from the labels alone EM stays where lapses widened the covariance and hide them; from the online posteriors of
the successes too, it keeps the online pass's early mistakes). Cost O(n K d) per pass: flat per failure.

Causal (``CausalMixture``): the model fitted online (Titterington 1984; Cappe & Moulines 2009, online EM): each
arriving state gets its posterior under the model of the trials before it (its verdict, if it failed), and that
posterior is its weight in the sufficient statistics: one-sided exponentially weighted class sums, the residuals'
two-fold scatter, the disengaged sums, the rate counts. Online, a responsibility is never revised, so a failure
mode EM corrects by itself would stay: after a reorganization every state looks like no target and nothing would
teach the targets' new means. So a success enters its own target's sums with weight 1 (the reward says it reached
its target) and never the disengaged sums. Against a batch EM of the trials before t, the difference is that past
posteriors are not revised (tests: within ``CAUSAL_BOUND``). A session is taken in blocks as long as the
covariance's refit interval (``REFIT_SHARE`` of its memory): within a block the covariance, the rates and the
disengaged mean are the block's start's, each state's class means those of every trial before it but the
block's own judged failures (a lag shorter than the block). The covariance is updated from the previous basis
(block power iterations, O(d^2 q)), its rank re-chosen at trials 16, 32, 64, ...: O(K d + d^2) per trial.

Each fit's per-trial likelihoods then go through the lapses' two-state chain (``runs``): p_user is its
forward-backward posterior in hindsight, its forward filter's in the causal form (``RunsFilter``, fed every trial
in order, live and in batch alike). The class-dependent variances (``variance``) are refitted with the rank in
hindsight, at each covariance refit in the causal form (from decayed sums, as the scatter); the planar projection
of the class means (``model.planar_means``) takes the session's plane in hindsight, the plane of the trials before
the block in the causal form.

The per-trial posterior: the log-likelihoods divided by a temperature T (the fit itself uses T = 1),
the T among ``TEMPERATURES`` whose predictive log-score of the successes' assigned targets is best
(``label_scores``): over the whole session in hindsight, over the trials before t in the causal form (prequential).
A success's label is its class but for eps(success) <= 0.2, so a model whose likelihood ratios are overconfident
(few early states, cortex-like units it does not follow exactly) predicts them badly at T = 1; no lapse's ground
truth enters. On sessions drawn from the model
itself T stays near 1 (tests).
"""

from __future__ import annotations

import math

import numpy as np

from app.analysis.attribution.model import (
    DOF,
    TUNING_RANK,
    Covariance,
    Scatter,
    component_logpdf,
    planar_means,
    plane_projection,
    select_rank,
)
from app.analysis.attribution.scores import (
    TEMPERATURES,
    Posterior,
    Rates,
    _label_scores,
    _normalize,
    label_scores,
    plane_label_scores,
)
from app.analysis.attribution.variance import CountVariance, fit_count_variance, variance_statistics

__all__ = [
    "CAUSAL_BOUND",
    "EM_ITERATIONS",
    "CausalMixture",
    "Posterior",
    "causal_posteriors",
    "hindsight_posteriors",
]

EM_ITERATIONS = 8
"""At most this many EM passes (hindsight)."""
EM_TOLERANCE = 1e-3
"""EM stops once no class posterior moved more than this in a pass (after the rank's re-selection)."""
RANK_ITERATIONS = (0, 1)
"""The EM passes at which the covariance's rank is (re-)chosen; between them its basis is updated."""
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
"""Causal form: the covariance is updated from the scatter (block power iterations from the last basis) once the
trials since the last update reach this share of the scatter's memory, min(n, 300): every trial early, every 15 in
a long session (the blocks of ``causal_posteriors``); its rank is re-chosen at trials 16, 32, 64, ... and every
256."""
MIN_BLOCK_TRIALS = 1
"""Causal form: the fewest trials between two refits of the covariance (the block of ``causal_posteriors``)."""
LEADING_BLOCK_MAX_TRIALS = 256
"""Causal form: the trials before the first one with enough data are one block, of at most this many (a session
that never has enough data, e.g. a single target, then costs a bounded amount per trial, live and in batch)."""
CAUSAL_BOUND = 0.1
"""Tested bound on |p_user(online) - p_user(batch EM of the trials before t)| (most failures; the verdicts agree)."""


def _two_sided(
    values: np.ndarray, decay: float, *, states: np.ndarray | None = None, work: dict | None = None, block: int = 32
) -> np.ndarray:
    """sum_{s != t} decay^|t - s| v_s along axis 0: the time-weighted sums that leave each trial out. In blocks of
    ``block`` trials, one batched matrix product per block: the kernel decay^|i - s| (zero diagonal) beside two
    columns decay^(i + 1) and decay^(block - i) that apply the forward and backward sums of the blocks before and
    after, carried block to block and stacked under the block's values (exact; no power of decay overflows).
    With ``states`` (n, d), v_s is the outer product of values_s and states_s (the (n, K, d) class sums), formed in
    place; ``work``, a dict kept between the calls of one fit, holds the buffers and the result is one of them
    (valid until the next call): the sums then write to no fresh memory pages, whose first touch costs about as much
    as the arithmetic."""
    n, nb = len(values), -(-len(values) // block)
    whole, tail = (nb - 1) * block, values.shape[1:] + (() if states is None else states.shape[1:])
    dtype = values.dtype if states is None else np.result_type(values, states)
    if work is None or work.get("shape") != (n, tail, dtype):
        work = {} if work is None else work  # a block's values, then its two carries; the products
        work.update(shape=(n, tail, dtype), stacked=np.zeros((nb, block + 2, *tail), dtype))
        work["out"] = np.empty((nb, block, math.prod(tail)), dtype)
    stacked = work["stacked"]
    for rows, into in ((slice(0, whole), stacked[:-1, :block]), (slice(whole, n), stacked[-1, : n - whole])):
        v = values[rows].reshape(*into.shape[: into.ndim - len(tail)], *values.shape[1:])
        x = 1 if states is None else states[rows].reshape(*v.shape[:-1], 1, states.shape[1])  # (times 1: exact)
        np.multiply(v if states is None else v[..., None], x, out=into)
    flat = stacked.reshape(nb, block + 2, -1)
    distance = np.abs(np.arange(block)[:, None] - np.arange(block))
    powers = decay ** np.arange(block + 1, dtype=flat.dtype)  # in the values' precision (float32 stays float32)
    kernel = np.concatenate([np.where(distance > 0, powers[distance], 0), powers[1:, None], powers[:0:-1, None]], 1)
    ends = np.matmul(np.stack([powers[::-1][1:], powers[:-1]]), flat[:, :block])  # (nb, 2, m): end, start sums
    before, after = flat[:, block], flat[:, block + 1]
    carry = powers[block]
    for k in range(1, nb):
        before[k] = carry * before[k - 1] + ends[k - 1, 0]
        after[nb - 1 - k] = carry * after[nb - k] + ends[nb - k, 1]
    return np.matmul(kernel, flat, out=work["out"]).reshape(nb * block, -1)[:n].reshape(n, *tail)


CENTRE_PRIOR_STATES = 6.0
"""With more than 3 targets, the disengaged mean's prior is the centre of the targets' means (``model.planar_means``)
worth this many states: cosine tuning averages to the untuned baseline over targets spread around the circle.
Chosen on seeds 0-9 (``cortex-center-out`` causal balanced accuracy 0.910 at the session's mean with 0.5 states;
0.935, 0.943, 0.944 at 3, 6, 15 states)."""


def _disengaged_prior(means: np.ndarray, grand: np.ndarray, plane: bool) -> tuple[np.ndarray, float]:
    """(prior mean, its weight in states) of the disengaged mean of each row of class means (..., K, d): the
    targets' centre (``CENTRE_PRIOR_STATES``) while the class means are on the plane (``plane``: more than
    ``TUNING_RANK`` + 1 targets and the successes' labels keep it, ``plane_label_scores``), else the states' mean
    ``grand`` (``MEAN_PRIOR_STATES``)."""
    if plane and means.shape[-2] > TUNING_RANK + 1:
        return means.mean(axis=-2, dtype=np.float64), CENTRE_PRIOR_STATES
    return grand, MEAN_PRIOR_STATES


def class_time_constant(tau: float, n_targets: int) -> float:
    """The class means' time constant, trials: ``tau`` per two targets (tau * K / 2), so that a class mean holds
    as many of its own states with 8 targets as with 2 (a class sees one trial in K)."""
    return tau * max(n_targets, 2) / 2.0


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


PLANE_PRIOR_NATS = math.log(100.0)
"""The plane's prior log-odds against free class means: the free means replace it once the successes' labels favour
them by a Bayes factor of 100 (Jeffreys' "decisive"; ``plane_label_scores``)."""


PLANE_SCORE_EVERY = 4
"""The causal form scores the plane on the judged successes of every 4th block it learns: a quarter of the cost of
the free means' log-likelihoods (numpy's per-call overhead bounds it, not the rows), the Bayes factor of those
successes."""


def _lambda(weighted_maha: float, weight: float, d: int) -> float:
    value, prior = LAMBDA_PRIOR
    return max(1.0, (weighted_maha + prior * value * d) / (d * (weight + prior)))


def hindsight_posteriors(
    states: np.ndarray,
    targets: np.ndarray,
    success: np.ndarray,
    *,
    tau: float,
    min_states: int,
    start: Posterior | None = None,
) -> Posterior:
    """EM of the whole session (module docstring); the posteriors of every trial, each left out of its means.
    ``start``: the causal pass's posteriors of the same session (computed here when not given)."""
    x = states
    n, d = x.shape
    k = int(targets.max()) + 1
    decay = math.exp(-1.0 / class_time_constant(tau, k))
    if start is None:
        start = causal_posteriors(x, targets, success, tau=tau, min_states=min_states, n_targets=k)
    post = np.zeros((n, k + 2))
    post[np.arange(n), targets] = 1.0
    started = ~success & start.enough
    post[started] = start.post[started]
    folds = np.arange(n) % 2
    grand = x.mean(axis=0)
    x32 = x.astype(np.float32)  # the (n, K, d) arrays in single precision: half the memory traffic
    rates = _rates(post, targets, success)
    rank, covariance, work = 0, None, {}
    plane: bool | None = None  # the class means on the plane: decided at the second pass (``plane_label_scores``)
    count_variance, log_likelihood = CountVariance.uniform(d), np.zeros((n, k + 2))  # set by the first pass
    robust = np.ones_like(post)  # the t precisions of each state in each class
    for iteration in range(EM_ITERATIONS):
        learnt = post * robust
        weights = learnt[:, :k]
        counts = _two_sided(weights, decay) + MEAN_PRIOR_STATES
        squares = _two_sided(weights**2, decay**2) + MEAN_PRIOR_STATES**2
        inflation = 1.0 + squares / counts**2  # 1 + 1 / n_eff
        # weights under 1e-8 are zeroed (below single precision beside a mean's pseudo-states): tiny products in
        # float32 become denormal numbers, whose arithmetic is several times slower
        single = np.where(weights > 1e-8, weights, 0.0).astype(np.float32)
        residuals = _two_sided(single, decay, states=x32, work=work)  # (n, K, d): the class sums
        residuals += (MEAN_PRIOR_STATES * grand).astype(np.float32)
        residuals /= counts.astype(np.float32)[:, :, None]  # the class means
        scale = None if covariance is None else covariance.scale
        free = None  # the free class means of the pass that decides the plane (the second), its successes' rows
        if k > TUNING_RANK + 1 and plane is not False:  # the session's plane, while the successes' labels keep it
            if plane is None and covariance is not None:
                rows = np.flatnonzero(success)
                free = residuals[rows]  # a copy (fancy indexing), before the projection in place
            residuals = planar_means(residuals, scale, residuals.mean(axis=0), out=residuals)
        prior, weight = _disengaged_prior(residuals, grand, plane is not False)
        if iteration in RANK_ITERATIONS:  # the variances' shape (``variance``), refitted with the rank
            count_variance = fit_count_variance(x32, residuals, inflation, weights)
        if work.get("variance") is None or work["variance"].shape != residuals.shape:
            work["variance"] = np.empty_like(residuals)  # kept across the passes, as the sums' buffers
        variance = count_variance.of(residuals, out=work["variance"])
        np.subtract(x32[:, None, :], residuals, out=residuals)
        residuals, log_scale = count_variance.standardize(residuals, variance, out=residuals)
        used = weights > 1e-2
        scaled = residuals[used] / np.sqrt(inflation[used])[:, None]
        scatter = Scatter.of(scaled, weights[used], np.broadcast_to(folds[:, None], used.shape)[used])
        if iteration in RANK_ITERATIONS:
            rank = select_rank(scatter)
        warm = None if covariance is None or iteration in RANK_ITERATIONS else covariance.basis
        covariance = scatter.fit(rank, start=warm)
        log_likelihood = np.empty((n, k + 2))
        log_likelihood[:, :k], robust[:, :k] = component_logpdf(covariance, residuals, inflation, DOF)
        log_likelihood[:, :k] -= log_scale
        log_likelihood[:, k:], robust[:, k:] = _disengaged_columns(
            x, learnt[:, k:], (prior, weight), covariance, count_variance
        )
        log_prior = _log_prior(targets, success, k, rates)
        if free is not None:  # the plane decided once, at the end of the second pass (its E-step's likelihoods)
            plane = _keeps_plane(x32[rows], free, inflation[rows], log_likelihood[rows], targets[rows], covariance,
                                 count_variance, rates)  # fmt: skip
            if not plane:
                continue  # the next pass takes the free means (its E-step, not this one's, gives the posteriors)
        previous, post = post, _normalize(log_likelihood + log_prior)
        rates = _rates(post, targets, success)
        if iteration >= max(RANK_ITERATIONS) and np.abs(post - previous).max() < EM_TOLERANCE:
            break
    return _hindsight_posterior(post, log_likelihood, log_prior, targets, success, rates, min_states)


def _disengaged_columns(
    x: np.ndarray, learnt: np.ndarray, prior: tuple[np.ndarray, float], covariance: Covariance,
    count_variance: CountVariance,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(log-likelihood, t precision) (n, 2) of each state in the two disengaged classes (at baseline, elsewhere:
    lam times as wide), about the disengaged mean of every other state (``learnt`` (n, 2): the states' weights in
    them; ``prior``: the mean's prior and its weight in states), with its own predictive inflation."""
    mean, weight = prior
    r0, wide = learnt.sum(axis=1), learnt[:, 1]
    none_mean = ((r0 @ x) - r0[:, None] * x + weight * mean) / (r0.sum() - r0 + weight)[:, None]
    away, away_scale = count_variance.standardize(x - none_mean, count_variance.of(none_mean))
    lam = _lambda(float(wide @ covariance.mahalanobis(away)), float(wide.sum()), x.shape[1])
    none_inflation = 1.0 + 1.0 / (r0.sum() - r0 + weight)  # its mean's uncertainty, as a target's
    log_likelihood, robust = component_logpdf(
        covariance, away[:, None, :], none_inflation[:, None] * np.array([[1.0, lam]]), DOF
    )
    return log_likelihood - away_scale[:, None], robust


def _keeps_plane(
    states: np.ndarray, free: np.ndarray, inflation: np.ndarray, log_likelihood: np.ndarray, targets: np.ndarray,
    covariance: Covariance, count_variance: CountVariance, rates: Rates,
) -> bool:  # fmt: skip
    """Whether the successes ``states`` keep the plane (``plane_label_scores`` with the planar means' target columns
    of ``log_likelihood`` (m, K + 2) known, the free means ``free`` (m, K, d) scored): unless the free means' label
    score beats the plane's by more than ``PLANE_PRIOR_NATS``."""
    k = free.shape[1]
    eps, omega, rho = rates
    scores = plane_label_scores(
        states, (free, None), inflation, log_likelihood[:, k:], targets, covariance, count_variance,
        (eps[1], omega, rho), known=(1, log_likelihood[:, :k]),
    )  # fmt: skip
    return bool(scores[1] + PLANE_PRIOR_NATS >= scores[0])


LABEL_SCORE_CHUNK_ROWS = 4096
"""The hindsight's label scores are summed over at most this many rows at a time (bounded temporaries)."""


def _hindsight_posterior(
    post: np.ndarray, log_likelihood: np.ndarray, log_prior: np.ndarray, targets: np.ndarray, success: np.ndarray,
    rates: Rates, min_states: int,
) -> Posterior:  # fmt: skip
    """The EM's last posteriors, reported at the temperature whose label score of the judgeable successes over the
    whole session is best (``label_scores``)."""
    k = post.shape[1] - 2
    labels = np.bincount(targets, minlength=k)
    enough = (labels[targets] - 1 >= min_states) & ((labels >= min_states).sum() - (labels[targets] >= min_states) >= 1)
    scored = np.flatnonzero(enough & success)  # the labels the reward vouches for
    scores = sum(  # in chunks of rows: the (rows, temperatures, K + 2) temporaries stay a few MB in a long session
        label_scores(log_likelihood[rows], targets[rows], success[rows], rates).sum(axis=0)
        for rows in np.array_split(scored, max(1, -(-len(scored) // LABEL_SCORE_CHUNK_ROWS)))
    )
    return Posterior(post, log_likelihood, log_prior, targets, enough, temperature=TEMPERATURES[scores.argmax()])


def causal_posteriors(
    states: np.ndarray, targets: np.ndarray, success: np.ndarray, *, tau: float, min_states: int, n_targets: int
) -> Posterior:
    """The online fit's posterior of every trial from the trials before it (``CausalMixture``), taken in blocks as
    long as the covariance's refit interval: within a block the covariance, the rates and the disengaged mean are
    those of the trials before the block, the class means those of the trials before each state (exact). The trials
    before the first one with enough data are one block (none of them is judged: the same as blocks of one), of at
    most ``LEADING_BLOCK_MAX_TRIALS``."""
    live = CausalMixture(tau=tau, min_states=min_states, n_targets=n_targets)
    parts, at = [], 0
    judged = _enough(targets, min_states, n_targets)
    # the trials before the first one with enough data are one block: nothing in it is judged (exact)
    leading = min(int(np.argmax(judged)) if judged.any() else len(states), LEADING_BLOCK_MAX_TRIALS)
    while at < len(states):
        stop = min(len(states), max(at + live.block_size(), leading if at == 0 else 0))
        block = slice(at, stop)
        parts.append(live.observe_block(states[block], targets[block], success[block], enough=judged[block]))
        at = stop
    post, log_likelihood, log_prior, enough, rate_rows = (np.concatenate(p) for p in zip(*parts, strict=True))
    temperature = live.temperatures(log_likelihood, targets, success, enough, rate_rows)  # all blocks at once
    return Posterior(post, log_likelihood, log_prior, targets, enough, temperature=temperature)


def _enough(
    targets: np.ndarray, min_states: int, n_targets: int, *, learnt: np.ndarray | None = None, before: int = 0
) -> np.ndarray:
    """Per trial: whether the trials before it hold ``min_states`` states of its target and of another (what the
    causal form needs to judge it), after ``before`` earlier trials whose label counts are ``learnt`` (a block of
    ``CausalMixture``; ``_judgeable_next`` is the same rule one state at a time)."""
    k = max(n_targets, int(targets.max()) + 1, 0 if learnt is None else len(learnt))
    onehot = np.zeros((len(targets), k), dtype=np.int64)
    onehot[np.arange(len(targets)), targets] = 1
    labels = np.cumsum(onehot, axis=0) - onehot
    if learnt is not None:
        labels += np.pad(learnt, (0, k - len(learnt)))
    own = labels[np.arange(len(targets)), targets] >= min_states
    return (before + np.arange(len(targets)) > 0) & own & ((labels >= min_states).sum(axis=1) >= 2)


class CausalMixture:
    """The model fitted online (module docstring): ``observe`` gives the posterior of a state from the trials
    before it, in the blocks of ``causal_posteriors`` (so a live session's verdicts are the batch causal form's);
    ``observe_block`` judges a whole block at once and learns it (the covariance, rates and disengaged mean of the
    trials before the block)."""

    def __init__(self, *, tau: float, min_states: int, n_targets: int = 0) -> None:
        self.decay = math.exp(-1.0 / class_time_constant(tau, n_targets))
        self.cov_decay = math.exp(-1.0 / COVARIANCE_TIME_CONSTANT_TRIALS)
        self.min_states = min_states
        self.n_targets = n_targets
        self.n = 0
        self.d: int | None = None
        self._lowers: dict[int, tuple[np.ndarray, ...]] = {}
        self._pending: list[tuple[np.ndarray, int, bool, bool]] = []  # ``observe``'s block so far, not learnt yet:
        # (state, target, success, judgeable)
        self._seen: list[int] = []  # per target: the states before the next one, learnt and pending
        self._resolved = 0  # the pending states whose posteriors ``observe`` has handed out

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
        self.variance_statistics, self.count_variance = np.zeros((5, d)), CountVariance.uniform(d)
        self.label_scores = np.zeros(len(TEMPERATURES))
        self.plane_scores = np.zeros(2)  # the judged successes' label scores so far: free, planar class means
        self.blocks = 0  # blocks learnt
        self.rank, self.refitted, self.reselect, self.refits = 0, 0, False, 0
        self._plane: tuple[tuple[int, int], tuple[np.ndarray, np.ndarray]] | None = None  # the block's plane
        self.covariance: Covariance | None = None
        self._grow(self.n_targets)

    def _grow(self, k: int) -> None:
        extra = k - len(self.counts)
        if extra > 0:
            self.sums = np.vstack([self.sums, np.zeros((extra, self.d))])
            self.counts = np.append(self.counts, np.zeros(extra))
            self.squares = np.append(self.squares, np.zeros(extra))
            self.labels = np.append(self.labels, np.zeros(extra, dtype=np.int64))

    def block_size(self) -> int:
        """Trials until the covariance's next refit: ``REFIT_SHARE`` of the scatter's memory, min(n, 300)."""
        return max(MIN_BLOCK_TRIALS, int(REFIT_SHARE * min(self.n, COVARIANCE_TIME_CONSTANT_TRIALS)))

    def observe(self, x: np.ndarray, target: int, success: bool, *, judge: bool = True) -> Posterior | None:
        """The posterior of each state this call resolves (None: none), in order, each from the trials before it, as
        ``causal_posteriors`` gives them (a row's ``enough`` False: the model cannot judge it yet): the state joins
        the pending block; a failure (or a state that fills the block) has the pending states judged with the block
        so far, learnt once the block is as long as ``block_size`` (a row of ``observe_block`` depends only on the
        rows before it, so each state's posterior is the one the whole block gives it). A success that leaves the
        block short waits (nothing is computed: no verdict needs it before the next failure), and is resolved with
        the next call that judges; so does a failure when not ``judge`` (its verdict is not needed yet: the block is
        then judged once, when it is learnt, or by ``waiting``). The leading block (nothing learnt yet) grows until
        the first state with enough data, which starts the next block, or to ``LEADING_BLOCK_MAX_TRIALS``."""
        leading, enough = None, self._judgeable_next(int(target))
        if (
            self.n == 0
            and len(self._pending) >= self.block_size()
            and (len(self._pending) >= LEADING_BLOCK_MAX_TRIALS or enough)
        ):
            leading = self._resolve(learn=True)  # the trials before the first judgeable one (at most the cap)
        self._pending.append((np.asarray(x, dtype=np.float64), int(target), bool(success), enough))
        full = len(self._pending) >= self.block_size()
        if full and self.n == 0:  # the leading block ends only once a state in it can be judged
            full = any(judgeable for *_, judgeable in self._pending)
        if (success or not judge) and not full:
            return leading
        resolved = self._resolve(learn=full)
        return resolved if leading is None else Posterior.concatenate([leading, resolved])

    def waiting(self) -> Posterior | None:
        """The posteriors of the states still waiting (``observe``'s successes, and its failures not to be judged
        yet), judged with the pending block, which stays unlearnt: with every ``observe`` call's, one row per state
        observed (None: none waits)."""
        return self._resolve(learn=False) if self._resolved < len(self._pending) else None

    def _resolve(self, *, learn: bool) -> Posterior:
        """The posteriors of the pending states not handed out yet, judged with the whole pending block
        (``_judge_pending``; learnt when ``learn``): one ``Posterior`` of those rows."""
        first, targets = self._resolved, np.array([t for _, t, _, _ in self._pending])
        post, log_likelihood, log_prior, enough, temperature = self._judge_pending(learn=learn)
        self._resolved = 0 if learn else len(targets)
        rows = slice(first, None)
        return Posterior(post[rows], log_likelihood[rows], log_prior[rows], targets[rows], enough[rows],
                         temperature=temperature[rows])  # fmt: skip

    def _judge_pending(self, *, learn: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(posterior, log-likelihood, log prior, enough, temperature) of each pending state (``observe_block`` and
        ``temperatures``); learnt and emptied when ``learn``, otherwise nothing of the model changes."""
        states, targets, outcomes, judgeable = (np.array(column) for column in zip(*self._pending, strict=True))
        post, log_likelihood, log_prior, enough, rate_rows = self.observe_block(
            states, targets, outcomes, learn=learn, enough=judgeable
        )
        temperature = self.temperatures(log_likelihood, targets, outcomes, enough, rate_rows, learn=learn)
        if learn:
            self._pending = []
        return post, log_likelihood, log_prior, enough, temperature

    def _judgeable_next(self, target: int) -> bool:
        """``_enough`` of a state about to join the pending block, from the label counts of every state before it
        (learnt and pending; kept up to date state by state: no array work per trial)."""
        if not self._pending:  # the counts restart from the learnt labels
            self._seen = [] if self.d is None else [int(c) for c in self.labels]
        seen, m = self._seen, self.min_states
        seen.extend([0] * (max(target + 1, self.n_targets) - len(seen)))
        judgeable = self.n + len(self._pending) > 0 and seen[target] >= m and sum(c >= m for c in seen) >= 2
        seen[target] += 1
        return judgeable

    def observe_block(
        self, x: np.ndarray, targets: np.ndarray, success: np.ndarray, *, learn: bool = True,
        enough: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """(posterior, log-likelihood, log prior, enough, rates) of each state of a block from the trials before it
        (a row without enough data: its label), then the block is learnt (unless ``learn`` is False: the statistics
        stay those before the block; only the covariance's refit due at the block's start is kept, the one the block
        makes when learnt); rates (b, 3): the eps of its outcome, omega and rho it was judged with (what
        ``temperatures`` needs). Within the block, the class means of a state hold the block's earlier successes,
        not its earlier judged failures (weighted by their posteriors once the block is learnt). ``enough``: the
        block's ``_enough`` when the caller has it (``causal_posteriors``: that of the whole session)."""
        if self.d is None:
            self._start(x.shape[1])
        self._grow(int(targets.max()) + 1)
        b, k = len(x), len(self.counts)
        rows = np.arange(b)
        onehot = np.zeros((b, k + 2))
        onehot[rows, targets] = 1.0
        before = self.n + rows
        if enough is None:  # the trials before each: those learnt, then the block's own
            enough = _enough(targets, self.min_states, self.n_targets, learnt=self.labels, before=self.n)
        grand = (self.grand_sum + np.cumsum(x, axis=0) - x) / np.maximum(before, 1)[:, None]
        judged = ~success & enough
        learnt = np.where(judged[:, None], 0.0, onehot)  # the block's judged failures: not yet in its means
        post, log_likelihood, log_prior = onehot.copy(), np.zeros((b, k + 2)), np.zeros((b, k + 2))
        if enough.any() and (self.covariance is None or self.n - self.refitted >= self.block_size()):
            self._refit()
        free, inflation = self._residuals(x, learnt[:, :k], grand)
        planar, plane = free, False
        if k > TUNING_RANK + 1:  # the plane of the trials before the block, while the successes' labels keep it
            scale = None if self.covariance is None else self.covariance.scale
            if self._plane is None or self._plane[0] != (self.n, self.refits):  # once per block and refit
                self._plane = ((self.n, self.refits), plane_projection(free[0], scale, free.dtype))
            planar = planar_means(free, scale, free[0], projection=self._plane[1])
            plane = bool(self.plane_scores[1] + PLANE_PRIOR_NATS >= self.plane_scores[0])
        means = planar if plane else free
        raw = x[:, None, :] - means
        residuals, log_scale = self.count_variance.standardize(raw, self.count_variance.of(means))
        if enough.any():
            prior, weight = _disengaged_prior(means, grand, plane)
            none_mean = (self.none_sum + weight * prior) / (self.none_weight + weight)
            lam = _lambda(self.none_maha, self.wide_weight, self.d)
            # the disengaged mean's own uncertainty, as a target mean's (1 + 1 / n): its weight so far
            none_inflation = np.full((b, 1), 1.0 + 1.0 / (self.none_weight + weight))
            away, away_scale = self.count_variance.standardize(x - none_mean, self.count_variance.of(none_mean))
            log_likelihood, robust = component_logpdf(
                self.covariance,
                np.concatenate([residuals, away[:, None, :], away[:, None, :]], axis=1),
                np.concatenate([inflation, none_inflation * np.array([[1.0, lam]])], axis=1),
                DOF,
            )
            log_likelihood -= np.concatenate([log_scale, away_scale[:, None], away_scale[:, None]], axis=1)
            rates = self._rates()
            log_prior = _log_prior(targets, success, k, rates)
            post = np.where(enough[:, None], _normalize(log_likelihood + log_prior), onehot)
            learnt = np.where(judged[:, None], post * robust, onehot)  # (a success is its target's: docstring)
        rate_rows = np.zeros((b, 3))
        if enough.any():
            rate_rows[:] = [rates[0][1], rates[1], rates[2]]  # eps(success): only successes' labels are scored
        if not learn:
            return post, log_likelihood, log_prior, enough, rate_rows
        # the judged successes of every PLANE_SCORE_EVERY-th block learnt: free and planar means, by their labels
        self.blocks += 1
        scored = np.flatnonzero(success & enough) if self.blocks % PLANE_SCORE_EVERY == 0 else np.zeros(0, int)
        if k > TUNING_RANK + 1 and scored.size:
            self.plane_scores += plane_label_scores(
                x[scored], (free[scored], planar[scored]), inflation[scored], log_likelihood[scored, k:],
                targets[scored], self.covariance, self.count_variance, tuple(rate_rows[scored].T),
                known=(int(plane), log_likelihood[scored, :k]),
            )  # fmt: skip
        if judged.any():  # the t weight (dof + d) / (dof + m) of the baseline column gives back m (inflation 1)
            baseline_maha = (DOF + self.d) / robust[judged, k] - DOF
            self.none_maha += float(learnt[judged, k + 1] @ baseline_maha)
            self.wide_weight += float(learnt[judged, k + 1].sum())
        self._add_residuals(residuals, inflation, learnt[:, :k], before, raw=raw, means=means)
        self._learn(x, targets, success, post, learnt)
        return post, log_likelihood, log_prior, enough, rate_rows

    def temperatures(
        self, log_likelihood: np.ndarray, targets: np.ndarray, success: np.ndarray, enough: np.ndarray,
        rate_rows: np.ndarray, *, learn: bool = True,
    ) -> np.ndarray:  # fmt: skip
        """The temperature of each of the states just observed (in order, after every earlier call's): the best by
        the label scores of the successes before it (prequential, ``label_scores`` with the rates each was judged
        with); the scores are then added to the running totals (unless ``learn`` is False: the totals stay). The
        totals are one sequential sum over the session's states (a cumulative sum continued from the last call's):
        blocks of any length give the same totals bit for bit, so ``causal_posteriors`` scores a session at once."""
        scores = np.zeros((len(targets), len(TEMPERATURES)))
        scored = enough & success  # the labels the reward vouches for
        if scored.any():
            eps, omega, rho = rate_rows[scored].T
            scores[scored] = _label_scores(log_likelihood[scored], targets[scored], eps, omega, rho)
        running = np.cumsum(np.vstack([self.label_scores, scores]), axis=0)  # the totals before each state, then all
        if learn:
            self.label_scores = running[-1]
        return TEMPERATURES[running[:-1].argmax(axis=1)]

    def _kernels(self, b: int) -> tuple[np.ndarray, ...]:
        """The time weights of a block of ``b`` states, computed once per length: (lower, its square, decay^i,
        decay^(2 i), decay^(b - 1 - i), cov_decay^(b - 1 - i)); lower (b, b) is decay^(i - 1 - s) for s < i, else 0
        (the weights of a block's earlier states in a state's sums)."""
        if b not in self._lowers:
            lower = np.tril(self.decay ** np.abs(np.arange(b)[:, None] - 1 - np.arange(b)), -1)
            power, after = self.decay ** np.arange(b), self.decay ** (b - 1 - np.arange(b))
            self._lowers[b] = (lower, lower**2, power, power**2, after, self.cov_decay ** (b - 1 - np.arange(b)))
        return self._lowers[b]

    def _residuals(self, x: np.ndarray, weights: np.ndarray, grand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mu_j, 1 + 1 / n_j) of each state i of a block and class j (the residuals are x_i - mu_j): the means of
        the trials before i, with more than ``TUNING_RANK`` + 1 classes projected in place on the plane of the
        block's first state's means (``planar_means``, in the covariance's units). Each row is formed by products
        whose other rows it does not depend on (the live form's pending block grows: its rows stay bit for bit)."""
        b, k = weights.shape
        lower, lower_squared, power, power_squared = self._kernels(b)[:4]
        counts = power[:, None] * self.counts + lower @ weights + MEAN_PRIOR_STATES
        means = (lower @ (weights[:, :, None] * x[:, None, :]).reshape(b, -1)).reshape(b, k, -1)
        means += power[:, None, None] * self.sums
        means += MEAN_PRIOR_STATES * grand[:, None, :]
        means /= counts[:, :, None]
        squares = power_squared[:, None] * self.squares + lower_squared @ weights**2 + MEAN_PRIOR_STATES**2
        return means, 1.0 + squares / counts**2

    def _rates(self) -> Rates:
        return _bounded_rates(self.lapse, self.trials, self.wrong, self.baseline, self.none)

    def _add_residuals(
        self, residuals: np.ndarray, inflation: np.ndarray, weights: np.ndarray, before: np.ndarray, *,
        raw: np.ndarray, means: np.ndarray,
    ) -> None:  # fmt: skip
        """The block's residuals, each divided by sqrt(inflation), into the scatter (a state's weight decays with the
        states after it; weights of 1e-2 and less are left out, and only the others' rows are formed): one product
        per fold (a state's fold is the parity of its trial index), the (state, class) pairs read from the arrays'
        rows."""
        seen = before > 0
        factor = self.cov_decay ** int(seen.sum())
        weights = weights * self._kernels(len(before))[5][:, None]
        state, component = np.nonzero((weights > 1e-2) & seen[:, None])
        pairs, d = state * weights.shape[1] + component, means.shape[-1]
        kept, spread = weights[state, component], inflation.reshape(-1)[pairs]
        squares = np.take(raw.reshape(-1, d), pairs, axis=0)
        np.multiply(squares, squares, out=squares)
        squares /= spread[:, None]
        self.variance_statistics *= factor
        self.variance_statistics += variance_statistics(np.take(means.reshape(-1, d), pairs, axis=0), squares, kept)
        rows = np.take(residuals.reshape(-1, d), pairs, axis=0)
        rows *= np.sqrt(kept / spread)[:, None]
        self.scatter.decay(factor)
        self.scatter.add_folds(rows, kept, before[state] % 2)

    def _refit(self) -> None:
        if self.reselect or self.covariance is None:
            self.rank, self.reselect = select_rank(self.scatter), False
        # the last basis starts the update when it has the rank (fit_covariance checks its shape)
        warm = None if self.covariance is None else self.covariance.basis
        if self.scatter.weight.sum() > 0.0:
            self.covariance = self.scatter.fit(self.rank, start=warm)
        else:  # no residual yet: unit variances
            self.covariance = Covariance(np.ones(self.d), np.zeros((self.d, 0)), np.zeros(0), 1.0, 0.0)
        self.count_variance = CountVariance.fit(self.variance_statistics)
        self.refitted, self.refits = self.n, self.refits + 1

    def _learn(
        self, x: np.ndarray, targets: np.ndarray, success: np.ndarray, post: np.ndarray, learnt: np.ndarray
    ) -> None:
        """Add the block to the statistics: the sums with the M-step's weights ``learnt``, the rates with ``post``."""
        b, k = len(x), len(self.counts)
        weights = learnt[:, :k] * self._kernels(b)[4][:, None]
        shrink = self.decay**b
        self.sums = shrink * self.sums + weights.T @ x
        self.counts = shrink * self.counts + weights.sum(axis=0)
        self.squares = shrink**2 * self.squares + (weights * weights).sum(axis=0)
        self.labels += np.bincount(targets, minlength=k)
        none = learnt[:, k:].sum(axis=1)
        self.grand_sum += x.sum(axis=0)  # the block's state sums: all, and by disengagement
        self.none_sum += none @ x
        # per outcome (failure, success), in one product: the lapse posteriors, the trials, the no-target posteriors
        # (both kinds), the baseline ones and the disengaged M-step weights
        columns = np.stack([1.0 - post[np.arange(b), targets], np.ones(b), post[:, k:].sum(axis=1), post[:, k], none])
        lapse, trials, none_post, baseline, none = columns @ np.stack([~success, success]).T.astype(np.float64)
        self.lapse, self.trials = self.lapse + lapse, self.trials + trials
        self.wrong += float(lapse.sum() - none_post.sum())
        self.baseline += float(baseline.sum())
        self.none += float(none_post.sum())
        self.none_weight += float(none.sum())
        first, self.n = self.n, self.n + b
        due = [m for m in range(first + 1, self.n + 1) if m >= 16 and (m & (m - 1) == 0 or m % 256 == 0)]
        if due:
            self.reselect = True  # a rank re-selection is due at the next refit
