"""Scoring the attribution against the simulator's ground truth: confusion counts, balanced accuracy, Brier score
and the expected calibration error of p_user (``AttributionScore``), and its reliability diagram.

Calibration (``expected_calibration_error``, ``reliability_figure``): p_user against the simulator's ground-truth
lapse, 10 equal-width bins; the figure is a matplotlib ``Figure`` drawn on an Agg canvas (no pyplot).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.analysis.attribution import FORMS, TrialAttribution

__all__ = ["AttributionScore", "expected_calibration_error", "reliability_figure", "score_attributions"]


@dataclass(frozen=True, eq=False)
class AttributionScore:
    """Predicted ``user`` against the ground-truth lapse, over failed trials (positive class: user)."""

    form: str
    true_user: int
    """Lapse failures called user."""
    false_decoder: int
    """Lapse failures called decoder."""
    true_decoder: int
    """Engaged failures called decoder."""
    false_user: int
    """Engaged failures called user."""
    undetermined: int
    """Failures not ``determined`` (too few references, or a posterior near 0.5)."""
    p_user: np.ndarray = field(repr=False)
    """(n_failures,) p_user of each failure scored."""
    lapse: np.ndarray = field(repr=False)
    """(n_failures,) bool, its ground truth."""

    @property
    def n_failures(self) -> int:
        return self.true_user + self.false_decoder + self.true_decoder + self.false_user

    @property
    def n_lapse_failures(self) -> int:
        return self.true_user + self.false_decoder

    @property
    def n_engaged_failures(self) -> int:
        return self.true_decoder + self.false_user

    @property
    def sensitivity(self) -> float:
        """Share of lapse failures called user (NaN when none)."""
        n = self.n_lapse_failures
        return self.true_user / n if n else math.nan

    @property
    def specificity(self) -> float:
        """Share of engaged failures called decoder (NaN when none)."""
        n = self.n_engaged_failures
        return self.true_decoder / n if n else math.nan

    @property
    def balanced_accuracy(self) -> float:
        """Mean of sensitivity and specificity (either alone when the other is undefined)."""
        values = [v for v in (self.sensitivity, self.specificity) if not math.isnan(v)]
        return float(np.mean(values)) if values else math.nan

    @property
    def brier(self) -> float:
        """Mean squared error of p_user against the lapse (0 = perfect, 0.25 = always 0.5)."""
        return float(np.mean((self.p_user - self.lapse) ** 2)) if self.p_user.size else math.nan

    @property
    def ece(self) -> float:
        """Expected calibration error of p_user against the lapse (10 bins)."""
        return expected_calibration_error(self.p_user, self.lapse)

    def __add__(self, other: AttributionScore) -> AttributionScore:
        if other.form != self.form:
            raise ValueError(f"cannot pool a {self.form} score with a {other.form} one")
        return AttributionScore(
            form=self.form,
            true_user=self.true_user + other.true_user,
            false_decoder=self.false_decoder + other.false_decoder,
            true_decoder=self.true_decoder + other.true_decoder,
            false_user=self.false_user + other.false_user,
            undetermined=self.undetermined + other.undetermined,
            p_user=np.concatenate([self.p_user, other.p_user]),
            lapse=np.concatenate([self.lapse, other.lapse]),
        )


def score_attributions(
    attributions: Iterable[TrialAttribution], lapse: Mapping[int, bool], *, form: str
) -> AttributionScore:
    """Score ``attributions`` (one form) against ``lapse`` (ground truth by trial number)."""
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    chosen = list(attributions)
    if any(a.form != form for a in chosen):
        raise ValueError(f"every attribution scored must be of form {form!r}")
    missing = [a.trial for a in chosen if a.trial not in lapse]
    if missing:
        raise ValueError(f"no ground-truth lapse for trial(s) {missing[:5]}")
    truth = np.array([bool(lapse[a.trial]) for a in chosen], dtype=bool)
    called = np.array([a.is_user for a in chosen], dtype=bool)
    return AttributionScore(
        form=form,
        true_user=int(np.count_nonzero(called & truth)),
        false_decoder=int(np.count_nonzero(~called & truth)),
        true_decoder=int(np.count_nonzero(~called & ~truth)),
        false_user=int(np.count_nonzero(called & ~truth)),
        undetermined=sum(not a.determined for a in chosen),
        p_user=np.array([a.p_user for a in chosen], dtype=np.float64),
        lapse=truth,
    )


def _bins(p_user: np.ndarray, n_bins: int) -> np.ndarray:
    return np.minimum((np.asarray(p_user) * n_bins).astype(np.int64), n_bins - 1)


def expected_calibration_error(p_user: Any, lapse: Any, *, n_bins: int = 10) -> float:
    """sum over bins of (share of failures in the bin) x |mean p_user - share of lapses| (NaN with none)."""
    p, truth = np.asarray(p_user, dtype=np.float64), np.asarray(lapse, dtype=np.float64)
    if p.size == 0:
        return math.nan
    bins = _bins(p, n_bins)
    total = 0.0
    for b in np.unique(bins):
        chosen = bins == b
        total += chosen.sum() * abs(p[chosen].mean() - truth[chosen].mean())
    return float(total / p.size)


def reliability_figure(curves: dict[str, tuple[Any, Any]], *, title: str, n_bins: int = 10) -> Any:
    """A reliability diagram (share of lapses against mean p_user per bin, one line per form), as a matplotlib
    ``Figure`` on an Agg canvas: ``figure.savefig(path)`` writes the PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(4.5, 4.5))
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    axes.plot([0, 1], [0, 1], color="grey", linestyle=":", label="calibrated")
    for name, (p_user, lapse) in curves.items():
        p, truth = np.asarray(p_user, dtype=np.float64), np.asarray(lapse, dtype=np.float64)
        bins = _bins(p, n_bins)
        used = np.unique(bins)
        x = [p[bins == b].mean() for b in used]
        y = [truth[bins == b].mean() for b in used]
        ece = expected_calibration_error(p, truth, n_bins=n_bins)
        axes.plot(x, y, marker="o", label=f"{name} (ECE {ece:.3f}, n={p.size})")
    axes.set(xlabel="p_user (bin mean)", ylabel="share of lapses", xlim=(0, 1), ylim=(0, 1), title=title)
    axes.legend(loc="upper left", fontsize="small")
    figure.tight_layout()
    return figure
