"""Agreement of the Fig. 3 plane with the decoder: the paper's plain pre-image beside the conditional one.

    python benchmarks/agreement.py [--cases paper-exp2 center-out-8 replay-98-lda] [--seed 0] [--grid-size 128]
                                   [--trial T]

For each case, one session is run (or replayed) once; at its last trial (or ``--trial``) the frame is computed
with both pre-images (``ProjectionTracker(preimage="plain" | "conditional")``) from the same states and the same
decoder, and printed side by side: the agreement (the share of the states drawn whose policy region is the
decoder's own greedy action at the state, ``AnalysisFrame.agreement``), the number of policy regions, the
frame's cost in seconds (this machine; the frame is computed every few trials of a recorded run) and the ceiling
(``cell_majority``: what the best partition of that grid would reach), and the conditional picture's held-out
agreement (``held_out_agreement``: each state scored with itself left out of the correction, what the plane and
the other states tell of a state not drawn). Cases:

- ``paper-exp2``: the paper's second experiment (2 targets, 14 units), PCA plane;
- ``center-out-8``: ``center-out-4`` with 8 targets, PCA plane;
- ``replay-98-lda``: a replay of a seeded 8-target, 98-unit center-out data set (``synthetic_recording``, 400
  trials), discriminant (LDA) plane;
- ``cortex-center-out-lda``: the ``cortex-center-out`` scenario (8 targets, 98 cortex-like units), LDA plane.

Targets (issue 23): conditional >= 0.95 on paper-exp2 and center-out-8, >= 0.90 on the 8-target 98-unit LDA plane.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

# Run as a script, this folder is sys.path[0] and benchmarks/app.py would hide the app package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
import numpy as np  # noqa: E402

from app.analysis.projection import PREIMAGE_FLOOR, PREIMAGES, ConditionalCorrection, ProjectionTracker  # noqa: E402
from app.experiment.scenarios import get_scenario  # noqa: E402
from app.runs.observers import Observer, Step  # noqa: E402
from app.runs.pipeline import drive  # noqa: E402
from app.runs.sources import ReplaySource, ScenarioSource, Source  # noqa: E402

CASES = ("paper-exp2", "center-out-8", "replay-98-lda", "cortex-center-out-lda")


def source_of(case: str, seed: int) -> tuple[Source, str]:
    """The session of a case and its projection."""
    if case == "paper-exp2":
        return ScenarioSource(get_scenario("paper-exp2"), seed), "pca"
    if case == "center-out-8":
        scenario = dataclasses.replace(get_scenario("center-out-4"), name="center-out-8", n_targets=8, n_trials=300)
        return ScenarioSource(scenario, seed), "pca"
    if case == "replay-98-lda":
        from app.recordings.examples import synthetic_recording

        return ReplaySource(synthetic_recording(n_trials=400, seed=seed), seed=seed), "lda"
    if case == "cortex-center-out-lda":
        return ScenarioSource(get_scenario("cortex-center-out"), seed), "lda"
    raise ValueError(f"unknown case {case!r}; choose from {', '.join(CASES)}")


def cell_majority(frame) -> float:
    """The most agreement any partition of the frame's grid could reach: per grid cell, its states' most frequent
    greedy action (states of one cell with different greedy actions cannot all agree)."""
    cols = np.rint((frame.projected_states[:, 0] - frame.xs[0]) / (frame.xs[1] - frame.xs[0])).astype(int)
    rows = np.rint((frame.projected_states[:, 1] - frame.ys[0]) / (frame.ys[1] - frame.ys[0])).astype(int)
    cells = rows * frame.xs.size + cols
    best = 0
    for cell in np.unique(cells):
        best += int(np.bincount(frame.greedy_actions[cells == cell]).max())
    return best / cells.size


def held_out_agreement(tracker: ProjectionTracker, frame, decoder, states: np.ndarray) -> float:
    """The conditional policy at each state with that state left out of the correction (leave-one-out): how far
    the plane and the other states tell the decoder's action at a state not drawn (the picture's in-sample
    agreement shows each drawn state's own action)."""
    coords = frame.projected_states
    q_base = np.asarray(decoder.q_values(tracker.preimages(coords)), dtype=np.float64)
    residuals = np.asarray(decoder.q_values(states), dtype=np.float64) - q_base
    correction = ConditionalCorrection(coords, residuals, frame.bandwidths)
    weights = correction.weights(coords)
    np.fill_diagonal(weights, 0.0)
    q_loo = q_base + (weights @ residuals) / (weights.sum(axis=1, keepdims=True) + PREIMAGE_FLOOR)
    return float(np.mean(np.argmax(q_loo, axis=1) == frame.greedy_actions))


class BothPreimages(Observer):
    """Both pre-images' trackers on the same trials; the frames of trial ``at`` with their cost."""

    def __init__(self, projection: str, grid_size: int, at: int) -> None:
        self.trackers = {p: ProjectionTracker(projection, preimage=p, grid_size=grid_size) for p in PREIMAGES}
        self.at = at
        self.results: dict[str, tuple[float, int, float]] = {}
        self.ceiling = self.held_out = float("nan")
        self.states: list[np.ndarray] = []

    def observe(self, step: Step) -> None:
        record = step.record
        if record.trial > self.at:
            return
        self.states.append(np.asarray(record.state, dtype=np.float64).ravel())
        for tracker in self.trackers.values():
            tracker.observe(record.state, target=record.target, success=record.success)
        if record.trial == self.at:
            for name, tracker in self.trackers.items():
                tracker.frame(step.decoder, trial=record.trial)  # the orientation's anchors, outside the timing
                start = time.perf_counter()
                frame = tracker.frame(step.decoder, trial=record.trial)
                seconds = time.perf_counter() - start
                self.results[name] = (frame.agreement, int(np.unique(frame.policy).size), seconds)
                self.ceiling = cell_majority(frame)
                if name == "conditional":
                    self.held_out = held_out_agreement(tracker, frame, step.decoder, np.stack(self.states))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES[:3]))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grid-size", type=int, default=128)
    parser.add_argument("--trial", type=int, help="the trial whose frame is scored (default: the last)")
    args = parser.parse_args()
    print(
        f"{'case':<22} {'plane':<5} {'trial':>5} | {'plain':>6} {'regions':>7} {'s':>6} | {'conditional':>11} "
        f"{'regions':>7} {'s':>6}"
    )
    for case in args.cases:
        source, projection = source_of(case, args.seed)
        at = source.n_trials if args.trial is None else min(args.trial, source.n_trials)
        both = BothPreimages(projection, args.grid_size, at)
        drive(source.steps(), [both])
        plain, conditional = both.results["plain"], both.results["conditional"]
        print(
            f"{case:<22} {projection:<5} {at:>5} | {plain[0]:>6.3f} {plain[1]:>7d} {plain[2]:>6.2f} | "
            f"{conditional[0]:>11.3f} {conditional[1]:>7d} {conditional[2]:>6.2f} | "
            f"{both.held_out:>8.3f} {both.ceiling:.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
