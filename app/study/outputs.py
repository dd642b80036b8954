"""A study's figures and Rerun recording, made from its folder's tables (``rlbmi study run`` and ``app.api.study``)."""

from __future__ import annotations

import sys
from pathlib import Path

from app.study.results import StudyDir
from app.study.spec import StudySpec
from app.study.summary import learning_curves, summarize
from app.viz.study import RECORDING_FILE, condition_colors, summary_markdown, write_figures, write_recording

__all__ = ["RECORDING_FILE", "write_outputs"]


def write_outputs(spec: StudySpec, folder: StudyDir) -> list[Path]:
    """Figures and the Rerun recording of the study's tables as they are now."""
    runs, trials = folder.merged()
    summaries = summarize(spec, runs)
    curves = learning_curves(spec, trials)
    paths = write_figures(spec, folder.path, summaries, curves)
    if curves:
        recording = write_recording(
            folder.path / RECORDING_FILE,
            curves,
            summary_markdown=summary_markdown(spec, summaries),
            colors=condition_colors(spec),
        )
        if recording is None:
            print("RERUN=off: no study recording", file=sys.stderr)
        else:
            paths.append(recording)
    return paths
