"""A session's output plan: where its recording goes (a viewer, a web viewer, a file), how often its heavy frames
are drawn, and the checks that refuse, before the first trial, what cannot be written.

Every command that records (run, replay, epochs, compare, live) plans its outputs here, once: the same viewer
choice (a native viewer where a display exists, else a file under ``recordings/``), the same ``RERUN=off`` rule,
the same frame budget and memory check, the same temporary file beside ``--save`` that is renamed into place
only once the recording is whole (``app.experiment.outputs``).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import psutil

from app.experiment.outputs import PlanError, check_outputs, commit, discard, make_temp
from app.experiment.seeds import RECORDING_STREAM, derived_seed
from app.runs.options import RunOptions
from app.runs.signals import StopOnSignal, hold_signals
from app.viz.display import has_display, recording_disabled_by_env

if TYPE_CHECKING:
    from app.viz.recorder import Stream

__all__ = [
    "AUTO_FRAMES",
    "HEAVY_FRAMES_BUDGET_BYTES",
    "LIGHT_MOTION_STRIDE",
    "OutputPlan",
    "auto_frame_every",
    "commit_recording",
    "open_in_viewer",
    "plan_outputs",
]

AUTO_FRAMES = 500
"""Longer runs log their heavy frames (Q images, projections) on about this many trials unless told otherwise."""

HEAVY_FRAMES_BUDGET_BYTES = 64 << 20
"""...and on no more trials than keep their Q images and policy (float32 per action, one class image) within
this many bytes: 8 actions on a 128 grid make a frame of ~540 KB, so ~120 frames (a long 8-target replay stays
under 100 MB)."""

LIGHT_MOTION_STRIDE = 6
"""Every k-th frame of the arm's motion on the trials of a long run that get no heavy frame."""

Q_IMAGE_COPIES = 8
"""Copies of one frame's Q images alive at once (torch, numpy, pickled, unpickled, Rerun's encoding...)."""


def auto_frame_every(n_trials: int, *, n_actions: int, grid_size: int) -> int:
    """The heavy-frame stride of a run of ``n_trials`` when ``--frame-every`` is not given (1: every trial)."""
    frame_bytes = (4 * n_actions + 1) * grid_size * grid_size
    frames = max(1, min(AUTO_FRAMES, HEAVY_FRAMES_BUDGET_BYTES // frame_bytes))
    return max(1, math.ceil(n_trials / frames))


@dataclass
class OutputPlan:
    """What a session writes and where, decided once before the first trial."""

    stream: Stream | None
    """The recording's sinks (a file sink writes ``save_temp``); None when nothing is recorded."""
    save: Path | None
    """The .rrd the recording is renamed to once complete; None: no file."""
    save_temp: Path | None
    """The unique temporary file the recorder writes, beside ``save``."""
    metrics: Path | None
    """The per-trial table, written once at the end."""
    frame_every: int
    """Heavy frames (Q images, projections) every this many trials."""
    notices: list[str] = field(default_factory=list)
    """Lines said on stderr before the first trial."""
    open_when_done: bool = False
    """Open the saved recording in the viewer at the end (a file chosen for want of a live viewer)."""

    def discard(self) -> None:
        """Remove what was not committed (the temporary recording) and stop the web server."""
        discard(self.save_temp)
        self.save_temp = None
        if self.stream is not None:
            self.stream.close()

    @property
    def recording(self) -> bool:
        """Whether anything is recorded (a file, a viewer, a web viewer)."""
        return self.stream is not None and self.stream.enabled

    @property
    def served_at(self) -> str | None:
        """The web viewer's URL of ``--serve``, else None."""
        return None if self.stream is None else self.stream.served_at

    def say_notices(self) -> None:
        """The plan's notices on stderr, and the web viewer's address (before the first trial)."""
        for notice in self.notices:
            print(notice, file=sys.stderr)
        if self.stream is not None:
            self.stream.announce()

    def serve_until_stopped(self, *, stopped: bool) -> None:
        """Keep a ``--serve`` web viewer up until Ctrl-C / SIGTERM (at once when the session was stopped or failed),
        then end it; nothing without ``--serve``."""
        try:
            if self.served_at is not None and not stopped:
                print("serving the recording (Ctrl-C to stop)", file=sys.stderr, flush=True)
                with StopOnSignal(quiet=True) as stop:
                    while stop.signum is None and self.stream.server.poll() is None:
                        time.sleep(0.2)
        finally:
            self.discard()


def plan_outputs(
    *,
    name: str,
    seed: int,
    options: RunOptions,
    n_trials: int,
    n_actions: int,
    blueprint: Callable[[], Any],
    live_viewer: bool = True,
    atomic: bool = True,
    extra_outputs: Mapping[str, Path] | None = None,
) -> OutputPlan:
    """Choose the viewer, the frame rate and the sinks; check the memory a frame takes; start a ``--serve`` server.

    ``name`` names the default recording (``recordings/<name>-seed<seed>.rrd``) and the recording id;
    ``blueprint`` makes the layout (called only when something is recorded: Rerun is imported then);
    ``live_viewer`` False: with no viewer flag, the recording goes to a file that is opened in the viewer at the
    end (a multi-epoch replay) instead of a viewer spawned at the start. ``atomic`` False: the recording is
    written in place as it goes (a live session: whatever ends it, what it recorded stays). ``extra_outputs``: the
    session's other output flags, checked against a default recording path. Raises ``PlanError`` (exit 2) or
    ``ViewerError`` (no viewer at ``--connect``: exit 1), before any trial.
    """
    notices: list[str] = []
    save, spawn, open_when_done = options.save, False, False
    wants_viewer = not options.headless and options.serve is None and options.connect is None
    if wants_viewer and save is None:
        if live_viewer and has_display():
            spawn = True
        else:
            save = _default_save(name, seed, options, extra_outputs)
            open_when_done = not live_viewer
            notices.append(
                f"saving the recording to {save} (opened in the viewer at the end where a display exists)"
                if open_when_done
                else f"no display for the viewer here: saving the recording to {save} instead"
            )
    asked = bool(save or options.serve or options.connect or spawn)
    recording = asked and not recording_disabled_by_env()
    if asked and not recording:
        notices.append("RERUN=off: nothing is recorded")
        save = None
    frame_every = options.frame_every or 1
    if options.frame_every is None:
        frame_every = auto_frame_every(n_trials, n_actions=n_actions, grid_size=options.grid_size)
        if recording and frame_every > 1:
            notices.append(
                f"{n_trials} trials: logging the Q images and projections every {frame_every} trials "
                f"(--frame-every to choose)"
            )
    if not recording:  # nothing to record: Rerun, the projection and the recorder are not even imported
        return OutputPlan(None, None, None, options.metrics, frame_every, notices)
    _check_frame_memory(options.grid_size, n_actions)
    from app.viz.recorder import open_stream  # imported here: a headless session starts without Rerun

    save_temp = stream = None
    try:
        with hold_signals():  # a Ctrl-C between creating the file and naming it would leave it behind
            save_temp = make_temp(save) if save is not None and atomic else None
        stream = open_stream(
            recording_id=f"{name}-seed{seed}-{derived_seed(seed, RECORDING_STREAM):08x}",
            blueprint=blueprint(),
            save=None if save is None else str(save_temp if atomic else save),
            serve=options.serve,
            connect=options.connect,
            spawn=spawn,
        )
        return OutputPlan(stream, save, save_temp, options.metrics, frame_every, notices, open_when_done)
    except BaseException:
        if stream is not None:
            stream.close()
        discard(save_temp)
        raise


def _default_save(name: str, seed: int, options: RunOptions, extra_outputs: Mapping[str, Path] | None) -> Path:
    """``recordings/<name>-seed<seed>.rrd``, checked against the session's other outputs."""
    save = Path("recordings") / f"{name}-seed{seed}.rrd"
    save.parent.mkdir(exist_ok=True)
    outputs = {"--save": save, **dict(extra_outputs or {})}
    if options.metrics is not None:
        outputs["--metrics"] = options.metrics
    try:
        check_outputs(outputs)
    except ValueError as error:
        raise PlanError(str(error)) from None
    return save


def _check_frame_memory(grid_size: int, n_actions: int) -> None:
    needed = Q_IMAGE_COPIES * n_actions * grid_size * grid_size * 8
    available = psutil.virtual_memory().available
    if needed > available // 2:
        most = math.isqrt(available // 2 // (Q_IMAGE_COPIES * n_actions * 8))
        raise PlanError(
            f"--grid-size {grid_size}: {n_actions} Q images of {grid_size}x{grid_size} need about "
            f"{needed / 2**30:.1f} GiB, more than half the free memory ({available / 2**30:.1f} GiB); "
            f"at most {most} here"
        )


def commit_recording(plan: OutputPlan, failure: str | None, *, started: bool) -> str | None:
    """Rename the saved recording into place when whole (``failure`` None and something was recorded); else
    remove its temporary file. Returns an error line, or None.

    A viewer that went away (a gRPC error) is said on stderr and does not fail the session; the file is kept.
    """
    if failure is not None and "grpc" in failure.lower() and "file" not in failure.lower():
        print(f"viewer: {failure}", file=sys.stderr)
        failure = None
    if plan.save is None or plan.save_temp is None:
        return None if failure is None else f"the recording failed: {failure}"
    if failure is None and started:
        try:
            commit(plan.save_temp, plan.save)
            plan.save_temp = None
            return None
        except OSError as error:
            failure = error.strerror or str(error)
    discard(plan.save_temp)
    plan.save_temp = None
    if failure is None:
        return None  # no trial was recorded: nothing to save, the old file stays
    return f"could not write the recording {plan.save}: {_reason(failure)} (the old file, if any, is kept)"


def _reason(failure: str) -> str:
    """A file sink's error, told as the OS tells it (``... (os error 28)`` -> "No space left on device")."""
    found = re.search(r"\(os error (\d+)\)", failure)
    return os.strerror(int(found.group(1))) if found else failure


def open_in_viewer(path: Path) -> None:
    """Open a saved recording in the native viewer where a display exists; otherwise say how to open it."""
    if has_display():
        from app.viz.recorder import rerun_binary

        subprocess.Popen([rerun_binary(), str(path)], start_new_session=True, env=dict(os.environ))
        print(f"opened {path} in the Rerun viewer")
    else:
        print(f"no display here: open the recording with `rerun {path}` (or `rerun --web-viewer {path}`)")
