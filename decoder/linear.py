"""Q-learning with a linear value function per action (Sutton & Barto 2018, Sections 9.4, 10.1 and 12.10).

Features: phi(x) = [z(x), 1], with z the state z-scored by the running mean and standard deviation per unit of
the states learned from *before* this one (``normalization="zscore"``, the default; unit scale while fewer than
two states were seen) or the raw state (``normalization="none"``), and a bias feature 1. The value of action a is

    Q_a(x) = w_a . phi(x)                                              (linear in the features, S&B 9.4)

with every w_a zero at the start (so all Q values are 0 and the first act is action 0, as for Q-KTD).

Single-step trial (the two-target task), the semi-gradient update of S&B 10.1 with a terminal next state:

    delta = r - Q_a(x),    w_a <- w_a + alpha delta phi(x),    alpha = step_size / (phi(x) . phi(x))

The step is normalized by ||phi||^2 (normalized LMS; S&B 9.6's rule of thumb alpha = (tau E[phi^T phi])^-1
with tau = 1 on the current feature vector), so step_size = 1 would fit r exactly at x; stable for
0 < step_size < 2 whatever the scale of the states.

Multi-step trial: Watkins's Q(lambda) with accumulating traces (S&B 12.10), reset at the start of each trial:

    z_b <- gamma lambda z_b for every action b (0 instead after a non-greedy, exploratory action),
    z_a <- z_a + phi(x),
    delta = r + gamma max_b Q_b(x') - Q_a(x)     (no bootstrap on a terminal step without next_state),
    w_b <- w_b + alpha delta z_b  for every action b.

Unlike Q-KTD's eq. (1) the values used inside a trial are the current ones (online updates). The running
normalization statistics are updated after each state has been learned from.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch

from decoder.base import OnlineDecoder, RunningMoments, check_int
from decoder.specs import LINEAR_SPEC

__all__ = ["LinearQ"]


class LinearQ(OnlineDecoder):
    """Q-learning with a linear value function per action on the (optionally z-scored) state.

    n_actions:   number of discrete actions, >= 1.
    step_size:   normalized step alpha * ||phi||^2, in (0, 2); default 0.5.
    discount:    gamma in [0, 1] (multi-step trials only).
    trace_decay: lambda in [0, 1] (Watkins's Q(lambda), multi-step trials only).
    normalization: "zscore" (default): z-score the states with running statistics; "none": the raw state.
    epsilon:     exploration rate of ``act``; 0 = greedy (ties to the lowest action index).
    seed:        seed of the exploration generator.
    """

    name: ClassVar[str] = LINEAR_SPEC.name
    label: ClassVar[str] = LINEAR_SPEC.label
    hyperparameters = LINEAR_SPEC.params

    def __init__(
        self,
        *,
        n_actions: int,
        step_size: float = 0.5,
        discount: float = 1.0,
        trace_decay: float = 0.0,
        normalization: str = "zscore",
        epsilon: float = 0.0,
        seed: int | None = None,
    ) -> None:
        param = LINEAR_SPEC.param  # the declared checks and messages (decoder.specs)
        self.n_actions = check_int("n_actions", n_actions, low=1)
        self.step_size = param("step_size").check(step_size)
        self.discount = param("discount").check(discount)
        self.trace_decay = param("trace_decay").check(trace_decay)
        self.normalization = param("normalization").check(normalization)
        self.epsilon = param("epsilon").check(epsilon)
        self.seed = param("seed").check(seed)
        self._dim = None
        self._rng = self._new_rng(self.seed)
        self._weights: np.ndarray | None = None  # (n_actions, d + 1), allocated at the first state
        self._moments = RunningMoments()
        self._n_states = 0
        self._traces: np.ndarray | None = None  # during a multi-step trial
        self._cut_traces = False

    def __repr__(self) -> str:
        return (
            f"LinearQ(n_actions={self.n_actions}, step_size={self.step_size}, discount={self.discount}, "
            f"trace_decay={self.trace_decay}, normalization={self.normalization!r}, epsilon={self.epsilon})"
        )

    @property
    def weights(self) -> np.ndarray:
        """w, (n_actions, d + 1) float64 copy (the last column is the bias); zeros before the first state."""
        d = self._dim or 0
        return np.zeros((self.n_actions, d + 1)) if self._weights is None else self._weights.copy()

    def get_params(self) -> dict[str, Any]:
        return {
            "n_actions": self.n_actions,
            "step_size": self.step_size,
            "discount": self.discount,
            "trace_decay": self.trace_decay,
            "normalization": self.normalization,
            "epsilon": self.epsilon,
            "seed": self.seed,
        }

    # ------------------------------------------------------------- features
    def _features(self, x: np.ndarray) -> np.ndarray:
        """phi(x) of a (d,) or (n, d) array: [z(x), 1]."""
        d = x.shape[-1]
        z = (x - self._moments.center(d)) / self._moments.scale(d) if self.normalization == "zscore" else x
        ones = np.ones((*x.shape[:-1], 1))
        return np.concatenate([z, ones], axis=-1)

    def _w(self, d: int) -> np.ndarray:
        if self._weights is None:
            self._weights = np.zeros((self.n_actions, d + 1))
        return self._weights

    def _q(self, x: np.ndarray) -> np.ndarray:
        if self._weights is None:
            return np.zeros(self.n_actions)
        return self._weights @ self._features(x)

    def q_values(self, states: Any) -> np.ndarray:
        """Q(x, a) of a batch, (n, n_actions) float64; side-effect free."""
        x = self._as_states(states)
        if self._weights is None or x.shape[0] == 0:
            return np.zeros((x.shape[0], self.n_actions))
        return self._features(x) @ self._weights.T

    # ------------------------------------------------------------- learning
    def _alpha(self, phi: np.ndarray) -> float:
        return self.step_size / float(phi @ phi)  # ||phi||^2 >= 1 (the bias feature)

    def update(self, state: Any, action: int, reward: float) -> float:
        """Learn a single-step trial: delta = r - Q_a(x), w_a += alpha delta phi(x); returns delta."""
        if self.in_trial:
            raise ValueError("a multi-step trial is in progress: finish it with learn_step(..., terminal=True)")
        x = self._as_state(state)
        action = self._check_action(action)
        reward = self._check_reward(reward)
        self._dim = x.shape[0]
        w = self._w(self._dim)
        phi = self._features(x)
        delta = reward - float(w[action] @ phi)
        w[action] += self._alpha(phi) * delta * phi
        self._observe(x)
        return delta

    def learn_step(self, state: Any, action: int, reward: float, *, next_state: Any = None, terminal: bool) -> float:
        """One step of a multi-step trial (Watkins's Q(lambda), module docstring); returns delta."""
        x, action, reward, x_next = self._check_step(state, action, reward, next_state, terminal)
        self._dim = x.shape[0]
        w = self._w(self._dim)
        phi = self._features(x)
        q = w @ phi
        if self._traces is None:
            self._traces = np.zeros_like(w)
        elif self._cut_traces:
            self._traces[:] = 0.0
        else:
            self._traces *= self.discount * self.trace_decay
        self._traces[action] += phi
        bootstrap = 0.0 if x_next is None else self.discount * float(np.max(w @ self._features(x_next)))
        delta = reward + bootstrap - float(q[action])
        w += self._alpha(phi) * delta * self._traces
        self._cut_traces = bool(q[action] < q.max())  # an exploratory action ends the trace (Watkins)
        self._observe(x)
        if terminal:
            self._traces, self._cut_traces = None, False
        return delta

    def _observe(self, x: np.ndarray) -> None:
        self._moments.add(x)
        self._n_states += 1

    # ------------------------------------------------------------- checkpoints
    def _learned_state(self) -> dict[str, Any]:
        return {
            "weights": None if self._weights is None else torch.from_numpy(self._weights.copy()),
            "moments": self._moments.state(),
            "n_states": self._n_states,
        }

    def _load_learned_state(self, state: dict[str, Any]) -> None:
        weights = state["weights"]
        if weights is not None:
            weights = torch.as_tensor(weights).double().numpy().copy()
            if weights.ndim != 2 or weights.shape[0] != self.n_actions:
                raise ValueError(f"weights have shape {weights.shape}, expected ({self.n_actions}, d + 1)")
        moments = RunningMoments()
        moments.load(state["moments"])
        n_states = int(state["n_states"])
        self._weights, self._moments, self._n_states = weights, moments, n_states
        self._traces, self._cut_traces = None, False
