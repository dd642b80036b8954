"""Q-learning with a multilayer-perceptron value function, after DiGiovanna et al. 2009 (docs/references.md).

DiGiovanna, Mahmoudi, Fortes, Principe and Sanchez ("Coadaptive brain-machine interface via reinforcement
learning", IEEE TBME 56(1), 2009) decode rats' motor-cortex activity into reaches of a prosthetic arm in a 3-D
workspace with a Q-learning agent whose value function is a neural network trained online from the reward,
co-adapting with the user. What this module takes from that paper and what it chooses is listed in
docs/references.md ("DiGiovanna 2009"): the network's exact size, its input filtering and its step sizes could
not be checked against the paper's text here, so they are parameters with defaults chosen for this workbench.

The network (one or more hidden layers, linear output units, one per action):

    h_0 = z(x),    h_l = f(W_l h_{l-1} + b_l)  (l = 1..L),    Q(x, .) = W_o h_L + b_o

with f = tanh (default) or relu, z(x) the state z-scored by running statistics of the states learned from before
(``normalization="zscore"``, the default, as in ``decoder.linear``), hidden weights drawn uniformly in
+-1/sqrt(fan_in) from a generator seeded by ``seed`` (torch.nn.Linear's default range) and zero output weights
(every Q value is 0 at the start, as for Q-KTD: the first act is action 0).

Updates are online, one per step, by the semi-gradient TD rule on all the weights theta (Sutton & Barto 2018,
Sections 10.1 and 12.10); the gradient of Q_a(x) is computed by back-propagation, written out here so that one
step costs a few small matrix products:

    single-step trial:  delta = r - Q_a(x),  theta <- theta + eta delta grad_theta Q_a(x)
    multi-step trial:   e <- gamma lambda e + grad_theta Q_a(x)   (e <- grad after an exploratory action: Watkins)
                        delta = r + gamma max_b Q_b(x') - Q_a(x),  theta <- theta + eta delta e

Extension, not in the 2009 paper: ``replay_size > 0`` keeps the last ``replay_size`` one-step transitions and,
after every online step, applies ``replay_batch`` further one-step updates (lambda = 0) to transitions drawn
uniformly from them with the decoder's seeded generator (experience replay, Lin 1992). Off by default.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch

from decoder.base import OnlineDecoder, RunningMoments, check_device, check_int
from decoder.specs import MLP_SPEC

__all__ = ["MLPQ"]


class MLPQ(OnlineDecoder):
    """Q-learning with a torch MLP value function, online TD updates (module docstring).

    n_actions:    number of discrete actions (output units), >= 1.
    hidden_sizes: units per hidden layer, e.g. (16,) (default) or (32, 16).
    activation:   "tanh" (default) or "relu".
    step_size:    eta > 0 (default 0.05).
    discount:     gamma in [0, 1] (multi-step trials only).
    trace_decay:  lambda in [0, 1] (multi-step trials only).
    normalization: "zscore" (default): z-score the states with running statistics; "none": the raw state.
    epsilon:      exploration rate of ``act``; 0 = greedy (ties to the lowest action index).
    replay_size:  0 (default: the paper's online updates) or the size of the experience-replay buffer (extension).
    replay_batch: replayed transitions per step when replay_size > 0.
    seed:         seed of the initial weights and of every draw (exploration, replay).
    dtype:        torch.float64 (default) or torch.float32.
    device:       "cpu" (default) or a CUDA device where one is present.
    """

    name: ClassVar[str] = MLP_SPEC.name
    label: ClassVar[str] = MLP_SPEC.label
    hyperparameters = MLP_SPEC.params

    def __init__(
        self,
        *,
        n_actions: int,
        hidden_sizes: Sequence[int] = (16,),
        activation: str = "tanh",
        step_size: float = 0.05,
        discount: float = 1.0,
        trace_decay: float = 0.0,
        normalization: str = "zscore",
        epsilon: float = 0.0,
        replay_size: int = 0,
        replay_batch: int = 4,
        seed: int | None = None,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ) -> None:
        param = MLP_SPEC.param  # the declared checks and messages (decoder.specs)
        self.n_actions = check_int("n_actions", n_actions, low=1)
        self.hidden_sizes: tuple[int, ...] = param("hidden_sizes").check(hidden_sizes)
        self.activation = param("activation").check(activation)
        self.step_size = param("step_size").check(step_size)
        self.discount = param("discount").check(discount)
        self.trace_decay = param("trace_decay").check(trace_decay)
        self.normalization = param("normalization").check(normalization)
        self.epsilon = param("epsilon").check(epsilon)
        self.replay_size = param("replay_size").check(replay_size)
        self.replay_batch = param("replay_batch").check(replay_batch)
        self.seed = param("seed").check(seed)
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.dtype = dtype
        self.device = check_device(device)
        self._dim = None
        self._rng = self._new_rng(self.seed)
        self._params: list[torch.Tensor] = []  # W_1, b_1, ..., W_L, b_L, W_o, b_o once d is known
        self._moments = RunningMoments()
        self._n_states = 0
        self._traces: list[torch.Tensor] | None = None
        self._cut_traces = False
        self._replay: deque[tuple[np.ndarray, int, float, np.ndarray | None]] = deque(maxlen=max(self.replay_size, 1))

    def __repr__(self) -> str:
        return (
            f"MLPQ(n_actions={self.n_actions}, hidden_sizes={self.hidden_sizes}, activation={self.activation!r}, "
            f"step_size={self.step_size}, discount={self.discount}, trace_decay={self.trace_decay}, "
            f"replay_size={self.replay_size})"
        )

    @property
    def parameters(self) -> list[np.ndarray]:
        """[W_1, b_1, ..., W_o, b_o] as float64 copies (empty before the first state)."""
        return [p.double().cpu().numpy().copy() for p in self._params]

    def get_params(self) -> dict[str, Any]:
        return {
            "n_actions": self.n_actions,
            "hidden_sizes": list(self.hidden_sizes),
            "activation": self.activation,
            "step_size": self.step_size,
            "discount": self.discount,
            "trace_decay": self.trace_decay,
            "normalization": self.normalization,
            "epsilon": self.epsilon,
            "replay_size": self.replay_size,
            "replay_batch": self.replay_batch,
            "seed": self.seed,
            "dtype": str(self.dtype).removeprefix("torch."),
            "device": str(self.device),
        }

    # ------------------------------------------------------------- network
    def _build(self, d: int) -> None:
        """The initial weights, drawn once d is known (module docstring)."""
        generator = torch.Generator().manual_seed(0 if self.seed is None else self.seed)
        params = []
        fan_in = d
        for width in self.hidden_sizes:
            bound = 1.0 / math.sqrt(fan_in)
            weight = (torch.rand((width, fan_in), generator=generator, dtype=torch.float64) * 2.0 - 1.0) * bound
            bias = (torch.rand(width, generator=generator, dtype=torch.float64) * 2.0 - 1.0) * bound
            params += [weight, bias]
            fan_in = width
        params += [torch.zeros((self.n_actions, fan_in), dtype=torch.float64), torch.zeros(self.n_actions)]
        self._params = [p.to(device=self.device, dtype=self.dtype) for p in params]

    def _input(self, x: np.ndarray) -> torch.Tensor:
        d = x.shape[-1]
        z = (x - self._moments.center(d)) / self._moments.scale(d) if self.normalization == "zscore" else x
        return torch.from_numpy(np.ascontiguousarray(z)).to(device=self.device, dtype=self.dtype)

    def _f(self, pre: torch.Tensor) -> torch.Tensor:
        return torch.tanh(pre) if self.activation == "tanh" else torch.relu(pre)

    def _forward(self, z: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Q of one input (A,) and the layer outputs [h_0, ..., h_L] (needed by the gradient)."""
        layers = [z]
        h = z
        params = self._params
        for layer in range(len(self.hidden_sizes)):
            h = self._f(torch.addmv(params[2 * layer + 1], params[2 * layer], h))
            layers.append(h)
        return torch.addmv(params[-1], params[-2], h), layers

    def _gradient(self, layers: list[torch.Tensor], action: int) -> list[torch.Tensor]:
        """grad_theta Q_action(x) by back-propagation, in the order of ``_params``."""
        params = self._params
        n_hidden = len(self.hidden_sizes)
        grad_wo = torch.zeros_like(params[-2])
        grad_wo[action] = layers[-1]
        grad_bo = torch.zeros_like(params[-1])
        grad_bo[action] = 1.0
        grads = [grad_wo, grad_bo]
        back = params[-2][action]  # dQ_a / dh_L
        for layer in range(n_hidden - 1, -1, -1):
            h = layers[layer + 1]
            slope = 1.0 - h * h if self.activation == "tanh" else (h > 0).to(h.dtype)
            dpre = back * slope
            grads = [torch.outer(dpre, layers[layer]), dpre, *grads]
            if layer > 0:
                back = params[2 * layer].T @ dpre
        return grads

    def _q(self, x: np.ndarray) -> np.ndarray:
        if not self._params:
            return np.zeros(self.n_actions)
        with torch.no_grad():
            q, _ = self._forward(self._input(x))
        return q.double().cpu().numpy()

    def q_values(self, states: Any) -> np.ndarray:
        """Q(x, a) of a batch, (n, n_actions) float64; side-effect free."""
        x = self._as_states(states)
        if not self._params or x.shape[0] == 0:
            return np.zeros((x.shape[0], self.n_actions))
        h = self._input(x)
        params = self._params
        for layer in range(len(self.hidden_sizes)):
            h = self._f(torch.addmm(params[2 * layer + 1], h, params[2 * layer].T))
        return torch.addmm(params[-1], h, params[-2].T).double().cpu().numpy()

    # ------------------------------------------------------------- learning
    def _ensure(self, x: np.ndarray) -> None:
        self._dim = x.shape[0]
        if not self._params:
            self._build(self._dim)

    def _one_step(self, x: np.ndarray, action: int, reward: float, x_next: np.ndarray | None) -> float:
        """One-step semi-gradient TD update at x (lambda = 0); returns delta."""
        q, layers = self._forward(self._input(x))
        bootstrap = 0.0
        if x_next is not None:
            bootstrap = self.discount * float(self._forward(self._input(x_next))[0].max())
        delta = reward + bootstrap - float(q[action])
        for p, g in zip(self._params, self._gradient(layers, action), strict=True):
            p.add_(g, alpha=self.step_size * delta)
        return delta

    def update(self, state: Any, action: int, reward: float) -> float:
        """Learn a single-step trial: delta = r - Q_a(x), theta += eta delta grad Q_a(x); returns delta."""
        if self.in_trial:
            raise ValueError("a multi-step trial is in progress: finish it with learn_step(..., terminal=True)")
        x = self._as_state(state)
        action = self._check_action(action)
        reward = self._check_reward(reward)
        self._ensure(x)
        delta = self._one_step(x, action, reward, None)
        self._remember(x, action, reward, None)
        self._observe(x)
        return delta

    def learn_step(self, state: Any, action: int, reward: float, *, next_state: Any = None, terminal: bool) -> float:
        """One step of a multi-step trial (TD(lambda) traces on the weights, Watkins's cut); returns delta."""
        x, action, reward, x_next = self._check_step(state, action, reward, next_state, terminal)
        self._ensure(x)
        q, layers = self._forward(self._input(x))
        grads = self._gradient(layers, action)
        if self._traces is None or self._cut_traces:
            self._traces = grads
        else:
            decay = self.discount * self.trace_decay
            for e, g in zip(self._traces, grads, strict=True):
                e.mul_(decay).add_(g)
        bootstrap = 0.0
        if x_next is not None:
            bootstrap = self.discount * float(self._forward(self._input(x_next))[0].max())
        delta = reward + bootstrap - float(q[action])
        for p, e in zip(self._params, self._traces, strict=True):
            p.add_(e, alpha=self.step_size * delta)
        self._cut_traces = bool(q[action] < q.max())
        self._remember(x, action, reward, x_next)
        self._observe(x)
        if terminal:
            self._traces, self._cut_traces = None, False
        return delta

    def _remember(self, x: np.ndarray, action: int, reward: float, x_next: np.ndarray | None) -> None:
        """Experience replay (extension, off unless replay_size > 0): store, then replay a few transitions."""
        if self.replay_size == 0:
            return
        if self._replay:
            for index in self._rng.integers(len(self._replay), size=self.replay_batch):
                xr, ar, rr, nr = self._replay[int(index)]
                self._one_step(xr, ar, rr, nr)
        self._replay.append((x.copy(), action, reward, None if x_next is None else x_next.copy()))

    def _observe(self, x: np.ndarray) -> None:
        self._moments.add(x)
        self._n_states += 1

    # ------------------------------------------------------------- checkpoints
    def _learned_state(self) -> dict[str, Any]:
        replay = list(self._replay) if self.replay_size else []
        return {
            "params": [p.cpu().clone() for p in self._params],
            "moments": self._moments.state(),
            "n_states": self._n_states,
            "replay_states": [torch.from_numpy(r[0].copy()) for r in replay],
            "replay_actions": [int(r[1]) for r in replay],
            "replay_rewards": [float(r[2]) for r in replay],
            "replay_next": [None if r[3] is None else torch.from_numpy(r[3].copy()) for r in replay],
        }

    def _load_learned_state(self, state: dict[str, Any]) -> None:
        params = [torch.as_tensor(p) for p in state["params"]]
        if params and len(params) != 2 * (len(self.hidden_sizes) + 1):
            raise ValueError(f"{len(params)} weight arrays, the network has {2 * (len(self.hidden_sizes) + 1)}")
        if params and params[-1].shape != (self.n_actions,):
            raise ValueError(f"output bias has shape {tuple(params[-1].shape)}, expected ({self.n_actions},)")
        moments = RunningMoments()
        moments.load(state["moments"])
        replay: deque = deque(maxlen=max(self.replay_size, 1))
        for x, a, r, n in zip(
            state["replay_states"], state["replay_actions"], state["replay_rewards"], state["replay_next"], strict=True
        ):
            replay.append(
                (
                    torch.as_tensor(x).double().numpy().copy(),
                    int(a),
                    float(r),
                    None if n is None else torch.as_tensor(n).double().numpy().copy(),
                )
            )
        self._params = [p.to(device=self.device, dtype=self.dtype).clone() for p in params]
        self._moments, self._n_states, self._replay = moments, int(state["n_states"]), replay
        self._traces, self._cut_traces = None, False
