"""The attribution's inputs: what it reads of a session (``Session``, ``session_arrays``), the checks of its arrays
and settings, its result for a session (``SessionAttribution``), and the constants the model and its consumers share
(``TIME_CONSTANT_TRIALS``, ``DENSE_MAX_UNITS``).

Pure numpy; knows nothing of Rerun or of the loop's internals (a ``Session`` is read through its ``trials``
records).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from app.analysis.attribution.verdict import FORMS, TrialAttribution
from checks import check_choice, check_int, check_real


class Trial(Protocol):
    """What the attribution reads of one trial (``app.experiment.records.TrialRecord`` has it)."""

    trial: int
    target: int
    success: bool

    @property
    def state(self) -> Any: ...


class Session(Protocol):
    """What the attribution reads of a session: its trials, in order."""

    @property
    def trials(self) -> Sequence[Trial]: ...


TIME_CONSTANT_TRIALS = 30.0
"""tau of the time weights exp(-|t' - t| / tau): the scale of the co-adaptation model a(t) = a_base (1 - exp(-t/50))
of [simulation anchors] in docs/references.md."""
DENSE_MAX_UNITS = 256
"""Widest state modelled with a full pooled covariance (d x d, Ledoit-Wolf). Wider states (many units: its
O(d^2) memory and O(d^3) factorisation per failure would not be bounded) use the diagonal model: per-unit pooled
within-target variances, shrunk toward their mean by the diagonal form of the same Ledoit-Wolf estimate (memory
O(d) besides the reference states, O(n d) per failure)."""


def as_states(states: Any, name: str = "states") -> np.ndarray:
    array = np.asarray(states, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] == 0:
        raise ValueError(f"{name} must be an (n, d) array with d >= 1, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contain NaN or infinite values")
    return array


def as_targets(targets: Any, n: int, name: str = "targets") -> np.ndarray:
    array = np.asarray(targets)
    if array.shape != (n,):
        raise ValueError(f"{name} must have one entry per state ({n}), got shape {array.shape}")
    if array.size and (not np.issubdtype(array.dtype, np.integer) or array.min() < 0):
        raise ValueError(f"{name} must be target indices (integers >= 0), got {array[:5]!r}...")
    return array.astype(np.int64)


def as_success(success: Any, n: int) -> np.ndarray:
    array = np.asarray(success)
    if array.shape != (n,):
        raise ValueError(f"success must have one entry per state ({n}), got shape {array.shape}")
    if array.dtype != bool and not np.isin(array, (0, 1)).all():
        raise ValueError("success must be booleans (or 0/1)")
    return array.astype(bool)


def check_form(form: str) -> str:
    return check_choice("form", form, FORMS)


def check_positive(name: str, value: float) -> float:
    return check_real(name, value, low=0.0, low_open=True)


def check_min_states(value: int) -> int:
    return check_int("min_states_per_target", value, low=2)


def session_inputs(
    states: Any, targets: Any, success: Any, form: str, trials: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, np.ndarray]:
    """A session's arrays checked: (states (n, d), targets (n,), success (n,), form, trial numbers (n,), 1..n by
    default)."""
    x = as_states(states)
    y = as_targets(targets, len(x))
    ok = as_success(success, len(x))
    numbers = np.arange(1, len(x) + 1) if trials is None else np.asarray(trials, dtype=np.int64)
    if numbers.shape != (len(x),):
        raise ValueError(f"trials must have one entry per state ({len(x)}), got shape {numbers.shape}")
    return x, y, ok, check_form(form), numbers


@dataclass(frozen=True, eq=False)
class SessionAttribution:
    """Both forms of the attribution of one session's failed trials, keyed by trial number."""

    trials: np.ndarray
    """(n,) trial numbers of the session, in order."""
    hindsight: dict[int, TrialAttribution]
    causal: dict[int, TrialAttribution]

    def of(self, form: str) -> dict[int, TrialAttribution]:
        return self.hindsight if check_form(form) == "hindsight" else self.causal

    def cells(self, trial: int) -> tuple[str, str]:
        """The metrics table's (``attribution``, ``attribution_causal``) cells: "" on a successful trial."""
        hindsight, causal = self.hindsight.get(trial), self.causal.get(trial)
        return (hindsight.attribution if hindsight else "", causal.attribution if causal else "")

    def labels(self, form: str) -> list[str]:
        """Per trial of the session: "user", "decoder", or "" (successful)."""
        chosen = self.of(form)
        return [chosen[t].attribution if t in chosen else "" for t in self.trials.tolist()]

    def p_user(self, form: str) -> np.ndarray:
        """(n,) per trial: p_user of failed trials, NaN on successful ones."""
        chosen = self.of(form)
        return np.array([chosen[t].p_user if t in chosen else math.nan for t in self.trials.tolist()])

    def counts(self, form: str) -> tuple[int, int]:
        """(user failures, decoder failures)."""
        chosen = self.of(form).values()
        users = sum(a.is_user for a in chosen)
        return users, len(chosen) - users


def session_arrays(session: Session) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(states (n, d), targets (n,), success (n,), trial numbers (n,)) of a ``Session``; the state of
    a multi-step trial is its first (the one Fig. 3 draws)."""
    records = session.trials
    if not records:
        raise ValueError("the session has no trials")
    return (
        np.stack([np.asarray(r.state, dtype=np.float64) for r in records]),
        np.array([r.target for r in records], dtype=np.int64),
        np.array([r.success for r in records], dtype=bool),
        np.array([r.trial for r in records], dtype=np.int64),
    )
