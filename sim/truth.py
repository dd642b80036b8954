"""The simulated subject's ground truth on one trial, as a pure function of its parameters.

A :class:`TuningSnapshot` holds what :class:`sim.subject.Subject` draws a trial's state from (the latent baselines,
depths, preferred directions and active channels in force on the trial, and the co-adaptation gain of the trial);
:meth:`TuningSnapshot.mean_rates_hz` gives the noise-free rates of any intended direction from them, the rates
``Subject.sample_rates_hz`` scales by the shared gain and draws spikes from (``expected_rates_hz`` of the subject at
that gain). ``disengaged_directions`` is a quadrature grid of the directions a disengaged-but-tuned lapse is drawn
from (uniform over the arcs at least the margin from every target). Used by analyses that need the truth, e.g. the
Bayes-optimal attribution of the app's validation; nothing here draws a random number.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.subject import Subject, _free_arcs

__all__ = ["TuningSnapshot", "disengaged_directions"]


@dataclass(frozen=True, eq=False)
class TuningSnapshot:
    """The tuning in force on one trial (copies: later trials do not change it)."""

    baseline_hz: np.ndarray
    """(n,) latent baselines, Hz (drifted)."""
    depth_hz: np.ndarray
    """(n,) modulation depths at gain 1, Hz (0: untuned or silent)."""
    preferred_direction_rad: np.ndarray
    """(n,) preferred directions, rad."""
    active: np.ndarray
    """(n,) bool: channels that fire."""
    gain: float
    """The co-adaptation gain of the trial."""

    @classmethod
    def of(cls, subject: Subject, *, gain: float | None = None) -> TuningSnapshot:
        """The subject's tuning now; ``gain``: the trial's (the subject's current one changes at its feedback)."""
        return cls(
            baseline_hz=subject.baseline_hz,
            depth_hz=subject.depth_hz,
            preferred_direction_rad=subject.preferred_direction_rad,
            active=subject.active,
            gain=float(subject.gain if gain is None else gain),
        )

    def mean_rates_hz(self, directions_rad: Sequence[float | None]) -> np.ndarray:
        """(len(directions), n) noise-free rates, Hz, of each intended direction (None: the untuned baseline):
        active * max(0, baseline + gain * depth * cos(direction - preferred)), the model of ``sim.subject``."""
        rows = []
        for direction in directions_rad:
            if direction is None:
                rate = self.baseline_hz.copy()
            else:
                tuning = self.depth_hz * np.cos(float(direction) - self.preferred_direction_rad)
                rate = self.baseline_hz + self.gain * tuning
            rows.append(np.where(self.active, np.maximum(rate, 0.0), 0.0))
        return np.array(rows).reshape(len(rows), len(self.baseline_hz))


def disengaged_directions(target_angles_rad: Sequence[float], margin_rad: float, n_points: int) -> np.ndarray:
    """(n_points,) midpoints of equal pieces of the arcs at least ``margin_rad`` from every target direction: the
    midpoint rule for the uniform draw of a disengaged direction (``LapseConfig.disengaged_tuned``); empty when no
    direction is that far from every target."""
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    arcs = _free_arcs(np.asarray(target_angles_rad, dtype=np.float64), margin_rad)
    total = sum(length for _, length in arcs)
    if not arcs or total <= 0.0:
        return np.zeros(0)
    positions = (np.arange(n_points) + 0.5) / n_points * total
    out = np.empty(n_points)
    for i, position in enumerate(positions):
        for start, length in arcs:
            if position < length:
                out[i] = np.mod(start + position, 2.0 * np.pi)
                break
            position -= length
        else:
            start, length = arcs[-1]
            out[i] = np.mod(start + length, 2.0 * np.pi)
    return out
