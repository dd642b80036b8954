"""Decoders side by side on the same trials: one session per decoder through the pipeline (``app.runs``).

A scenario gives every decoder its own closed loop with the same seed; a recording gives every decoder the very
same states in the same order (``app.experiment.compare`` says what each means). Each session's frames come
from a ``FrameObserver`` and its attribution from the pipeline, as for ``rlbmi run``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from app.experiment.compare import Comparison, DecoderRun
from app.experiment.scenarios import DECODER_NAME, Scenario
from app.runs.observers import FrameObserver
from app.runs.pipeline import drive
from app.runs.sources import ReplaySource, ScenarioSource, Source

if TYPE_CHECKING:
    from app.recordings import RecordedSession

__all__ = ["record_to_plan", "run_comparison"]


def run_comparison(
    decoders: Sequence[str],
    *,
    scenario: Scenario | None = None,
    recording: RecordedSession | None = None,
    seed: int = 0,
    decoder_settings: Mapping[str, Mapping[str, Any]] | None = None,
    frames: bool = True,
    projection: str = "pca",
    preimage: str = "conditional",
    grid_size: int = 64,
    frame_every: int = 1,
) -> Comparison:
    """Run every decoder in ``decoders`` on ``scenario`` (own closed loop, same seed) or ``recording`` (replay).

    ``decoder_settings[name]`` overrides a decoder's settings (beyond the scenario's task settings, which every
    decoder that has them keeps; ``Scenario.with_overrides``). ``frames``: compute the Section III frame of
    every ``frame_every``-th trial and of the last, per decoder (what the recording and Fig. 3 draw).
    """
    if (scenario is None) == (recording is None):
        raise ValueError("give a scenario or a recording, not both nor neither")
    names = tuple(decoders)
    if not names:
        raise ValueError("no decoder to compare")
    settings = decoder_settings or {}
    runs: list[DecoderRun] = []
    for name in names:
        own = {DECODER_NAME: name, **settings.get(name, {})}
        if recording is not None:
            source: Source = ReplaySource(recording, seed=seed, decoder=own)
        else:
            assert scenario is not None
            source = ScenarioSource(scenario.with_overrides(decoder=own), seed)
        observers = [FrameObserver(projection, grid_size, preimage=preimage, keep=True)] if frames else []
        result = drive(source.steps(frame_every), observers)
        computed = observers[0].frames if observers else {}
        runs.append(DecoderRun(name=name, session=result.session, attribution=result.attribution, frames=computed))
    first = runs[0].session
    return Comparison(
        source=recording.source.name if recording is not None else scenario.name,
        seed=seed,
        replay=recording is not None,
        action_names=tuple(first.action_names),
        target_labels=tuple(first.target_labels),
        runs=runs,
    )


def record_to_plan(comparison: Comparison, plan: Any) -> str | None:
    """Log ``comparison`` to the planned stream (its layout: one row of maps per decoder) and commit the saved
    file (``rlbmi compare --save``, ``app.api.compare``); an error line, or None."""
    if not plan.recording:
        return None
    from app.runs.plan import commit_recording
    from app.viz.compare import build_compare_blueprint, record_comparison

    plan.stream.blueprint = build_compare_blueprint(comparison)
    error = commit_recording(plan, record_comparison(comparison, plan.stream), started=True)
    if error is None and plan.save is not None:
        print(f"recording: {plan.save}")
    return error
