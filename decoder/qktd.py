"""Q-learning via kernel temporal difference, KTD(lambda), in torch.

The paper ([Bae2013] in docs/references.md, Sections II-A and IV) approximates each action's value
function in a reproducing kernel Hilbert space with a Gaussian kernel

    kappa(x, c) = exp(-||x - c||^2 / (2 h^2))                                   (Section IV)

so that, after t - 1 updates, the value of action n at a state x is eq. (3):

    Q_n(x) = eta * sum_j e_TD(j) I_k(j) kappa(x, x(j)) = sum_j alpha_{j,n} kappa(x, c_j).

Every update turns the visited state into a centre c_j whose coefficient for the chosen action is
eta * e_TD and zero for the other actions. Multi-step trials follow eq. (2) (Q-learning form of eq. (1)):
the TD error of step t,

    e_TD(t) = r(t+1) + gamma * max_a Q(x(t+1), a) - Q(x(t), a(t)),

is spread back over the trial's states x(k), k <= t, with eligibility lambda^(t-k). As in eq. (1) the value
function on the right-hand side is the one from before the trial, so the whole trial is one update of f.
(Eq. (2) prints the inner sum up to t - 1; with that bound a single-step trial would never update, which
contradicts eq. (3), so the inner sum runs to t as in eq. (1).)

Reading of the paper's adaptive kernel size (Section IV: "from all squared distances between pairs of
previously seen input states, we can obtain an estimate of the mean distance, and this value is also averaged
along with past kernel sizes to assign current kernel size"):

    d_n = sqrt( mean_{i<j<=n} ||x_i - x_j||^2 )          the mean distance of the n states seen so far
    h_n = (h_2 + ... + h_{n-1} + d_n) / (n - 1)          averaged along with the past kernel sizes

h_n is formed as soon as the n-th state has been learned from, and it is the kernel size every evaluation uses
until the next state is learned from; so a trial's state is decoded with the kernel size of the *previously*
seen states, and the size is defined from the second state on. Before that, the only centre is the first state
with a zero coefficient ("the initial error is set to zero, and the first input state vector is assigned as the
first unit's center"), so every Q value is exactly 0 whatever h is; the decoder then evaluates the h -> 0
limit of the kernel (1 on an identical state, else 0). The mean pairwise squared distance is kept in O(d) per
state: sum_{i<j} ||x_i - x_j||^2 = n * sum_i ||x_i - mean||^2, and the latter is a Welford running sum.

Quantization (QKLMS [Chen2012], used by the lab's later Q-KTD code [Thapa2022]): with ``quantization > 0`` a state
whose nearest centre lies within that Euclidean distance does not become a centre; eta * e_TD is added to that
centre's coefficient instead, which bounds the dictionary. ``quantization = 0`` is the paper's rule.

The lab's protocol (docs/references.md, "Bae lab Q-KTD code"): options that the lab's later public Q-KTD code
(EMBC 2022, ``Code_Step02_KTD_EEG_wQuantization_v02.m``) uses, each off by default so that the defaults stay the
paper's. Facts of that code: step size 0.5; every trial's input min-max normalized to [-1, 1] over its channels;
kernel size 0.3 * sqrt(mean over the dictionary of ||x - c_j||^2) computed for each state before it is decoded;
ties of the greedy action broken at random; epsilon-greedy with epsilon 0.01, halved every 50th epoch; a
quantization threshold 0.1 on the *squared* distance ||x - c||^2 of the normalized input (a distance of
sqrt(0.1) = 0.316 in the units of ``quantization`` here); 100 epochs and 10 Monte Carlo runs.

``kernel_size_rule="lab"`` (with ``kernel_size="adaptive"``): the kernel size of a state x is

    h(x) = kernel_size_factor * sqrt( mean_j ||x - c_j||^2 )      over the centres c_j of the dictionary,

formed from the same squared distances as the kernel itself (no extra pass). It depends on x: ``kernel_size_``
is the size of the last state evaluated. With an empty dictionary, or h(x) = 0 (x equal to every centre), the
h -> 0 limit is used as under the paper's rule.
``tie_breaking="random"``: the greedy action is drawn uniformly among the actions of maximal Q (exact ties) from
the decoder's seeded generator (the lab's code draws among all actions on a tie; the two agree when every Q is
equal, which is when ties occur in practice). ``"lowest"`` (default) takes the lowest index.
``epsilon_decay`` / ``epsilon_decay_every``: after every ``epsilon_decay_every``-th trial learned, the current
exploration rate ``epsilon_`` is multiplied by ``epsilon_decay``; ``decay_epsilon()`` applies one step of it on
demand (the replay's epoch schedule, ``app.experiment.epochs``, calls it every N epochs as the lab does).
``normalization="minmax"``: each state x (a trial's input) is mapped to 2 (x - min x) / (max x - min x) - 1 over
its units before anything else, so centres, distances, kernel sizes and ``quantization`` are in normalized units;
a constant state (max = min, on which the lab's code stops) maps to the zero vector.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from os import PathLike
from typing import Any

import numpy as np
import torch

from checks import check_int as _check_int
from checks import check_real as _check_real
from decoder.base import Decoder, as_float_array, as_state_batch, rng_state_from_strings, rng_state_to_strings
from decoder.specs import QKTD_SPEC

__all__ = ["QKTD"]

_FORMAT_VERSION = 1
# Elements of one (states x centres) block in q_values; bounds the temporary memory to ~128 MiB in float64.
_BLOCK_ELEMENTS = 1 << 24


@dataclass
class _Evaluation:
    """The kernel sum of one state, kept so that ``update`` after ``act`` on the same state reuses it."""

    state: np.ndarray  # (d,) float64, as validated
    q: np.ndarray  # (n_actions,) float64
    nearest: int  # index of the nearest centre, -1 when there is none
    nearest_sqdist: float


class DivergenceError(ValueError):
    """The TD error or Q overflowed (a step size too large for the rewards): one line, the trial is not kept."""


def _h_limit(h: float) -> bool:
    """Whether the kernel is its h -> 0 limit (h undefined, or so small that h^2 underflows)."""
    return math.isnan(h) or h * h == 0.0


def _same_state(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal`` of two validated states, at once when they are one object (``_as_state`` reuses it)."""
    return a is b or np.array_equal(a, b)


def _check_amount(amount: float, step_size: float) -> None:
    if not math.isfinite(amount):
        raise DivergenceError(
            f"Q diverged (an update of {amount}): step_size {step_size:g} is too large; a Gaussian-kernel TD "
            "update converges for 0 < step_size < 2"
        )


class QKTD(Decoder):
    """Q-learning via KTD(lambda) with a Gaussian kernel (eqs. (1)-(3) of the paper); a ``decoder.base.Decoder``.

    Hyperparameters (keyword-only). They are validated when given and kept in one canonical form: numbers as
    ``float`` (``n_actions`` and ``seed`` as ``int``), ``dtype`` as a ``torch.dtype`` (its name, "float64", is
    accepted too) and ``device`` as a ``torch.device``. ``get_params()`` returns them as constructor keywords, with
    ``dtype`` and ``device`` by name (so a checkpoint holds plain data): ``QKTD(**q.get_params())`` is an untrained
    decoder with the same hyperparameters, and ``get_params()`` of it is equal. ``set_params(**changes)`` checks
    the changes as the constructor does; see its docstring for what may change once the decoder has learned.

    n_actions:    number of discrete actions (output units), >= 1.
    step_size:    eta > 0; the paper uses 0.5.
    discount:     gamma in [0, 1]; the paper uses 1 (single-step trials, where it has no effect).
    trace_decay:  lambda in [0, 1]; the paper uses 0.
    kernel_size:  a positive float h (fixed), or ``"adaptive"`` (the paper's rule, see the module docstring).
    quantization: 0 = every state learned from becomes a centre (the paper); > 0 = QKLMS merge distance, in
                  the units of the states (Hz for firing rates).
    epsilon:      exploration rate of ``act``; 0 = greedy (ties go to the lowest action index).
    seed:         seed of the generator used for exploration (only drawn from when epsilon > 0 or ties are random).
    kernel_size_rule:   "paper" (default: the adaptive rule of the module docstring) or "lab" (factor x the RMS
                  distance from the state to the dictionary); "lab" needs kernel_size="adaptive".
    kernel_size_factor: the factor of the "lab" rule, > 0 (the lab: 0.3).
    tie_breaking: "lowest" (default) or "random" (uniform among the tied greedy actions, seeded).
    epsilon_decay:       factor in (0, 1] applied to the exploration rate (1 = constant, default).
    epsilon_decay_every: apply it after every N-th trial learned; 0 (default) = only through ``decay_epsilon``.
    normalization: "none" (default) or "minmax" (each state to [-1, 1] over its units, module docstring).
    dtype:        torch.float64 (default) or torch.float32 (or "float64" / "float32") for the dictionary and
                  kernel evaluations.
    device:       "cpu" (default) or a CUDA device where one is present.
    """

    name = QKTD_SPEC.name
    label = QKTD_SPEC.label
    hyperparameters = QKTD_SPEC.params

    def __init__(
        self,
        *,
        n_actions: int,
        step_size: float = 0.5,
        discount: float = 1.0,
        trace_decay: float = 0.0,
        kernel_size: float | str = "adaptive",
        quantization: float = 0.0,
        epsilon: float = 0.0,
        seed: int | None = None,
        dtype: torch.dtype | str = torch.float64,
        device: str | torch.device = "cpu",
        kernel_size_rule: str = "paper",
        kernel_size_factor: float = 0.3,
        tie_breaking: str = "lowest",
        epsilon_decay: float = 1.0,
        epsilon_decay_every: int = 0,
        normalization: str = "none",
    ) -> None:
        param = QKTD_SPEC.param  # the declared checks and messages (decoder.specs)
        self.n_actions = _check_int("n_actions", n_actions, low=1)
        # Any eta > 0: the divergence guard is the decoder's own (the flags and grids refuse eta >= 2).
        self.step_size = _check_real("step_size", step_size, low=0.0, low_open=True)
        self.discount = param("discount").check(discount)
        self.trace_decay = param("trace_decay").check(trace_decay)
        self.kernel_size: float | str = param("kernel_size").check(kernel_size)
        self.quantization = param("quantization").check(quantization)
        self.epsilon = param("epsilon").check(epsilon)
        self.seed = param("seed").check(seed)
        if isinstance(dtype, str):  # by name, as get_params gives it
            dtype = {"float32": torch.float32, "float64": torch.float64}.get(dtype.removeprefix("torch."), dtype)
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.dtype = dtype
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError) as error:
            raise ValueError(f"device {device!r} is not a torch device: {error}") from None
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {device!r} was asked for, but torch sees no CUDA device here")
        self.kernel_size_rule = param("kernel_size_rule").check(kernel_size_rule)
        if self.kernel_size_rule == "lab" and self.kernel_size != "adaptive":
            raise ValueError("kernel_size_rule 'lab' forms the kernel size itself: it needs kernel_size='adaptive'")
        self.kernel_size_factor = param("kernel_size_factor").check(kernel_size_factor)
        self.tie_breaking = param("tie_breaking").check(tie_breaking)
        self.epsilon_decay = param("epsilon_decay").check(epsilon_decay)
        self.epsilon_decay_every = param("epsilon_decay_every").check(epsilon_decay_every)
        self.normalization = param("normalization").check(normalization)
        self._lab = self.kernel_size_rule == "lab"
        self._reset()

    # ------------------------------------------------------------------ state
    def reset(self, *, seed: int | None = None) -> QKTD:
        """Forget everything learned and start afresh with ``seed``, as ``QKTD(**get_params(), seed=seed)`` would
        (same settings; the same decisions and values bit for bit): a session reuses the decoder object instead
        of building one. Returns ``self``."""
        if seed is not None:
            seed = _check_int("seed", seed, low=0)
        self.seed = seed
        self._reset()
        return self

    def _reset(self) -> None:
        self._dim: int | None = None
        self._n = 0
        self._centers = torch.empty((0, 0), dtype=self.dtype, device=self.device)
        self._sqnorms = torch.empty(0, dtype=self.dtype, device=self.device)
        # (n_actions, capacity): one contiguous row per action unit, so Q = coefs[:, :n] @ k is one mv.
        self._coefs = torch.empty((self.n_actions, 0), dtype=self.dtype, device=self.device)
        self._views()
        # Welford sums of every state learned from, in float64 whatever the dtype (they feed the kernel size).
        self._n_states = 0
        self._state_mean = np.zeros(0)
        self._state_m2 = 0.0
        self._kernel_sizes: list[float] = []
        self._kernel_size_sum = 0.0
        self._h = float(self.kernel_size) if isinstance(self.kernel_size, float) else math.nan
        self._first_error_pending = True
        self._epsilon = self.epsilon
        self._n_trials = 0
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._cache: _Evaluation | None = None
        # (dtype, shape, bytes) of the last array _as_state validated, and the validated state it gave.
        self._last_state: tuple[np.dtype, tuple[int, ...], bytes, np.ndarray] | None = None
        # A multi-step trial being learned step by step: states, actions and accumulated coefficients.
        self._pending_states: list[np.ndarray] = []
        self._pending_actions: list[int] = []
        self._pending_coefs: list[float] = []

    @property
    def n_centers(self) -> int:
        """Number of centres in the dictionary."""
        return self._n

    @property
    def n_features(self) -> int | None:
        """Dimension d of the states, fixed by the first state seen (None before)."""
        return self._dim

    @property
    def centers(self) -> np.ndarray:
        """The centres c_j, (n_centers, d) float64 copy."""
        return self._centers[: self._n].double().cpu().numpy().copy()

    @property
    def coefficients(self) -> np.ndarray:
        """The coefficients alpha_{j,n}, (n_centers, n_actions) float64 copy."""
        return self._coefs[:, : self._n].T.double().cpu().numpy().copy()

    @property
    def kernel_size_(self) -> float:
        """The kernel size h evaluations use now (NaN while undefined: fewer than two distinct states seen)."""
        return self._h

    @property
    def kernel_size_history(self) -> np.ndarray:
        """Every adaptive kernel size h_2, h_3, ... in the order they were formed (one per state learned from)."""
        if isinstance(self.kernel_size, float):
            return np.full(max(self._n_states - 1, 0), self.kernel_size)
        return np.asarray(self._kernel_sizes, dtype=np.float64)

    @property
    def epsilon_(self) -> float:
        """The exploration rate ``act`` uses now: epsilon times the decays applied so far."""
        return self._epsilon

    @property
    def n_trials_learned(self) -> int:
        """Number of trials learned from (``update``, ``fit_trial``, or a multi-step trial's terminal step)."""
        return self._n_trials

    def decay_epsilon(self) -> float:
        """Multiply the current exploration rate by ``epsilon_decay`` (one step of the schedule); returns it."""
        self._epsilon *= self.epsilon_decay
        return self._epsilon

    def _trial_learned(self) -> None:
        self._n_trials += 1
        if self.epsilon_decay_every and self._n_trials % self.epsilon_decay_every == 0:
            self._epsilon *= self.epsilon_decay

    @property
    def n_states_seen(self) -> int:
        """Number of states the decoder has learned from."""
        return self._n_states

    @property
    def in_trial(self) -> bool:
        """True while a multi-step trial is being learned step by step and has not reached its end."""
        return bool(self._pending_states)

    def __repr__(self) -> str:
        return (
            f"QKTD(n_actions={self.n_actions}, step_size={self.step_size}, discount={self.discount}, "
            f"trace_decay={self.trace_decay}, kernel_size={self.kernel_size!r}, quantization={self.quantization}, "
            f"epsilon={self.epsilon}, n_centers={self._n})"
        )

    # ------------------------------------------------------------- validation
    def _as_state(self, state: Any, *, name: str = "state") -> np.ndarray:
        # The loop hands one array to q_of, act and update in turn: a NumPy array equal in dtype, shape and bytes to
        # the last one validated (once the dimension is fixed) gives the same validated state, so it is reused
        # instead of copied and checked again; the identical object also makes the evaluation cache's test cheap.
        last = self._last_state
        if (
            last is not None
            and type(state) is np.ndarray
            and state.dtype == last[0]
            and state.shape == last[1]
            and state.tobytes() == last[2]
        ):
            return last[3]
        array = as_float_array(state, name)
        if array.ndim != 1:
            raise ValueError(f"{name} must be a 1-D vector, got shape {array.shape}")
        if self._dim is not None and array.shape[0] != self._dim:
            raise ValueError(f"{name} has dimension {array.shape[0]}, the decoder's states have {self._dim}")
        if array.shape[0] == 0:
            raise ValueError(f"{name} is empty")
        if not np.isfinite(array).all():
            raise ValueError(f"{name} contains NaN or infinite values")
        if self.normalization == "minmax":
            low, high = float(array.min()), float(array.max())
            # The same operations as _minmax, so one state and a batch holding it normalize alike, bit for bit.
            array = (2.0 / (high - low)) * (array - low) - 1.0 if high > low else np.zeros_like(array)
        if type(state) is np.ndarray and self._dim is not None:
            self._last_state = (state.dtype, state.shape, state.tobytes(), array)
        return array

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        tensor = torch.from_numpy(array)
        if tensor.dtype == self.dtype and self.device.type == "cpu":
            return tensor  # what .to() would return, without its dispatch (a float64 state on the CPU)
        return tensor.to(device=self.device, dtype=self.dtype)

    def _views(self) -> None:
        """NumPy views of the CPU buffers: writing one centre through them skips torch's per-op dispatch cost."""
        # New buffers: the views of their first n centres (``_dictionary``) are made again.
        self._live: tuple[int, torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        on_cpu = self.device.type == "cpu"
        self._centers_np = self._centers.numpy() if on_cpu else None
        self._sqnorms_np = self._sqnorms.numpy() if on_cpu else None
        self._coefs_np = self._coefs.numpy() if on_cpu else None

    def _dictionary(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The n centres, their ||c||^2 and their coefficients: views of the buffers, kept while n and the buffers
        stay (slicing a tensor costs about as much as one of the kernel's ops, and a merge leaves n as it is)."""
        live = self._live
        n = self._n
        if live is None or live[0] != n:
            live = self._live = (n, self._centers[:n], self._sqnorms[:n], self._coefs[:, :n])
        return live[1], live[2], live[3]

    def _as_states(self, states: Any, *, name: str = "states") -> np.ndarray:
        array = as_state_batch(states, self._dim, name)
        if self.normalization == "minmax" and array.size:
            array = _minmax(array)
        return array

    # ------------------------------------------------------------- evaluation
    def _evaluate(self, state: np.ndarray) -> _Evaluation:
        """Q(x, .) with the current dictionary; one pass over the centres (norm expansion, cached ||c||^2)."""
        cache = self._cache
        if cache is not None and _same_state(cache.state, state):
            return cache
        n = self._n
        if n == 0:
            evaluation = _Evaluation(state, np.zeros(self.n_actions), -1, math.inf)
        else:
            x = self._tensor(state)
            sqnorm_x = float(state @ state)
            nearest, nearest_sqdist = -1, math.inf
            if self._lab:
                return self._evaluate_lab(state, x, sqnorm_x)
            centers, sqnorms, coefs = self._dictionary()
            if _h_limit(self._h):
                # h -> 0 limit of the Gaussian: 1 on an identical centre, 0 elsewhere.
                kernel = (centers == x).all(dim=1).to(self.dtype)
                exponent = None
            else:
                # -||x - c||^2 / 2h^2 = scale * (||c||^2 - 2 c.x + ||x||^2), scale = -1 / 2h^2, in one addmv:
                # the norm expansion with the ||c||^2 cached at insertion, so the centres are read once.
                scale = -0.5 / (self._h * self._h)
                exponent = torch.addmv(sqnorms, centers, x, beta=scale, alpha=-2.0 * scale)
                exponent.add_(scale * sqnorm_x)
                if self.quantization > 0.0:
                    value, index = torch.max(exponent, dim=0)  # the nearest centre has the largest exponent
                    nearest, nearest_sqdist = int(index), max(float(value) / scale, 0.0)
                kernel = exponent.exp_()
            if self.quantization > 0.0 and exponent is None:
                sqdist = torch.addmv(sqnorms, centers, x, alpha=-2.0).add_(sqnorm_x)
                value, index = torch.min(sqdist, dim=0)
                nearest, nearest_sqdist = int(index), max(float(value), 0.0)
            q = torch.mv(coefs, kernel)
            q_np = q.numpy() if self.device.type == "cpu" else q.cpu().numpy()
            # q is this call's own tensor: a float64 one is kept as it is (astype would copy it).
            evaluation = _Evaluation(state, q_np.astype(np.float64, copy=False), nearest, nearest_sqdist)
        self._cache = evaluation
        return evaluation

    def _evaluate_lab(self, state: np.ndarray, x: torch.Tensor, sqnorm_x: float) -> _Evaluation:
        """Q(x, .) under the lab's kernel size h(x) = factor * sqrt(mean_j ||x - c_j||^2) (module docstring)."""
        centers, sqnorms, coefs = self._dictionary()
        sqdist = torch.addmv(sqnorms, centers, x, alpha=-2.0).add_(sqnorm_x).clamp_(min=0.0)
        h = self.kernel_size_factor * math.sqrt(float(sqdist.mean()))
        self._h = h if h > 0.0 else math.nan
        nearest, nearest_sqdist = -1, math.inf
        if self.quantization > 0.0:
            value, index = torch.min(sqdist, dim=0)
            nearest, nearest_sqdist = int(index), float(value)
        # h = 0: x equals every centre, the h -> 0 limit.
        kernel = sqdist.mul_(-0.5 / (h * h)).exp_() if h > 0.0 else (sqdist == 0.0).to(self.dtype)
        q = torch.mv(coefs, kernel)
        q_np = q.numpy() if self.device.type == "cpu" else q.cpu().numpy()
        evaluation = _Evaluation(state, q_np.astype(np.float64), nearest, nearest_sqdist)
        self._cache = evaluation
        return evaluation

    def q_values(self, states: Any) -> np.ndarray:
        """Q(x, a) for a batch of states: (n, d) array-like -> (n, n_actions) float64. No side effects."""
        x = self._tensor(self._as_states(states))
        out = np.zeros((x.shape[0], self.n_actions))
        n = self._n
        if n == 0 or x.shape[0] == 0:
            return out
        centers, coefs = self._centers[:n], self._coefs[:, :n]
        block = max(1, _BLOCK_ELEMENTS // n)
        for start in range(0, x.shape[0], block):
            xb = x[start : start + block]
            if self._lab:
                sqnorm_x = (xb * xb).sum(dim=1, keepdim=True)
                sqdist = torch.addmm(self._sqnorms[None, :n], xb, centers.T, alpha=-2.0).add_(sqnorm_x).clamp_(min=0.0)
                h = self.kernel_size_factor * sqdist.mean(dim=1, keepdim=True).sqrt()
                identity = h == 0.0
                scale = torch.where(
                    identity, torch.zeros_like(h), -0.5 / torch.where(identity, torch.ones_like(h), h * h)
                )
                kernel = torch.where(identity, (sqdist == 0.0).to(self.dtype), torch.exp(sqdist * scale))
            elif _h_limit(self._h):
                kernel = (xb[:, None, :] == centers[None, :, :]).all(dim=2).to(self.dtype)
            else:
                sqnorm_x = (xb * xb).sum(dim=1, keepdim=True)
                sqdist = torch.addmm(self._sqnorms[None, :n], xb, centers.T, alpha=-2.0).add_(sqnorm_x)
                kernel = torch.exp(sqdist.mul_(-0.5 / (self._h * self._h)))
            out[start : start + block] = (kernel @ coefs.T).double().cpu().numpy()
        return out

    def q_of(self, state: Any) -> np.ndarray:
        """Q(x, .) of one state, (n_actions,) float64; kept so that ``act`` / ``update`` on it reuse the sum."""
        x = self._as_state(state)
        return self._evaluate(x).q.copy()

    def act(self, state: Any) -> int:
        """The action for ``state``: greedy on Q (ties by ``tie_breaking``), epsilon-greedy when ``epsilon_`` > 0."""
        x = self._as_state(state)
        if self._dim is None:
            self._dim = x.shape[0]
        q = self._evaluate(x).q
        if self._epsilon > 0.0 and self._rng.random() < self._epsilon:
            return int(self._rng.integers(self.n_actions))
        if self.tie_breaking == "random":
            best = np.flatnonzero(q == q.max())
            return int(best[self._rng.integers(best.size)]) if best.size > 1 else int(best[0])
        return int(q.argmax())

    # --------------------------------------------------------------- learning
    def update(self, state: Any, action: int, reward: float) -> float:
        """Learn one single-step trial (eq. (3)): e_TD = r - Q_a(x); returns e_TD.

        The state becomes a centre whose coefficient for ``action`` is eta * e_TD (or, with quantization, that
        amount is added to the nearest centre within the quantization distance).
        """
        if self.in_trial:
            raise ValueError("a multi-step trial is in progress: finish it with learn_step(..., terminal=True)")
        x = self._as_state(state)
        action = self._check_action(action)
        reward = self._check_reward(reward)
        evaluation = self._evaluate(x)
        td_error = reward - float(evaluation.q[action])
        if self._first_error_pending:
            td_error = 0.0
            self._first_error_pending = False
        self._commit(x, action, self.step_size * td_error, evaluation)
        self._trial_learned()
        return td_error

    def learn_step(
        self,
        state: Any,
        action: int,
        reward: float,
        *,
        next_state: Any = None,
        terminal: bool,
    ) -> float:
        """One step of a multi-step trial (eq. (2)); returns its TD error.

        ``reward`` is r(t+1), received after ``action`` in ``state``. When ``terminal`` is False the TD error
        bootstraps on gamma * max_a Q(next_state, a); when True the trial ends (next_state, if given, is then
        the state the trial was truncated at and is bootstrapped on too; omit it for a true terminal state).
        Values come from the decoder as it was when the trial began; the trial's states enter the dictionary
        when it ends, with coefficients eta * sum_{t>=k} lambda^(t-k) e_TD(t).
        """
        x, action, reward, x_next = self._check_step(state, action, reward, next_state, terminal)
        if self._dim is None:
            self._dim = x.shape[0]
        # x first: after act(x) its kernel sum is cached; x_next's stays cached for the next step's act.
        value = float(self._evaluate(x).q[action])
        bootstrap = 0.0
        if x_next is not None:
            bootstrap = self.discount * float(np.max(self._evaluate(x_next).q))
        td_error = reward + bootstrap - value
        if self._first_error_pending:
            td_error = 0.0
            self._first_error_pending = False
        self._pending_states.append(x)
        self._pending_actions.append(action)
        self._pending_coefs.append(0.0)
        # Eligibility lambda^(t-k) of every earlier state k of this trial (eq. (2)).
        trace = 1.0
        for k in range(len(self._pending_coefs) - 1, -1, -1):
            self._pending_coefs[k] += self.step_size * trace * td_error
            trace *= self.trace_decay
            if trace == 0.0:
                break
        if terminal:
            states, actions, coefs = self._pending_states, self._pending_actions, self._pending_coefs
            self._pending_states, self._pending_actions, self._pending_coefs = [], [], []
            for xk, ak, ck in zip(states, actions, coefs, strict=True):
                self._commit(xk, ak, ck, None)
            self._trial_learned()
        return td_error

    def fit_trial(
        self,
        states: Any,
        actions: Sequence[int] | np.ndarray,
        rewards: Sequence[float] | np.ndarray,
        *,
        final_state: Any = None,
    ) -> np.ndarray:
        """Learn a whole multi-step trial at once (eq. (2)); returns its TD errors, one per step.

        ``states[t]`` is x(t+1)'s predecessor: the state where ``actions[t]`` was taken and ``rewards[t]`` was
        received. The step after the last is terminal unless ``final_state`` (a truncated trial's last state)
        is given. Gives the same result as ``learn_step`` called step by step.
        """
        if self.in_trial:
            raise ValueError("a multi-step trial is in progress: finish it with learn_step(..., terminal=True)")
        x = self._as_states(states)
        m = x.shape[0]
        if m == 0:
            raise ValueError("states is empty: a trial has at least one step")
        actions_list = list(actions)
        rewards_list = list(rewards)
        if len(actions_list) != m or len(rewards_list) != m:
            raise ValueError(
                f"a trial needs one action and one reward per state: {m} states, "
                f"{len(actions_list)} actions, {len(rewards_list)} rewards"
            )
        acts = [self._check_action(a, name=f"actions[{t}]") for t, a in enumerate(actions_list)]
        rews = np.array([self._check_reward(r, name=f"rewards[{t}]") for t, r in enumerate(rewards_list)])
        x_final = self._as_state(final_state, name="final_state") if final_state is not None else None
        if x_final is not None and x_final.shape[0] != x.shape[1]:
            raise ValueError(f"final_state has dimension {x_final.shape[0]}, states have {x.shape[1]}")
        if self._dim is None:
            self._dim = x.shape[1]
        # One batch evaluation with the value function from before the trial (eq. (1)).
        q = self.q_values(x if x_final is None else np.concatenate([x, x_final[None, :]]))
        q_next = np.zeros(m)
        q_next[: m - 1] = q[1:m].max(axis=1)
        if x_final is not None:
            q_next[m - 1] = q[m].max()
        td_errors = rews + self.discount * q_next - q[np.arange(m), acts]
        if self._first_error_pending:
            td_errors[0] = 0.0
            self._first_error_pending = False
        # Coefficient of state k: eta * sum_{t>=k} lambda^(t-k) e(t), by the recursion G_k = e_k + lambda G_{k+1}.
        returns = np.zeros(m)
        running = 0.0
        for t in range(m - 1, -1, -1):
            running = td_errors[t] + self.trace_decay * running
            returns[t] = running
        self._cache = None
        for t in range(m):
            self._commit(x[t], acts[t], self.step_size * float(returns[t]), None)
        self._trial_learned()
        return td_errors

    def _commit(self, x: np.ndarray, action: int, amount: float, evaluation: _Evaluation | None) -> None:
        """Add ``amount`` to unit ``action`` at state ``x`` (a new centre, or the nearest one under quantization)."""
        _check_amount(amount, self.step_size)
        if self._dim is None:
            self._dim = x.shape[0]
        merged = False
        if self.quantization > 0.0 and self._n > 0:
            if evaluation is None or not _same_state(evaluation.state, x):
                xt = self._tensor(x)
                centers, sqnorms, _ = self._dictionary()
                sqdist = torch.addmv(sqnorms, centers, xt, alpha=-2.0)
                sqdist.add_(torch.dot(xt, xt))
                value, index = torch.min(sqdist, dim=0)
                nearest, nearest_sqdist = int(index), max(float(value), 0.0)
            else:
                nearest, nearest_sqdist = evaluation.nearest, evaluation.nearest_sqdist
            if nearest_sqdist <= self.quantization * self.quantization:
                if self._coefs_np is not None:
                    self._coefs_np[action, nearest] += amount
                else:
                    self._coefs[action, nearest] += amount
                merged = True
        if not merged:
            self._append(x, action, amount)
        self._observe(x)
        self._cache = None

    def _append(self, x: np.ndarray, action: int, amount: float) -> None:
        n = self._n
        if n == self._centers.shape[0]:
            self._grow(max(64, 2 * n))
        if self._centers_np is not None:
            self._centers_np[n] = x
            stored = self._centers_np[n]  # in the buffer's dtype, so ||c||^2 is that of the stored centre
            self._sqnorms_np[n] = stored @ stored
            self._coefs_np[:, n] = 0.0
            self._coefs_np[action, n] = amount
        else:
            xt = self._tensor(x)
            self._centers[n] = xt
            self._sqnorms[n] = torch.dot(xt, xt)
            self._coefs[:, n] = 0.0
            self._coefs[action, n] = amount
        self._n = n + 1

    def _grow(self, capacity: int) -> None:
        """Double the buffers: amortised O(d) per appended centre."""
        d = self._dim
        centers = torch.empty((capacity, d), dtype=self.dtype, device=self.device)
        sqnorms = torch.empty(capacity, dtype=self.dtype, device=self.device)
        coefs = torch.empty((self.n_actions, capacity), dtype=self.dtype, device=self.device)
        n = self._n
        if n:
            centers[:n] = self._centers[:n]
            sqnorms[:n] = self._sqnorms[:n]
            coefs[:, :n] = self._coefs[:, :n]
        self._centers, self._sqnorms, self._coefs = centers, sqnorms, coefs
        self._views()

    def _observe(self, value: np.ndarray) -> None:
        """Welford update of the state statistics, then the paper's adaptive kernel size (module docstring)."""
        self._n_states += 1
        if self._n_states == 1:
            self._state_mean = value.copy()
            self._state_m2 = 0.0
        else:
            delta = value - self._state_mean
            self._state_mean = self._state_mean + delta / self._n_states
            self._state_m2 += float(delta @ (value - self._state_mean))
        if self._lab:
            if not math.isnan(self._h):
                self._kernel_sizes.append(self._h)  # the size this state was decoded with
            return
        if self.kernel_size != "adaptive" or self._n_states < 2:
            return
        # mean over pairs of ||x_i - x_j||^2 = n * M2 / (n (n-1) / 2) = 2 M2 / (n - 1).
        mean_distance = math.sqrt(max(2.0 * self._state_m2 / (self._n_states - 1), 0.0))
        if mean_distance == 0.0 and not self._kernel_sizes:
            return  # every state so far identical: no distance to estimate a size from yet
        h = (self._kernel_size_sum + mean_distance) / (len(self._kernel_sizes) + 1)
        self._kernel_sizes.append(h)
        self._kernel_size_sum += h
        self._h = h

    # ----------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume with identical results (hyperparameters, dictionary, statistics, rng)."""
        if self.in_trial:
            raise ValueError("cannot checkpoint in the middle of a multi-step trial: finish the trial first")
        n = self._n
        return {
            "format_version": _FORMAT_VERSION,
            "hyperparameters": self.get_params(),
            "dim": self._dim,
            "centers": self._centers[:n].cpu().clone(),
            "coefficients": self._coefs[:, :n].cpu().clone(),
            # Kept, not recomputed on load: a different summation order would change the last bit.
            "sqnorms": self._sqnorms[:n].cpu().clone(),
            "n_states": self._n_states,
            "state_mean": torch.from_numpy(np.asarray(self._state_mean, dtype=np.float64).copy()),
            "state_m2": self._state_m2,
            "kernel_sizes": list(self._kernel_sizes),
            "kernel_size_sum": self._kernel_size_sum,
            "h": self._h,
            "first_error_pending": self._first_error_pending,
            "rng_state": rng_state_to_strings(self._rng.bit_generator.state),
            "epsilon_current": self._epsilon,
            "n_trials_learned": self._n_trials,
        }

    def load_state_dict(self, state: dict[str, Any]) -> QKTD:
        """Restore a ``state_dict``; hyperparameters must match this decoder's. Returns self."""
        try:
            if state["format_version"] != _FORMAT_VERSION:
                raise ValueError(f"checkpoint format {state['format_version']} is not {_FORMAT_VERSION}")
            params = dict(state["hyperparameters"])
            mine = self.get_params()
            differing = sorted(
                k for k in mine if k not in ("dtype", "device") and params.get(k, _OPTION_DEFAULTS.get(k)) != mine[k]
            )
            if differing:
                raise ValueError(f"checkpoint hyperparameters differ from this decoder's: {', '.join(differing)}")
            centers = torch.as_tensor(state["centers"])
            coefs = torch.as_tensor(state["coefficients"])
            dim = state["dim"]
            n = centers.shape[0]
            if coefs.shape != (self.n_actions, n) or (n and centers.shape[1] != dim):
                raise ValueError(
                    f"checkpoint arrays have inconsistent shapes {tuple(centers.shape)}, {tuple(coefs.shape)}"
                )
            rng = np.random.Generator(np.random.PCG64())
            rng.bit_generator.state = rng_state_from_strings(state["rng_state"])
        except KeyError as error:
            raise ValueError(f"checkpoint lacks the entry {error}") from None
        self._reset()
        self._dim = dim
        if dim is not None:
            self._centers = torch.empty((0, dim), dtype=self.dtype, device=self.device)
            self._grow(max(64, 2 * n))  # room to go on learning without an immediate copy
            self._centers[:n] = centers.to(device=self.device, dtype=self.dtype)
            self._sqnorms[:n] = torch.as_tensor(state["sqnorms"]).to(device=self.device, dtype=self.dtype)
            self._coefs[:, :n] = coefs.to(device=self.device, dtype=self.dtype)
        self._n = n
        self._n_states = int(state["n_states"])
        self._state_mean = torch.as_tensor(state["state_mean"]).double().numpy().copy()
        self._state_m2 = float(state["state_m2"])
        self._kernel_sizes = [float(h) for h in state["kernel_sizes"]]
        self._kernel_size_sum = float(state["kernel_size_sum"])
        self._h = float(state["h"])
        self._first_error_pending = bool(state["first_error_pending"])
        self._epsilon = float(state.get("epsilon_current", self.epsilon))
        self._n_trials = int(state.get("n_trials_learned", 0))
        self._rng = rng
        return self

    def save(self, path: str | PathLike[str]) -> None:
        """Write a checkpoint (torch's format) to ``path``."""
        torch.save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | PathLike[str], *, device: str | torch.device | None = None) -> QKTD:
        """A decoder restored from a checkpoint written by ``save``."""
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise ValueError(f"checkpoint {path} does not exist") from None
        except Exception as error:  # torch raises many types for a corrupt file
            raise ValueError(f"checkpoint {path} could not be read: {error}") from None
        params = dict(state["hyperparameters"])
        params["dtype"] = getattr(torch, params["dtype"])
        if device is not None:
            params["device"] = device
        return cls(**params).load_state_dict(state)

    def get_params(self) -> dict[str, Any]:
        """The hyperparameters, as keyword arguments of the constructor (``dtype`` and ``device`` by name)."""
        return {
            "n_actions": self.n_actions,
            "step_size": self.step_size,
            "discount": self.discount,
            "trace_decay": self.trace_decay,
            "kernel_size": self.kernel_size,
            "quantization": self.quantization,
            "epsilon": self.epsilon,
            "seed": self.seed,
            "dtype": str(self.dtype).removeprefix("torch."),
            "device": str(self.device),
            "kernel_size_rule": self.kernel_size_rule,
            "kernel_size_factor": self.kernel_size_factor,
            "tie_breaking": self.tie_breaking,
            "epsilon_decay": self.epsilon_decay,
            "epsilon_decay_every": self.epsilon_decay_every,
            "normalization": self.normalization,
        }

    def set_params(self, **params: Any) -> QKTD:
        """Change hyperparameters, checked as the constructor checks them (same messages); returns self.

        Before the decoder has learned from any state, any hyperparameter may change and the decoder is as if built
        with the new ones (the exploration generator restarts from ``seed``). Once it has learned, only those read
        afresh at every step may change (``step_size``, ``discount``, ``trace_decay``, ``quantization``,
        ``epsilon``; they apply from the next call); the others shape the learned state (``n_actions``,
        ``kernel_size``, ``seed``, ``dtype``, ``device``) and raise ValueError: build a new decoder instead. Never in
        the middle of a multi-step trial.
        """
        current = self.get_params()
        unknown = sorted(set(params) - set(current))
        if unknown:
            raise ValueError(f"unknown hyperparameter(s) {unknown}; expected some of {sorted(current)}")
        if self.in_trial:
            raise ValueError("cannot change hyperparameters in the middle of a multi-step trial: finish it first")
        checked = type(self)(**{**current, **params})  # the constructor's validation, and the canonical forms
        names = sorted(params)
        if self._n_states > 0:
            fixed = [n for n in names if n not in _STEP_PARAMS and getattr(checked, n) != getattr(self, n)]
            if fixed:
                raise ValueError(
                    f"cannot change {', '.join(fixed)} once the decoder has learned: build a new QKTD instead"
                )
        for name in names:
            setattr(self, name, getattr(checked, name))
        if self._n_states == 0:
            self._reset()
        self._cache = None
        return self


# ------------------------------------------------------------------ helpers
_STEP_PARAMS = frozenset({"step_size", "discount", "trace_decay", "quantization", "epsilon"})
"""Hyperparameters read afresh at every step: ``set_params`` may change them once the decoder has learned."""


_OPTION_DEFAULTS: dict[str, Any] = {
    "kernel_size_rule": "paper",
    "kernel_size_factor": 0.3,
    "tie_breaking": "lowest",
    "epsilon_decay": 1.0,
    "epsilon_decay_every": 0,
    "normalization": "none",
}
"""The lab-protocol options' defaults (a checkpoint written before they existed was made with these)."""


def _minmax(states: np.ndarray) -> np.ndarray:
    """Each row to [-1, 1]: 2 (x - min x) / (max x - min x) - 1, the lab's ns_amp * x + ns_off; constant rows -> 0."""
    low = states.min(axis=1, keepdims=True)
    high = states.max(axis=1, keepdims=True)
    span = high - low
    constant = span == 0.0
    amplitude = 2.0 / np.where(constant, 1.0, span)
    return np.where(constant, 0.0, amplitude * (states - low) - 1.0)
