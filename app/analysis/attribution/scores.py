"""What the fits report of each trial, and the scores they choose by.

``Posterior``: per trial, the class posterior and what a verdict reports (p_user at the reported temperature, the
likeliest hypothesis, the pointing ratio). ``label_scores``: the model's predictive probability of each trial's
assigned target, log P_T(y_t | x_t, s_t), the score that chooses the temperature (``TEMPERATURES``) and whether the
class means stay on the reach plane (``plane_label_scores``): both are chosen by how well the model predicts the
labels the reward vouches for (the successes'), never by a lapse's ground truth.
"""

from __future__ import annotations

import numpy as np

from app.analysis.attribution.model import DOF, Covariance, component_logpdf
from app.analysis.attribution.variance import CountVariance

__all__ = ["TEMPERATURES", "Posterior", "Rates", "label_scores", "plane_label_scores"]

TEMPERATURES = np.array([1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0])
"""The temperatures p_user may be reported at (log-likelihoods divided by T; the fit itself uses T = 1): the one
whose predictive log-score of the successes' assigned targets (``label_scores``) is best, over the whole session
(hindsight) or over the trials before t (causal, prequential)."""

Rates = tuple[np.ndarray, float, float]
"""(eps by outcome [failure, success], omega: the wrong-target share of lapses, rho: the baseline share of the
disengaged)."""


def _normalize(log_joint: np.ndarray) -> np.ndarray:
    post = np.exp(log_joint - log_joint.max(axis=1, keepdims=True))
    return post / post.sum(axis=1, keepdims=True)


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
        temperature: float | np.ndarray = 1.0,
    ) -> None:
        n, k2 = post.shape
        k = k2 - 2
        rows = np.arange(n)
        self.post = post
        self.log_likelihood, self.log_prior, self.targets = log_likelihood, log_prior, targets
        self.temperature = np.broadcast_to(np.asarray(temperature, dtype=np.float64), (n,))
        reported = _normalize(log_likelihood / self.temperature[:, None] + log_prior)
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

    @classmethod
    def concatenate(cls, parts: list[Posterior]) -> Posterior:
        """The rows of ``parts``, in order, as one ``Posterior`` (each row's figures are its own: the same rows)."""

        def stack(name: str) -> np.ndarray:
            return np.concatenate([getattr(part, name) for part in parts])

        return cls(stack("post"), stack("log_likelihood"), stack("log_prior"), stack("targets"), stack("enough"),
                   temperature=stack("temperature"))  # fmt: skip


def label_scores(log_likelihood: np.ndarray, targets: np.ndarray, success: np.ndarray, rates: Rates) -> np.ndarray:
    """(n, len(TEMPERATURES)): log P_T(y_t | x_t, s_t), the model's predictive probability of each trial's assigned
    target with the log-likelihoods divided by T: P(y = j | x, s) is prop. to sum_c P(c | y = j, s) p(x | c)^(1/T)
    (the label-noise prior of the model docstring; targets assigned uniformly). The temperature is chosen by this
    score of the labels themselves, never by a lapse's ground truth (``TEMPERATURES``)."""
    eps_by_outcome, omega, rho = rates
    return _label_scores(log_likelihood, targets, eps_by_outcome[success.astype(np.int64)], omega, rho)


def _label_scores(
    log_likelihood: np.ndarray, targets: np.ndarray, eps: np.ndarray, omega: np.ndarray | float,
    rho: np.ndarray | float, temperatures: np.ndarray = TEMPERATURES,
) -> np.ndarray:  # fmt: skip
    """``label_scores`` with each row's own rates (eps of its outcome, omega, rho: (n,) or scalars), at
    ``temperatures`` (one column each)."""
    k = log_likelihood.shape[1] - 2
    eps, omega, rho = (np.asarray(v, dtype=np.float64)[..., None, None] for v in (eps, omega, rho))
    scaled = log_likelihood[:, None, :] / temperatures[None, :, None]
    like = np.exp(scaled - scaled.max(axis=2, keepdims=True))  # (n, T, K + 2), a common factor per (n, T)
    own = like[:, :, :k]
    none = rho * like[:, :, k : k + 1] + (1.0 - rho) * like[:, :, k + 1 :]
    per_label = (1.0 - eps) * own + eps * omega / max(k - 1, 1) * (own.sum(axis=2, keepdims=True) - own)
    per_label += eps * (1.0 - omega) * none
    chosen = per_label[np.arange(len(targets)), :, targets]
    return np.log(chosen) - np.log(per_label.sum(axis=2))


def plane_label_scores(
    x: np.ndarray, means: tuple[np.ndarray | None, np.ndarray | None], inflation: np.ndarray, none: np.ndarray,
    targets: np.ndarray, covariance: Covariance, count_variance: CountVariance, rates: tuple,
    known: tuple[int, np.ndarray] | None = None,
) -> np.ndarray:  # fmt: skip
    """(2,): the successes' label score (``label_scores`` at T = 1: log P(y_t | x_t, s_t), the model's predictive
    probability of each success's assigned target) with the class means free and on the plane, ``means`` (the
    two (m, K, d) arrays: the trials before each state, or every other trial: never the state itself, so this is a
    held-out score) of the successes ``x`` (m, d), their inflation (m, K), the disengaged columns' log-likelihoods
    ``none`` (m, 2), the same covariance and count variance for both; ``rates``: (eps, omega, rho) per row. The
    plane is an assumption (more than 3 targets that are directions on a circle, cosine tuning); the fits keep it
    unless the free means' score is above it by more than ``fits.PLANE_PRIOR_NATS``: the data's say, from the labels the
    reward vouches for (a prequential Bayes factor in the causal form, over the successes before the block).
    ``known``: (which of the two, its (m, K) target columns' log-likelihoods) when the caller has them."""
    out = np.zeros(2)
    for i, chosen in enumerate(means):
        if known is not None and known[0] == i:
            own = known[1]
        else:
            assert chosen is not None, "the means of the variant not known"
            residuals, log_scale = count_variance.standardize(x[:, None, :] - chosen, count_variance.of(chosen))
            own = component_logpdf(covariance, residuals, inflation, DOF)[0] - log_scale
        joint = np.concatenate([own, none], axis=1)
        out[i] = float(_label_scores(joint, targets, *rates, temperatures=np.ones(1))[:, 0].sum())
    return out
