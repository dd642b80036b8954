"""The decoder interface every decoder of the closed loop implements, and what the online decoders share.

A decoder maps a neural state x (a 1-D vector of firing rates) to one of ``n_actions`` discrete actions and
learns from the outcome. The loop, the replay, the analysis and the studies use only this interface:

- ``act(state)``: the action for a state (greedy on Q, epsilon-greedy where the decoder explores);
- ``q_of(state)``: Q(x, .) of one state, (n_actions,) float64; ``q_values(states)``: of a batch (n, d) -> (n, A),
  side-effect free (the Section III analysis evaluates it on pre-images x_hat);
- ``update(state, action, reward)``: learn a single-step trial, returns its TD error;
  ``learn_step(state, action, reward, *, next_state, terminal)``: one step of a multi-step trial;
- ``get_params()`` / ``set_params(**params)``: the constructor's keyword arguments;
- ``state_dict()`` / ``load_state_dict(state)`` / ``save(path)`` / ``load(path)``: checkpoints, bit for bit;
- ``n_features`` (d, None before the first state), ``in_trial``, ``n_states_seen``;
- seedable: every random draw comes from a generator seeded by the ``seed`` parameter.

What a decoder has beyond that is optional and says so: ``n_centers`` (a kernel decoder's dictionary size; None
for a decoder without one), ``kernel_size_`` (NaN without a kernel). ``reinforcement`` is False for a decoder
that learns from the true target instead of the reward (the supervised reference): its ``update`` and
``learn_step`` then need ``target=``, and its "TD error" is NaN. ``name`` is the registry's name and ``label``
what outputs call it.

``OnlineDecoder`` holds what the decoders of ``decoder.linear``, ``decoder.mlp`` and ``decoder.supervised`` share:
validation of their inputs (a bad input is refused with a one-line ``ValueError`` before any state changes),
the epsilon-greedy draw from a seeded PCG64 generator and the checkpoint files.
"""

from __future__ import annotations

import abc
import math
from os import PathLike
from typing import Any, ClassVar

import numpy as np
import torch

from decoder.params import Param

__all__ = ["Decoder", "OnlineDecoder", "RunningMoments"]

CHECKPOINT_FORMAT = 1


class Decoder(abc.ABC):
    """The interface of every decoder (module docstring)."""

    name: ClassVar[str] = ""
    """Registry name ("qktd", "linear", "mlp", "supervised")."""
    label: ClassVar[str] = ""
    """What outputs call the decoder (CLI lines, tables, recordings): its declaration's (``decoder.specs``)."""
    hyperparameters: ClassVar[tuple[Param, ...]] = ()
    """The declaration of every constructor keyword but ``n_actions`` (``decoder.params.Param``): the flags,
    grid keys and constructor checks all read it."""
    reinforcement: ClassVar[bool] = True
    """False for a decoder that learns from the true target (not a reinforcement learner)."""

    n_actions: int

    # The checks every decoder makes of what it is told, before any state changes.
    def _check_action(self, action: Any, *, name: str = "action") -> int:
        if isinstance(action, bool) or not isinstance(action, int | np.integer):
            raise ValueError(f"{name} must be an integer in [0, {self.n_actions}), got {action!r}")
        if not 0 <= int(action) < self.n_actions:
            raise ValueError(f"{name} {int(action)} is out of range [0, {self.n_actions})")
        return int(action)

    @staticmethod
    def _check_reward(reward: Any, *, name: str = "reward") -> float:
        if isinstance(reward, bool):
            raise ValueError(f"{name} must be a finite number, got {reward!r}")
        try:
            value = float(reward)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a finite number, got {reward!r}") from None
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        return value

    def _as_state(self, state: Any, *, name: str = "state") -> np.ndarray:
        """One state, checked (and normalized) as the decoder takes it; a clear ``ValueError`` otherwise."""
        raise NotImplementedError

    def _check_step(self, state: Any, action: Any, reward: Any, next_state: Any, terminal: Any):
        """The validated (x, action, reward, x_next or None) of a ``learn_step``, before any state changes
        (``_as_state``: the decoder's own check of one state)."""
        x = self._as_state(state)
        action = self._check_action(action)
        reward = self._check_reward(reward)
        if not isinstance(terminal, bool | np.bool_):
            raise ValueError(f"terminal must be a bool, got {terminal!r}")
        if next_state is None and not terminal:
            raise ValueError("next_state is required unless terminal=True")
        x_next = self._as_state(next_state, name="next_state") if next_state is not None else None
        if x_next is not None and x_next.shape != x.shape:
            raise ValueError(f"next_state has dimension {x_next.shape[0]}, state has {x.shape[0]}")
        return x, action, reward, x_next

    # ------------------------------------------------------------ required
    @property
    @abc.abstractmethod
    def n_features(self) -> int | None:
        """Dimension d of the states, fixed by the first state seen (None before)."""

    @property
    @abc.abstractmethod
    def in_trial(self) -> bool:
        """True while a multi-step trial is being learned step by step."""

    @property
    @abc.abstractmethod
    def n_states_seen(self) -> int:
        """Number of states the decoder has learned from."""

    @abc.abstractmethod
    def act(self, state: Any) -> int: ...

    @abc.abstractmethod
    def q_of(self, state: Any) -> np.ndarray: ...

    @abc.abstractmethod
    def q_values(self, states: Any) -> np.ndarray: ...

    @abc.abstractmethod
    def update(self, state: Any, action: int, reward: float) -> float: ...

    @abc.abstractmethod
    def learn_step(self, state: Any, action: int, reward: float, *, next_state: Any = None, terminal: bool) -> float:
        """One step of a multi-step trial; returns its TD error."""

    @abc.abstractmethod
    def get_params(self) -> dict[str, Any]: ...

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]: ...

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> Decoder: ...

    # ------------------------------------------------------------ optional
    @property
    def n_centers(self) -> int | None:
        """Dictionary size of a kernel decoder; None for a decoder without centres."""
        return None

    @property
    def kernel_size_(self) -> float:
        """Kernel size of a kernel decoder; NaN for a decoder without a kernel."""
        return math.nan

    def set_params(self, **params: Any) -> Decoder:
        """Change hyperparameters of a decoder that has not learned yet (validated as the constructor does).

        Refused once the decoder has learned from a state: its learned values were made under the old
        hyperparameters, and silently re-learning would lose them (make a new decoder instead). Returns self.
        """
        if self.n_states_seen > 0:
            raise ValueError(
                f"set_params on a decoder that has learned from {self.n_states_seen} states: make a new decoder"
            )
        unknown = sorted(set(params) - set(self.get_params()))
        if unknown:
            raise ValueError(f"{type(self).__name__} has no parameter {', '.join(unknown)}")
        merged = {**self.get_params(), **params}
        if isinstance(merged.get("dtype"), str):
            merged["dtype"] = getattr(torch, merged["dtype"])
        fresh = type(self)(**merged)
        self.__dict__.clear()
        self.__dict__.update(fresh.__dict__)
        return self

    def status(self) -> str:
        """What the decoder has, in a few words, for summary lines (e.g. "12 centres, kernel size 8.3")."""
        parts = []
        if self.n_centers is not None:
            parts.append(f"{self.n_centers} centres")
        if not math.isnan(self.kernel_size_):
            parts.append(f"kernel size {self.kernel_size_:.3g}")
        if not parts:
            parts.append(f"{self.n_states_seen} states learned from")
        if not self.reinforcement:
            parts.append("not a reinforcement learner")
        return f"{self.label}: {', '.join(parts)}"


# ---------------------------------------------------------------- validation
def check_real(
    name: str, value: Any, *, low: float | None = None, high: float | None = None, low_open: bool = False
) -> float:
    """A finite float in [low, high] (low excluded with ``low_open``), or a one-line ValueError."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if low is not None and (value < low or (low_open and value == low)):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low:g}, got {value:g}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be <= {high:g}, got {value:g}")
    return value


def check_int(name: str, value: Any, *, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    return int(value)


def check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_device(device: Any) -> torch.device:
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"device {device!r} is not a torch device: {error}") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} was asked for, but torch sees no CUDA device here")
    return resolved


def as_float_array(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        return np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers, got {type(value).__name__}") from None


def rng_state_to_strings(state: dict[str, Any]) -> dict[str, Any]:
    """PCG64's 128-bit integers as strings, so that a checkpoint loads with torch.load(weights_only=True)."""
    inner = state["state"]
    return {
        "bit_generator": state["bit_generator"],
        "state": str(inner["state"]),
        "inc": str(inner["inc"]),
        "has_uint32": int(state["has_uint32"]),
        "uinteger": int(state["uinteger"]),
    }


def rng_state_from_strings(state: dict[str, Any]) -> dict[str, Any]:
    return {
        "bit_generator": state["bit_generator"],
        "state": {"state": int(state["state"]), "inc": int(state["inc"])},
        "has_uint32": int(state["has_uint32"]),
        "uinteger": int(state["uinteger"]),
    }


class RunningMoments:
    """Welford's running mean and sum of squared deviations per unit (the states' z-score normalization).

    ``scale()`` is the standard deviation per unit over the states added, 1 where it is undefined (fewer than
    two states) or zero, so that z = (x - mean) / scale is always finite; before any state, mean 0 and scale 1.
    """

    def __init__(self) -> None:
        self.count = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None

    def add(self, x: np.ndarray) -> None:
        self.count += 1
        if self.mean is None:
            self.mean = x.copy()
            self.m2 = np.zeros_like(x)
            return
        delta = x - self.mean
        self.mean = self.mean + delta / self.count
        self.m2 = self.m2 + delta * (x - self.mean)

    def scale(self, d: int) -> np.ndarray:
        if self.count < 2 or self.m2 is None:
            return np.ones(d)
        sd = np.sqrt(self.m2 / self.count)
        return np.where(sd > 0.0, sd, 1.0)

    def center(self, d: int) -> np.ndarray:
        return np.zeros(d) if self.mean is None else self.mean

    def state(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "mean": None if self.mean is None else torch.from_numpy(self.mean.copy()),
            "m2": None if self.m2 is None else torch.from_numpy(self.m2.copy()),
        }

    def load(self, state: dict[str, Any]) -> None:
        self.count = int(state["count"])
        self.mean = None if state["mean"] is None else torch.as_tensor(state["mean"]).double().numpy().copy()
        self.m2 = None if state["m2"] is None else torch.as_tensor(state["m2"]).double().numpy().copy()


def as_state_batch(states: Any, dim: int | None, name: str = "states") -> np.ndarray:
    """``states`` as a checked (n, d) float array: one state (d,) of a decoder of dimension ``dim`` becomes (1, d);
    a clear ``ValueError`` names a wrong shape, a dimension other than ``dim`` (None: any) or NaN / inf."""
    array = as_float_array(states, name)
    if array.ndim == 1 and dim is not None and array.shape[0] == dim:
        array = array[None, :]
    if array.ndim != 2:
        raise ValueError(f"{name} must be a (n, d) array, got shape {array.shape}")
    if dim is not None and array.shape[1] != dim:
        raise ValueError(f"{name} have dimension {array.shape[1]}, the decoder's states have {dim}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contain NaN or infinite values")
    return array


class OnlineDecoder(Decoder):
    """What the non-kernel decoders share: validated inputs, epsilon-greedy acts, checkpoints.

    A subclass sets ``self._dim`` (None until the first state), ``self._rng`` (``_new_rng(seed)``) and
    ``self.epsilon`` in its constructor, keeps ``self._traces`` (None between trials) and ``self._n_states`` (states
    learned from), and implements ``_q(x)`` (one validated state), ``q_values``, ``_learned_state`` /
    ``_load_learned_state`` (what it has learned, as tensors and plain values).
    """

    epsilon: float = 0.0
    seed: int | None = None
    _dim: int | None = None
    _rng: np.random.Generator
    _traces: Any = None
    _n_states: int = 0

    @staticmethod
    def _new_rng(seed: int | None) -> np.random.Generator:
        return np.random.Generator(np.random.PCG64(seed))

    @property
    def n_features(self) -> int | None:
        return self._dim

    @property
    def in_trial(self) -> bool:
        return self._traces is not None

    @property
    def n_states_seen(self) -> int:
        return self._n_states

    # ------------------------------------------------------------- validation
    def _as_state(self, state: Any, *, name: str = "state") -> np.ndarray:
        array = as_float_array(state, name)
        if array.ndim != 1:
            raise ValueError(f"{name} must be a 1-D vector, got shape {array.shape}")
        if array.shape[0] == 0:
            raise ValueError(f"{name} is empty")
        if self._dim is not None and array.shape[0] != self._dim:
            raise ValueError(f"{name} has dimension {array.shape[0]}, the decoder's states have {self._dim}")
        if not np.isfinite(array).all():
            raise ValueError(f"{name} contains NaN or infinite values")
        return array

    def _as_states(self, states: Any, *, name: str = "states") -> np.ndarray:
        return as_state_batch(states, self._dim, name)

    # ------------------------------------------------------------- acting
    @abc.abstractmethod
    def _q(self, x: np.ndarray) -> np.ndarray:
        """Q(x, .) of one validated state, (n_actions,) float64."""

    def q_of(self, state: Any) -> np.ndarray:
        return self._q(self._as_state(state)).copy()

    def act(self, state: Any) -> int:
        """Greedy on Q (ties to the lowest action index); epsilon-greedy when epsilon > 0."""
        x = self._as_state(state)
        if self._dim is None:
            self._dim = x.shape[0]
        q = self._q(x)
        if self.epsilon > 0.0 and self._rng.random() < self.epsilon:
            return int(self._rng.integers(self.n_actions))
        return int(np.argmax(q))

    # ------------------------------------------------------------- checkpoints
    @abc.abstractmethod
    def _learned_state(self) -> dict[str, Any]: ...

    @abc.abstractmethod
    def _load_learned_state(self, state: dict[str, Any]) -> None: ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume with identical results (hyperparameters, learned values, rng)."""
        if self.in_trial:
            raise ValueError("cannot checkpoint in the middle of a multi-step trial: finish the trial first")
        return {
            "format_version": CHECKPOINT_FORMAT,
            "decoder": self.name,
            "hyperparameters": self.get_params(),
            "dim": self._dim,
            "rng_state": rng_state_to_strings(self._rng.bit_generator.state),
            "learned": self._learned_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> OnlineDecoder:
        """Restore a ``state_dict`` of the same decoder with the same hyperparameters. Returns self.

        Everything is checked before anything is changed: a bad checkpoint leaves the decoder as it was.
        """
        try:
            if state["format_version"] != CHECKPOINT_FORMAT:
                raise ValueError(f"checkpoint format {state['format_version']} is not {CHECKPOINT_FORMAT}")
            if state["decoder"] != self.name:
                raise ValueError(f"the checkpoint is of a {state['decoder']!r} decoder, not {self.name!r}")
            params, mine = dict(state["hyperparameters"]), self.get_params()
            differing = sorted(k for k in mine if k != "device" and params.get(k) != mine[k])
            if differing:
                raise ValueError(f"checkpoint hyperparameters differ from this decoder's: {', '.join(differing)}")
            rng = self._new_rng(None)
            rng.bit_generator.state = rng_state_from_strings(state["rng_state"])
            dim, learned = state["dim"], state["learned"]
        except KeyError as error:
            raise ValueError(f"checkpoint lacks the entry {error}") from None
        backup = self._learned_state()
        try:
            self._load_learned_state(learned)
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            self._load_learned_state(backup)
            raise ValueError(f"checkpoint could not be restored: {error}") from None
        self._dim = None if dim is None else int(dim)
        self._rng = rng
        return self

    def save(self, path: str | PathLike[str]) -> None:
        """Write a checkpoint (torch's format) to ``path``."""
        torch.save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | PathLike[str], *, device: str | torch.device | None = None) -> OnlineDecoder:
        """A decoder restored from a checkpoint written by ``save``."""
        state = read_checkpoint(path)
        params = dict(state["hyperparameters"])
        if isinstance(params.get("dtype"), str):
            params["dtype"] = getattr(torch, params["dtype"])
        if device is not None and "device" in params:
            params["device"] = device
        return cls(**params).load_state_dict(state)


def read_checkpoint(path: str | PathLike[str]) -> dict[str, Any]:
    """A checkpoint's dict, or a one-line ValueError (missing or unreadable file)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"checkpoint {path} does not exist") from None
    except Exception as error:  # torch raises many types for a corrupt file
        raise ValueError(f"checkpoint {path} could not be read: {error}") from None
