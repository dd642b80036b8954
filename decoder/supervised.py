"""The supervised reference: linear discriminant analysis refit online from the TRUE target. NOT a reinforcement
learner.

It bounds what a decoder can reach on a dataset: it is told the target of every trial (which a reinforcement
learner never is: it only gets the reward of its own action) and refits, after every trial, scikit-learn's
``LinearDiscriminantAnalysis(solver="lsqr", shrinkage=s)`` on all the (state, target) pairs seen so far
(docs/references.md, "scikit-learn LDA"). The refit is exact but incremental: per class it keeps the count,
the mean and the sum of squared deviations (Welford), from which scikit-learn's estimate follows in O(d^2)
per trial, whatever the number of trials:

    Sigma = sum_k pi_k [(1 - s) cov_k + s (tr(cov_k) / d) I],   cov_k the biased covariance of class k,
    pi_k  = n_k / n (the class frequencies),
    w_k   = Sigma^+ mu_k (least squares),   b_k = -mu_k . w_k / 2 + log pi_k,

and its "Q values" are the class posteriors p(k | x) = softmax_k(w_k . x + b_k) over the classes seen, 0 for a
class never seen (scikit-learn's ``predict_proba``; with one class seen, p = 1 for it). The action is the most
probable class. ``update`` and ``learn_step`` need ``target=``; they return NaN for the TD error (there is none).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import torch

from decoder.base import OnlineDecoder, check_int
from decoder.specs import SUPERVISED_SPEC

__all__ = ["SupervisedLDA"]


class SupervisedLDA(OnlineDecoder):
    """LDA refit online from the true target of every trial; not a reinforcement learner (module docstring).

    n_actions: number of classes = actions, >= 1 (class k is the target reached by action k).
    shrinkage: s in [0, 1] of scikit-learn's lsqr solver (default 0.1; 0 = the plain pooled covariance).
    seed:      kept for the interface (every decoder is seedable); the decoder draws nothing.
    """

    name: ClassVar[str] = SUPERVISED_SPEC.name
    label: ClassVar[str] = SUPERVISED_SPEC.label
    hyperparameters = SUPERVISED_SPEC.params
    reinforcement: ClassVar[bool] = False

    def __init__(self, *, n_actions: int, shrinkage: float = 0.1, seed: int | None = None) -> None:
        self.n_actions = check_int("n_actions", n_actions, low=1)
        self.shrinkage = SUPERVISED_SPEC.param("shrinkage").check(shrinkage)
        self.seed = SUPERVISED_SPEC.param("seed").check(seed)
        self.epsilon = 0.0
        self._dim = None
        self._rng = self._new_rng(self.seed)
        self._counts = np.zeros(self.n_actions, dtype=np.int64)
        self._means: np.ndarray | None = None  # (A, d)
        self._m2: np.ndarray | None = None  # (A, d, d) sums of outer products of deviations
        self._model: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (classes, W, b), refit lazily

    def __repr__(self) -> str:
        return f"SupervisedLDA(n_actions={self.n_actions}, shrinkage={self.shrinkage}, n_trials={self.n_states_seen})"

    @property
    def in_trial(self) -> bool:
        return False

    @property
    def n_states_seen(self) -> int:
        return int(self._counts.sum())

    def get_params(self) -> dict[str, Any]:
        return {"n_actions": self.n_actions, "shrinkage": self.shrinkage, "seed": self.seed}

    # ------------------------------------------------------------- the model
    def _fit(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(seen classes, W (k, d), b (k,)) of scikit-learn's lsqr LDA on the pairs seen (module docstring)."""
        if self._model is not None:
            return self._model
        classes = np.flatnonzero(self._counts)
        d = self._dim
        n = float(self._counts.sum())
        priors = self._counts[classes] / n
        cov = self._m2[classes] / self._counts[classes, None, None]  # empirical (biased) covariances, as sklearn's
        # sum_k pi_k [(1 - s) cov_k + s (tr(cov_k) / d) I]: scikit-learn's shrunk_covariance per class.
        mu = np.trace(cov, axis1=1, axis2=2) / d
        sigma = (1.0 - self.shrinkage) * np.tensordot(priors, cov, axes=1)
        sigma.flat[:: d + 1] += self.shrinkage * float(priors @ mu)
        means = self._means[classes]
        weights = None
        if self.shrinkage > 0.0:  # shrunk: positive definite unless every class is a single state
            try:
                weights = np.linalg.solve(sigma, means.T).T
            except np.linalg.LinAlgError:
                weights = None
        if weights is None:  # possibly singular: the least-squares solution, as sklearn's lsqr solver
            weights = np.linalg.lstsq(sigma, means.T, rcond=None)[0].T
        bias = -0.5 * np.einsum("kd,kd->k", means, weights) + np.log(priors)
        self._model = (classes, weights, bias)
        return self._model

    def _posteriors(self, x: np.ndarray) -> np.ndarray:
        """p(k | x) for (n, d) states, (n, A); zeros before any trial."""
        out = np.zeros((x.shape[0], self.n_actions))
        if self.n_states_seen == 0:
            return out
        classes, weights, bias = self._fit()
        scores = x @ weights.T + bias
        scores -= scores.max(axis=1, keepdims=True)
        p = np.exp(scores)
        out[:, classes] = p / p.sum(axis=1, keepdims=True)
        return out

    def _q(self, x: np.ndarray) -> np.ndarray:
        return self._posteriors(x[None, :])[0]

    def q_values(self, states: Any) -> np.ndarray:
        """The class posteriors p(k | x) of a batch, (n, n_actions) float64; side-effect free."""
        return self._posteriors(self._as_states(states))

    # ------------------------------------------------------------- learning
    def _target(self, target: Any) -> int:
        if target is None:
            raise ValueError("the supervised decoder learns from the true target: pass target= (it is not RL)")
        return self._check_action(target, name="target")

    def update(self, state: Any, action: int, reward: float, *, target: Any = None) -> float:
        """Add the trial's (state, true target) and refit; returns NaN (no TD error: not a reinforcement learner)."""
        x = self._as_state(state)
        self._check_action(action)
        self._check_reward(reward)
        k = self._target(target)
        self._add(x, k)
        return math.nan

    def learn_step(
        self, state: Any, action: int, reward: float, *, next_state: Any = None, terminal: bool, target: Any = None
    ) -> float:
        """One step of a multi-step trial: the step's (state, true target) is learned like a trial; NaN."""
        x, _, _, _ = self._check_step(state, action, reward, next_state, terminal)
        k = self._target(target)
        self._add(x, k)
        return math.nan

    def _add(self, x: np.ndarray, k: int) -> None:
        d = x.shape[0]
        if self._means is None:
            self._dim = d
            self._means = np.zeros((self.n_actions, d))
            self._m2 = np.zeros((self.n_actions, d, d))
        self._counts[k] += 1
        delta = x - self._means[k]
        self._means[k] += delta / self._counts[k]
        self._m2[k] += np.outer(delta, x - self._means[k])
        self._model = None

    # ------------------------------------------------------------- checkpoints
    def _learned_state(self) -> dict[str, Any]:
        return {
            "counts": torch.from_numpy(self._counts.copy()),
            "means": None if self._means is None else torch.from_numpy(self._means.copy()),
            "m2": None if self._m2 is None else torch.from_numpy(self._m2.copy()),
        }

    def _load_learned_state(self, state: dict[str, Any]) -> None:
        counts = torch.as_tensor(state["counts"]).numpy().astype(np.int64).copy()
        if counts.shape != (self.n_actions,):
            raise ValueError(f"class counts have shape {counts.shape}, expected ({self.n_actions},)")
        means = None if state["means"] is None else torch.as_tensor(state["means"]).double().numpy().copy()
        m2 = None if state["m2"] is None else torch.as_tensor(state["m2"]).double().numpy().copy()
        if means is not None and (means.shape[0] != self.n_actions or m2 is None or m2.shape[0] != self.n_actions):
            raise ValueError("class statistics have inconsistent shapes")
        self._counts, self._means, self._m2, self._model = counts, means, m2, None
