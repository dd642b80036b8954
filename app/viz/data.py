"""The data view (``data/...``): the neural data itself, units x trials up to the current trial, with the lapses and
the reorganization marked, so that drift, reorganization and lapses show where the decoder sees them.

Each unit's rate (the trial's first state) is normalized to its own range over the trials so far (min-max per unit,
"up to the cursor"), drawn as a DepthImage with a colormap (one row per unit, one column per trial), and logged
again every ``EVERY_TRIALS`` trials (and at the last): the image is rebuilt whole, so it is not logged every trial.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from app.viz import styles

EVERY_TRIALS = 5
"""The data view is redrawn every this many trials."""
WIDTH = 100.0
HEIGHT = 60.0
"""The image is drawn WIDTH x HEIGHT view units whatever the trials and units (its columns narrow as trials
come), so that the view's fixed bounds always frame it."""
DATA_X_RANGE = (-4.0, WIDTH + 4.0)
DATA_Y_RANGE = (-12.0, HEIGHT + 12.0)


class DataView:
    """Collects each trial's rates and logs the units x trials image under ``root``."""

    def __init__(self, rec: rr.RecordingStream, *, root: str = "data") -> None:
        self.rec = rec
        self.root = root
        self._rates: list[np.ndarray] = []
        self._lapses: list[bool] = []
        self._events: list[int] = []

    def add(self, rates: np.ndarray, *, lapse: bool, event: bool) -> None:
        """One trial's rates (d,), whether it lapsed and whether a session event happened at it."""
        self._rates.append(np.asarray(rates, dtype=np.float64).reshape(-1))
        self._lapses.append(bool(lapse))
        if event:
            self._events.append(len(self._rates))

    def due(self, trial: int) -> bool:
        return trial % EVERY_TRIALS == 0 or len(self._rates) <= 3

    def log(self) -> None:
        """The image up to now, its marks and its frame (the stream's time is set)."""
        if not self._rates or len({r.size for r in self._rates}) != 1:
            return
        rates = np.stack(self._rates, axis=1)  # (units, trials)
        lo, hi = rates.min(axis=1, keepdims=True), rates.max(axis=1, keepdims=True)
        span = np.where(hi > lo, hi - lo, 1.0)
        # 0 reads as "no depth" (not drawn): the normalized rates run over [1, 255].
        image = np.ascontiguousarray(1.0 + 254.0 * (rates - lo) / span, dtype=np.float32)
        units, trials = image.shape
        sx, sy = WIDTH / trials, HEIGHT / units
        rec, root = self.rec, self.root
        rec.log(f"{root}/rates", rr.Transform3D(scale=[sx, sy, 1.0]))
        rec.log(
            f"{root}/rates/image",
            rr.DepthImage(image, meter=1.0, colormap="inferno", depth_range=[1.0, 255.0], draw_order=0.0),
        )
        lapsed = (np.flatnonzero(self._lapses) + 0.5) * sx
        rec.log(
            f"{root}/lapses",
            rr.LineStrips2D(
                [[[x, HEIGHT + 1.0], [x, HEIGHT + 4.0]] for x in lapsed], colors=[styles.LABEL], radii=[-1.5]
            ),
        )
        rec.log(
            f"{root}/events",
            rr.LineStrips2D(
                [[[(t - 1.0) * sx, -2.0], [(t - 1.0) * sx, HEIGHT + 2.0]] for t in self._events],
                colors=[styles.EVENT],
                radii=[-1.5],
                labels=["reorganization"] * len(self._events),
                show_labels=True,
                draw_order=2.0,
            ),
        )
        rec.log(
            f"{root}/axes",
            rr.Points2D(
                [[WIDTH / 2.0, HEIGHT + 6.0], [WIDTH / 2.0, -5.0]],
                radii=[0.0],
                labels=[f"trials 1-{trials} (across), lapses ticked", f"{units} units (down), rate / unit's range"],
                show_labels=True,
                colors=[styles.LABEL],
            ),
        )
