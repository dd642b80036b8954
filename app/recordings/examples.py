"""Example recordings made up from a seed, to try the replay without real data.

``synthetic_recording`` is an eight-target center-out set in memory; ``write_example_nwb`` writes the seed paper's
two-target task as NWB, with the outcomes of the paper's decoder run online on it. The second draws on ``sim`` (the
targets' directions) and ``decoder`` (the online run): both are imported when it is called, so that reading a
recording never loads them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime
from os import PathLike
from pathlib import Path

import numpy as np

from app.recordings.nwb import firing_rates, write_nwb
from app.recordings.session import RecordedSession, make_session
from checks import check_int

__all__ = ["synthetic_recording", "write_example_nwb"]


def synthetic_recording(
    *,
    n_trials: int = 800,
    n_units: int = 98,
    n_targets: int = 8,
    seed: int = 0,
    baseline_hz: float = 10.0,
    depth_hz: float = 5.0,
    window_secs: float = 0.3,
) -> RecordedSession:
    """A seeded center-out dataset: ``n_targets`` targets on a circle, ``n_units`` cosine-tuned Poisson units.

    Unit u fires at max(0, baseline + depth cos(theta_k - phi_u)) Hz for target k at angle theta_k = 2 pi k / K,
    with a preferred direction phi_u drawn uniformly; a trial's state is its Poisson count over ``window_secs``
    divided by the window (Hz). Targets are balanced (trial t has target t mod K) and shuffled. The defaults are
    the size of the classic 98-unit, 8-target teaching set (800 trials); a decoder does not get it right in one
    pass (about a third of the trials) but learns it within a few epochs. Trials with no spike at all are
    redrawn (a replay refuses them). Labels are "1".."K", source ``synthetic.npz`` (nothing is written).
    """
    for name, value, low in (("n_trials", n_trials, 2), ("n_units", n_units, 1), ("n_targets", n_targets, 2)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if n_trials < n_targets:
        raise ValueError(f"n_trials ({n_trials}) must be at least n_targets ({n_targets})")
    rng = np.random.default_rng(seed)
    preferred_rad = rng.uniform(0.0, 2.0 * math.pi, n_units)
    angles_rad = 2.0 * math.pi * np.arange(n_targets) / n_targets
    rates_hz = np.maximum(baseline_hz + depth_hz * np.cos(angles_rad[:, None] - preferred_rad[None, :]), 0.0)
    targets = rng.permutation(np.arange(n_trials) % n_targets)
    counts = rng.poisson(rates_hz[targets] * window_secs)
    for k in np.flatnonzero(counts.sum(axis=1) == 0):
        while not counts[k].any():
            counts[k] = rng.poisson(rates_hz[targets[k]] * window_secs)
    labels = tuple(str(k + 1) for k in range(n_targets))
    return make_session(
        states=counts / window_secs,
        targets=targets.astype(np.int64),
        target_labels=labels,
        outcomes=None,
        unit_names=tuple(f"unit_{u}" for u in range(n_units)),
        go_cue_times=None,
        source=Path("synthetic.npz"),
        fmt="npz",
    )


def write_example_nwb(path: str | PathLike[str], *, n_trials: int = 40, seed: int = 0) -> Path:
    """Write a synthetic two-target session (targets A and B) as NWB, to demo ``rlbmi replay`` without real data.

    14 units with Poisson spike trains (baseline 10 Hz; during the 2 s after the go cue, cosine tuning to the
    target's direction with depth 14 Hz, A = left, B = right, a quarter of the units untuned), hold 0.7-1.2 s
    before the go cue, balanced shuffled targets, everything drawn from ``seed``. The ``success`` column holds the
    outcomes of the paper's decoder run online on those trials, so a replay with the default settings reproduces
    them exactly and any other setting shows what it would have changed. Written whole or not at all
    (``write_nwb``). Returns the path.
    """
    from pynwb import NWBFile

    from sim import TWO_TARGETS

    n_trials = check_int("n_trials", n_trials, low=2)
    session = _draw_two_target_session(n_trials, seed)
    success = _online_success(session)
    when = datetime(2024, 1, 1, tzinfo=UTC)  # fixed, so the same seed writes the same content
    nwb = NWBFile(
        session_description=f"synthetic two-target RLBMI session (rlbmi write_example_nwb, seed {seed})",
        identifier=f"rlbmi-example-seed{seed}-trials{n_trials}",
        session_start_time=when,
        file_create_date=when,
    )
    nwb.add_trial_column(name="go_cue_time", description="time of the go beep, s")
    nwb.add_trial_column(name="target", description="assigned target: A (left, red LED) or B (right, green LED)")
    nwb.add_trial_column(name="success", description="the online decoder reached the assigned target")
    for k in range(n_trials):
        nwb.add_trial(
            start_time=float(session.starts[k]),
            stop_time=float(session.stops[k]),
            go_cue_time=float(session.go_cues[k]),
            target=TWO_TARGETS[int(session.targets[k])].label,
            success=bool(success[k]),
        )
    for times in session.spike_times:
        nwb.add_unit(spike_times=times)
    return write_nwb(nwb, Path(path))


@dataclass(frozen=True)
class _TwoTargetSession:
    """The drawn example: trial times (s), targets (0 = A, 1 = B), spike times per unit (s) and the states (Hz)."""

    starts: np.ndarray
    stops: np.ndarray
    go_cues: np.ndarray
    targets: np.ndarray
    spike_times: list[np.ndarray]
    states: np.ndarray


def _draw_two_target_session(n_trials: int, seed: int) -> _TwoTargetSession:
    """The spikes of ``write_example_nwb`` (its docstring), drawn from ``seed``."""
    from sim import TWO_TARGETS

    rng = np.random.default_rng(seed)
    n_units, baseline_hz, depth_hz, window_secs = 14, 10.0, 14.0, 2.0
    preferred_rad = rng.uniform(0.0, 2.0 * math.pi, n_units)
    tuned = rng.permutation(np.arange(n_units) >= n_units // 4)
    angles_rad = np.array([spec.angle_rad for spec in TWO_TARGETS])
    # (targets, units) rates in the window after the go cue, floored at 0 Hz.
    window_hz = np.maximum(baseline_hz + tuned * depth_hz * np.cos(angles_rad[:, None] - preferred_rad[None, :]), 0.0)
    targets = rng.permutation(np.arange(n_trials) % 2)
    starts, stops, go_cues = np.empty(n_trials), np.empty(n_trials), np.empty(n_trials)
    # Segments of constant rate: (start, end, rates per unit).
    segments: list[tuple[float, float, np.ndarray]] = []
    clock = 0.0
    baseline = np.full(n_units, baseline_hz)
    for k in range(n_trials):
        starts[k] = clock
        go_cues[k] = clock + rng.uniform(0.7, 1.2)
        stops[k] = go_cues[k] + window_secs + 1.0  # window, then 1 s of arm motion and outcome
        segments += [(starts[k], go_cues[k], baseline), (go_cues[k], go_cues[k] + window_secs, window_hz[targets[k]])]
        segments.append((go_cues[k] + window_secs, stops[k] + 1.0, baseline))  # to the next trial, 1 s apart
        clock = stops[k] + 1.0
    spikes: list[list[np.ndarray]] = [[] for _ in range(n_units)]
    for begin, end, rates in segments:
        counts = rng.poisson(rates * (end - begin))
        for u in range(n_units):
            spikes[u].append(rng.uniform(begin, end, counts[u]))
    spike_times = [np.sort(np.concatenate(parts)) for parts in spikes]
    states, _ = firing_rates(spike_times, go_cues, window_secs=window_secs)
    return _TwoTargetSession(starts, stops, go_cues, targets, spike_times, states)


def _online_success(session: _TwoTargetSession) -> np.ndarray:
    """Whether the paper's Q-KTD, deciding and learning trial by trial (eq. (3)), reached each trial's target."""
    from app.experiment.scenarios import PAPER_DECODER
    from decoder import QKTD

    online = QKTD(n_actions=2, **PAPER_DECODER)
    success = np.empty(session.targets.shape[0], dtype=bool)
    for k, (state, target) in enumerate(zip(session.states, session.targets, strict=True)):
        action = online.act(state)
        success[k] = action == target
        online.update(state, action, 1.0 if success[k] else -1.0)
    return success
