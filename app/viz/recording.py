"""Everything the app logs to Rerun, on two timelines: ``trial`` (sequence, from 1) and ``time`` (simulated s).

Entity paths mirror the views (target labels and action names are escaped as entity path parts, so a label
holding ``/``, spaces or any unicode stays one part):

- ``world/...``: the PyBullet arm (``arm/...``: URDF meshes from Rerun's loader, its visual meshes shown, joint
  transforms under ``arm/joints/<joint>``), the targets, their LEDs (``world/leds``) and the end-effector path.
  On ``time`` every motion frame is logged; on ``trial`` each trial holds the arm's end pose, its path and the
  LED it lit, so scrubbing trials shows every reach;
- ``projection/...``: the paper's Fig. 3 at every trial, in image pixel coordinates: ``projection/q/<action>``
  (Q^(t) heatmap as a DepthImage with a colormap, its labelled ``contours``), ``projection/colorbar`` (the
  shared Q scale), ``projection/policy`` (the partition as a SegmentationImage coloured by the action annotation
  context), ``projection/states`` (outlined discs by target), ``projection/failures/...``,
  ``projection/attribution`` (halos: who failed), ``projection/lapses`` (ground truth), ``projection/current``,
  ``projection/axes`` (the plane's axis names) and ``projection/status`` (why the plane is empty, until it is
  not);
- ``metrics/...``: the paper's Fig. 2 series (success +1/-1, TD error, Q per action) plus running success rate,
  kernel size and dictionary size, ground-truth lapses and session events (``metrics/events``);
- ``events``: a text log of each trial (go cue, LED, decoded action, reward; lapses, scenario events);
- ``legend``: a drawn legend of every marker, colour and series (``app.viz.legend``, which also writes the About
  text's reading guide); ``description`` and ``summary``: markdown.

Each entity family of a frame has its own small ``_log_*`` method. Timelines and path parts come from
``app.viz.paths``, the default layout from ``app.viz.blueprint``, colours and marker styles from
``app.viz.styles``. Constants and styles are logged once, statically. Every
per-trial method returns at once when the stream is disabled, before any conversion (a disabled ``rr.log``
still converts its arguments).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
import rerun.urdf as rru

from app.analysis.attribution import separability
from app.analysis.projection import AXIS_NAMES, AnalysisFrame
from app.experiment.records import ArmScene, AttributionSnapshot, TrialLabel, TrialRecord
from app.experiment.scenarios import Scenario
from app.experiment.verdicts import word_of
from app.viz import styles
from app.viz.legend import left_aligned, log_legend, reading_guide
from app.viz.paths import TIME, TRIAL, part
from app.viz.styles import check_action_count

_COLORBAR_STEPS = 64


def policy_classes(policy: np.ndarray, n_actions: int) -> np.ndarray:
    """The policy image as class ids (action + 1, 0 = background), rows flipped for a top-left image origin:
    uint8 up to 254 actions, uint16 beyond (so 256+ targets do not wrap)."""
    check_action_count(n_actions)
    dtype = np.uint8 if n_actions + 1 <= 255 else np.uint16
    return np.ascontiguousarray(np.asarray(policy)[::-1] + 1, dtype=dtype)


def scenario_events(scenario: Scenario) -> tuple[tuple[int, str], ...]:
    """The session's scheduled events, as (trial number, text): the subject's reorganization, when it has one."""
    reorganization = scenario.subject.reorganization
    if reorganization.at_trial is None:
        return ()
    changes = []
    if reorganization.drop_share:
        changes.append(f"{reorganization.drop_share:.0%} of the channels go silent")
    if reorganization.permute_share:
        changes.append(f"{reorganization.permute_share:.0%} swap their tuning")
    if reorganization.appear_share:
        changes.append(f"{reorganization.appear_share:.0%} start firing")
    what = ", ".join(changes) or "the population changes"
    return ((int(reorganization.at_trial) + 1, f"reorganization: {what}"),)


@dataclass(frozen=True)
class _Plane:
    """A frame's grid as an image: its size in pixels and the plane's extent it covers."""

    gx: int
    gy: int
    extent: tuple[float, float, float, float]
    """(x0, x1, y0, y1) of the grid's nodes on the plane."""

    @classmethod
    def of(cls, frame: AnalysisFrame) -> _Plane:
        gy, gx = frame.policy.shape
        return cls(gx, gy, tuple(frame.extent))

    @property
    def u(self) -> float:
        """The unit of the geometry around the image, in pixels: in proportion to the grid."""
        return max(self.gx, self.gy) / 128.0

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        """Plane coordinates (n, 2) as image pixel coordinates (n, 2)."""
        x0, x1, y0, y1 = self.extent
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        px = (points[:, 0] - x0) / (x1 - x0) * (self.gx - 1) + 0.5
        py = (y1 - points[:, 1]) / (y1 - y0) * (self.gy - 1) + 0.5  # image row 0 is the top: the largest y
        return np.stack([px, py], axis=1)


def _q_range(q_images: np.ndarray) -> tuple[float, float]:
    """The Q scale shared by every action's image at a trial (widened when the images are flat)."""
    lo, hi = float(q_images.min()), float(q_images.max())
    if hi <= lo:
        lo, hi = lo - 1.0, hi + 1.0
    return lo, hi


class SessionRecorder:
    """Logs one session to a recording stream, trial by trial."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        action_names: Sequence[str],
        target_labels: Sequence[str],
        arm: ArmScene | None,
        description: str,
        projection: str = "pca",
        grid_size: int = 128,
        scenario_events: Sequence[tuple[int, str]] = (),
    ) -> None:
        check_action_count(len(action_names))
        self.rec = rec
        self.action_names = tuple(action_names)
        self.target_labels = tuple(target_labels)
        self.arm = arm
        self.projection = projection
        self._grid = int(grid_size)
        self.colors = styles.target_colors(self.action_names)
        self.scenario_events = {int(trial): text for trial, text in scenario_events}
        self._successes = 0
        self._lapses: list[bool] = []
        self._ground_truth = True
        self._axes_logged = False
        self._status_shown = False
        self._last_frame: AnalysisFrame | None = None
        self._urdf: rru.UrdfTree | None = None
        self._joint_cache: dict[tuple[int, bytes], Any] = {}
        if rec.is_enabled():
            self._log_static(description)

    # ------------------------------------------------------------ static
    def _log_static(self, description: str) -> None:
        rec = self.rec
        guide = reading_guide(self.target_labels, self.action_names, self.projection)
        rec.log(
            "description", rr.TextDocument(f"{description}\n{guide}", media_type=rr.MediaType.MARKDOWN), static=True
        )
        infos = [
            rr.AnnotationInfo(id=k + 1, label=name, color=self.colors[k]) for k, name in enumerate(self.action_names)
        ]
        # Policy classes are action + 1 (class 0 is the background); states use their target's colour.
        rec.log("projection", rr.AnnotationContext(infos), static=True)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(
            "metrics/success",
            rr.SeriesPoints(
                colors=[styles.SUCCESS_INDEX], markers=["circle"], marker_sizes=[2.5], names=["success index"]
            ),
            static=True,
        )
        rec.log(
            "metrics/recorded_success",
            rr.SeriesPoints(
                colors=[styles.RECORDED_OUTCOME], markers=["cross"], marker_sizes=[4.0], names=["recorded outcome"]
            ),
            static=True,
        )
        rec.log(
            "metrics/lapse",
            rr.SeriesPoints(
                colors=[styles.UNCERTAIN], markers=["asterisk"], marker_sizes=[4.0], names=["lapse (ground truth)"]
            ),
            static=True,
        )
        rec.log(
            "metrics/events/scenario",
            rr.SeriesPoints(colors=[styles.EVENT], markers=["diamond"], marker_sizes=[7.0], names=["session event"]),
            static=True,
        )
        rec.log("metrics/td_error", rr.SeriesLines(colors=[styles.TD_ERROR], names=["TD error"]), static=True)
        for k, name in enumerate(self.action_names):
            rec.log(
                f"metrics/q/{part(name)}", rr.SeriesLines(colors=[self.colors[k]], names=[f"Q {name}"]), static=True
            )
        rec.log(
            "metrics/success_rate",
            rr.SeriesLines(colors=[styles.SUCCESS_RATE], widths=[2.0], names=["running success rate"]),
            static=True,
        )
        rec.log(
            "metrics/kernel_size", rr.SeriesLines(colors=[styles.KERNEL_SIZE], names=["kernel size h"]), static=True
        )
        for name, color, label in (
            ("attribution/failures/user", styles.USER, "failures: the user's"),
            ("attribution/failures/decoder", styles.DECODER, "failures: the decoder's"),
            ("attribution/performance/separability", styles.SEPARABILITY, "subject: separability (CV accuracy)"),
            ("attribution/performance/decoder_success", styles.DECODER_SUCCESS, "decoder: success when separable"),
        ):
            rec.log(name, rr.SeriesLines(colors=[color], names=[label]), static=True)
        rec.log("metrics/n_centers", rr.SeriesLines(colors=[styles.DICTIONARY_SIZE], names=["centres"]), static=True)
        log_legend(rec, target_labels=self.target_labels, action_names=self.action_names, colors=self.colors)
        if self.arm is not None:
            self._log_arm_static()

    def _log_arm_static(self) -> None:
        rec, arm = self.rec, self.arm
        assert arm is not None
        rec.log_file_from_path(arm.urdf_path, entity_path_prefix="arm", static=True)
        self._urdf = rru.UrdfTree.from_file_path(arm.urdf_path, entity_path_prefix="arm")
        # Ties the URDF's named frames to the entity tree, so the arm and the world entities share one view.
        rec.log("arm", rr.Transform3D(parent_frame="tf#/", child_frame=self._urdf.root_link().name), static=True)
        for k, xyz in enumerate(arm.target_xyz_m):
            label = f"{self.target_labels[k]} ({self.action_names[k]})"
            rec.log(
                f"world/targets/{part(self.target_labels[k])}",
                rr.Points3D([xyz], radii=[0.035], labels=[label], colors=[self.colors[k]], show_labels=True),
                static=True,
            )
        rec.log(
            "world/leds",
            rr.Ellipsoids3D(
                centers=[np.asarray(xyz) + np.array([0.0, 0.0, 0.085]) for xyz in arm.target_xyz_m],
                half_sizes=[[0.022] * 3] * len(arm.target_xyz_m),
                labels=[f"LED {label}" for label in self.target_labels],
                show_labels=False,
                fill_mode="solid",
            ),
            static=True,
        )
        rec.log(
            "world/home",
            rr.Points3D([arm.home_xyz_m], radii=[0.015], colors=[(170, 170, 170)], labels=["home"], show_labels=True),
            static=True,
        )
        # Before the first trial: home posture and every LED off.
        self._log_joints(arm.home_joint_angles_rad[None, :], times_secs=np.zeros(1), trial=0)
        self._log_leds(None, times_secs=[0.0], trial=0)

    def _led_colors(self, lit: int | None) -> list[tuple[int, int, int]]:
        return [c if k == lit else styles.dimmed(c, styles.LED_OFF_BRIGHTNESS) for k, c in enumerate(self.colors)]

    def _log_leds(self, lit: int | None, *, times_secs: Sequence[float], trial: int | None) -> None:
        """Every LED's colour (``lit`` bright, the others dim) at each of ``times_secs`` (and at ``trial``)."""
        n = len(self.colors)
        indexes = [rr.TimeColumn(TIME, duration=np.asarray(times_secs, dtype=np.float64))]
        if trial is not None:
            indexes.append(rr.TimeColumn(TRIAL, sequence=[trial] * len(times_secs)))
        self.rec.send_columns(
            "world/leds",
            indexes=indexes,
            columns=rr.Ellipsoids3D.columns(colors=self._led_colors(lit) * len(times_secs)).partition(
                [n] * len(times_secs)
            ),
        )

    def _log_joints(self, angles_rad: np.ndarray, *, times_secs: np.ndarray, trial: int | None) -> None:
        """Every joint's transform at every frame: one column batch per joint, on ``time`` (and ``trial``)."""
        assert self.arm is not None and self._urdf is not None
        indexes = [rr.TimeColumn(TIME, duration=times_secs)]
        if trial is not None:
            indexes.append(rr.TimeColumn(TRIAL, sequence=[trial] * len(times_secs)))
        for j, name in enumerate(self.arm.joint_names):
            self.rec.send_columns(
                f"arm/joints/{part(name)}", indexes=indexes, columns=self._joint_columns(j, angles_rad[:, j])
            )

    def _joint_columns(self, j: int, angles_rad: np.ndarray) -> Any:
        # The two-target task repeats the same two cached reaches: their transform columns are computed once.
        key = (j, angles_rad.tobytes())
        columns = self._joint_cache.get(key)
        if columns is None:
            joint = self._urdf.get_joint_by_name(self.arm.joint_names[j])
            columns = joint.compute_transform_columns(angles_rad)
            if len(self._joint_cache) >= 256:  # center-out moves differ every step: keep the cache small
                self._joint_cache.clear()
            self._joint_cache[key] = columns
        return columns

    # --------------------------------------------------------- per trial
    def log_trial(
        self,
        record: TrialRecord,
        frame: AnalysisFrame | None,
        *,
        motion_stride: int = 1,
        attribution: AttributionSnapshot | None = None,
    ) -> None:
        """One trial: its events and arm motion on ``time``, its frame and series on ``trial``.

        ``motion_stride`` > 1 logs every k-th frame of the arm's motion (and its last): light trials of a long run.
        ``attribution``: who failed so far (the driver's ``LiveAttribution.live``): per-trial ``TrialLabel`` and
        confidence, and the performance series' values.
        """
        if not self.rec.is_enabled():
            return
        self._successes += int(record.success)
        self._lapses.append(bool(record.lapse))
        self._ground_truth = self._ground_truth and record.lapse_kind != ""
        self._log_events_and_arm(record, motion_stride=motion_stride)
        self.rec.set_time(TRIAL, sequence=record.trial)
        self._log_series(record)
        if attribution is not None:
            self._log_attribution(attribution)
        if frame is not None:
            if frame.ready:
                self._log_frame(frame, record, attribution=attribution)
            else:
                self._log_status(frame)

    def log_summary(self, markdown: str, *, trial: int) -> None:
        """The closing text of the session, at its last trial (with how well the last plane separates targets)."""
        if not self.rec.is_enabled():
            return
        frame = self._last_frame
        if frame is not None:
            axes = AXIS_NAMES.get(frame.projection, AXIS_NAMES["pca"])
            accuracy = separability(frame.projected_states, frame.targets)
            how = "n/a (too few states per target)" if math.isnan(accuracy) else f"{accuracy:.0%}"
            markdown += (
                f"\n\n## Projection\n- Every plane view uses **{frame.projection.replace('_', ' ').upper()}** "
                f"({axes[0]} x {axes[1]}), fitted on the {frame.n_states} states up to trial {frame.trial}; it holds "
                f"{float(np.sum(frame.explained_variance_ratio)):.0%} of their variance.\n"
                f"- Targets told apart from the plane's two coordinates alone (cross-validated accuracy of an LDA on "
                f"them): **{how}** (chance {1 / max(len(self.action_names), 1):.0%})."
            )
        self.rec.set_time(TRIAL, sequence=trial)
        self.rec.log("summary", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))

    def _log_attribution(self, values: AttributionSnapshot) -> None:
        rec = self.rec
        rec.log("attribution/failures/user", rr.Scalars(float(values.user_failures)))
        rec.log("attribution/failures/decoder", rr.Scalars(float(values.decoder_failures)))
        if not math.isnan(values.decoder_success):
            rec.log("attribution/performance/decoder_success", rr.Scalars(values.decoder_success))
        if not math.isnan(values.separability):
            rec.log("attribution/performance/separability", rr.Scalars(values.separability))

    def _log_events_and_arm(self, record: TrialRecord, *, motion_stride: int) -> None:
        rec = self.rec
        events = record.events
        target = self.action_names[record.target]
        label = self.target_labels[record.target]
        motions = record.motions
        lines: list[tuple[float, str, str]] = []
        start_secs = events.trial_start_secs if events is not None else (record.go_cue_secs or 0.0)
        if record.trial in self.scenario_events:
            lines.append((start_secs, f"trial {record.trial}: {self.scenario_events[record.trial]}", "WARN"))
        if events is None:  # a replayed recording: no protocol events, one line at the go cue when known
            recorded = record.recorded_success
            extra = "" if recorded is None else f"; recorded: {'reached' if recorded else 'missed'}"
            lines.append(
                (
                    start_secs,
                    f"trial {record.trial}: target {label}, decoded {self.action_names[record.action]}: "
                    f"reward {record.reward:+.0f}{extra}",
                    "INFO" if record.success else "ERROR",
                )
            )
        if events is not None:
            lines.append((events.trial_start_secs, f"trial {record.trial}: hold on the touchpad", "INFO"))
            color = styles.color_name(self.colors[record.target])
            lines.append((events.go_secs, f"trial {record.trial}: go beep; target {label} LED on ({color})", "INFO"))
        if record.lapse:
            t0 = events.go_secs if events is not None else 0.0
            lines.append(
                (t0, f"trial {record.trial}: ground truth: subject distracted (lapse, {record.lapse_kind})", "WARN")
            )
        decided_secs = float(motions[0].start_secs) if motions else None
        actions = ", ".join(self.action_names[a] for a in record.actions)
        if decided_secs is not None:
            lines.append((decided_secs, f"trial {record.trial}: decoded {actions} (target {target})", "INFO"))
        outcome_secs = getattr(events, "outcome_secs", None) if events is not None else None
        if outcome_secs is None and decided_secs is not None:
            outcome_secs = decided_secs + 1.0
        if outcome_secs is not None:
            what = "reached: reward +1" if record.success else "missed: reward -1"
            lines.append(
                (
                    outcome_secs,
                    f"trial {record.trial}: {what} (TD error {record.td_error:+.3f})",
                    "INFO" if record.success else "ERROR",
                )
            )
        lines.sort(key=lambda line: line[0])
        rec.send_columns(
            "events",
            indexes=[
                rr.TimeColumn(TIME, duration=[line[0] for line in lines]),
                rr.TimeColumn(TRIAL, sequence=[record.trial] * len(lines)),
            ],
            columns=rr.TextLog.columns(text=[line[1] for line in lines], level=[line[2] for line in lines]),
        )
        if self.arm is None:
            return
        self._log_trial_leds(record, record.led_intervals)
        if not motions:
            return
        angles = np.concatenate([np.asarray(m.joint_angles_rad)[::motion_stride] for m in motions])
        times = np.concatenate([np.asarray(m.session_times_secs)[::motion_stride] for m in motions])
        if events is not None and getattr(events, "iti_end_secs", None) is not None:
            # Back home for the next trial, at the end of the inter-trial interval.
            angles = np.concatenate([angles, self.arm.home_joint_angles_rad[None, :]])
            times = np.concatenate([times, [float(events.iti_end_secs) - 1e-3]])
        self._log_joints(angles, times_secs=times, trial=None)  # every frame, on `time` only
        end_secs = float(motions[-1].session_times_secs[-1])
        # On `trial`: where the arm arrived (the same instant on `time`).
        self._log_joints(
            np.asarray(motions[-1].joint_angles_rad)[-1:], times_secs=np.array([end_secs]), trial=record.trial
        )
        rec.set_time(TIME, duration=end_secs)
        rec.set_time(TRIAL, sequence=record.trial)
        color = self.colors[record.target] if record.success else styles.FAILED_PATH
        path = np.concatenate([np.asarray(m.ee_xyz_m) for m in motions])
        rec.log("world/end_effector_path", rr.LineStrips3D([path], colors=[color], radii=[0.005]))

    def _log_trial_leds(self, record: Any, intervals: Sequence[tuple[float, float]]) -> None:
        """On ``trial``: the trial's target LED lit. On ``time``: it lights and goes off over each interval."""
        if not intervals:
            return
        on = [float(interval[0]) for interval in intervals]
        off = [float(interval[1]) for interval in intervals]
        self._log_leds(record.target, times_secs=on[:1], trial=record.trial)
        if len(on) > 1:
            self._log_leds(record.target, times_secs=on[1:], trial=None)
        self._log_leds(None, times_secs=off, trial=None)

    def _log_series(self, record: TrialRecord) -> None:
        rec = self.rec
        index = 1.0 if record.success else -1.0
        rec.log("metrics/success", rr.Scalars(index))
        recorded = record.recorded_success
        if recorded is not None:  # a replay: the outcome the file recorded, beside the replayed one
            rec.log("metrics/recorded_success", rr.Scalars(1.0 if recorded else -1.0))
        if record.lapse:
            rec.log("metrics/lapse", rr.Scalars(index))
        if record.trial in self.scenario_events:
            rec.log("metrics/events/scenario", rr.Scalars(0.0))
        rec.log("metrics/td_error", rr.Scalars(record.td_error))
        for k, name in enumerate(self.action_names):
            rec.log(f"metrics/q/{part(name)}", rr.Scalars(float(record.q[k])))
        rec.log("metrics/success_rate", rr.Scalars(self._successes / record.trial))
        if not math.isnan(record.kernel_size):
            rec.log("metrics/kernel_size", rr.Scalars(record.kernel_size))
        if record.n_centers is not None:  # a decoder without centres has no dictionary size
            rec.log("metrics/n_centers", rr.Scalars(float(record.n_centers)))

    def _log_status(self, frame: AnalysisFrame) -> None:
        """Why the planes are empty (e.g. fewer than 3 states yet), where the planes would be."""
        self._status_shown = True
        self.rec.log(
            "projection/status",
            rr.Points2D(
                [[self._grid / 2.0, self._grid / 2.0]],
                radii=[0.0],
                labels=[f"no plane yet: {frame.status}"],
                show_labels=True,
                colors=[styles.HIGHLIGHT],
            ),
        )

    def _log_frame(self, frame: AnalysisFrame, record: TrialRecord, *, attribution: AttributionSnapshot | None) -> None:
        """The trial's Fig. 3 planes: Q images, policy and every state's marks, in image pixel coordinates."""
        self._last_frame = frame
        plane = _Plane.of(frame)
        self.rec.log("projection/agreement", rr.Scalars(frame.agreement))  # on the trial timeline (set above)
        if self._status_shown:
            self.rec.log("projection/status", rr.Clear(recursive=False))
            self._status_shown = False
        if not self._axes_logged:
            self._log_axes(plane.gx, plane.gy)
        self._log_axis_names_and_ticks(frame, plane)
        lo, hi = _q_range(frame.q_images)
        for k, name in enumerate(self.action_names):
            self._log_q_image(f"projection/q/{part(name)}", frame, k, plane, lo=lo, hi=hi)
        self._log_colorbar_values(plane, lo=lo, hi=hi)
        self._log_policy(frame)
        pixels = plane.to_pixels(frame.projected_states)
        self._log_states(frame, pixels)
        if attribution is not None and len(attribution.labels) == len(pixels):
            self._log_attribution_halos(attribution, pixels)
        if styles.uses_paper_markers(frame.n_actions):
            self._log_failures_paper(frame, pixels, size=plane.u)
        else:
            self._log_failures_crosses(frame, pixels, size=plane.u)
        if self._ground_truth and len(self._lapses) >= len(pixels):
            self._log_lapses(pixels)
        self._log_current(pixels[-1], trial=record.trial, size=plane.u)

    def _log_q_image(self, path: str, frame: AnalysisFrame, k: int, plane: _Plane, *, lo: float, hi: float) -> None:
        """Action ``k``'s Q image on the shared scale [lo, hi], its labelled contours and their ticks on the scale."""
        rec, gx, gy, u = self.rec, plane.gx, plane.gy, plane.u
        image = np.ascontiguousarray(frame.q_images[k][::-1], dtype=np.float32)
        rec.log(
            f"{path}/image", rr.DepthImage(image, meter=1.0, colormap="viridis", depth_range=[lo, hi], draw_order=0.0)
        )
        lines = [line for line in frame.contours[k] if len(line.points) > 1]
        rec.log(
            f"{path}/contours",
            rr.LineStrips2D(
                [plane.to_pixels(line.points) for line in lines],
                colors=[(255, 255, 255, 200)],
                radii=[-0.75],
                draw_order=1.0,
            ),
        )
        # The contour levels as ticks on the colour scale, with their values.
        levels = sorted({line.level for line in frame.contours[k]})
        heights = [(hi - level) / (hi - lo) * gy for level in levels]
        rec.log(
            f"{path}/levels",
            rr.LineStrips2D(
                [[[gx + 3.0 * u, y], [gx + 8.0 * u, y]] for y in heights],
                colors=[styles.HIGHLIGHT],
                radii=[-0.9],
                draw_order=1.0,
            ),
        )
        rec.log(
            f"{path}/levels/values",
            rr.Points2D(
                [
                    left_aligned(gx + 10.0 * u, y, f"{level:.2f}", char=2.0 * u)
                    for y, level in zip(heights, levels, strict=True)
                ],
                radii=[0.0],
                labels=[f"{level:.2f}" for level in levels],
                show_labels=True,
                colors=[styles.LABEL],
            ),
        )

    def _log_colorbar_values(self, plane: _Plane, *, lo: float, hi: float) -> None:
        """The shared Q scale's two ends, as values beside the colour bar (its gradient is logged once)."""
        gx, gy, u = plane.gx, plane.gy, plane.u
        ends = [f"Q {hi:.2f}", f"Q {lo:.2f}"]
        self.rec.log(
            "projection/colorbar/values",
            rr.Points2D(
                [
                    left_aligned(gx + 3.0 * u, -8.0 * u, ends[0], char=2.0 * u),
                    left_aligned(gx + 3.0 * u, gy + 8.0 * u, ends[1], char=2.0 * u),
                ],
                radii=[0.0],
                labels=ends,
                show_labels=True,
                colors=[styles.LABEL],
            ),
        )

    def _log_policy(self, frame: AnalysisFrame) -> None:
        """The partition (argmax Q), each region in its action's colour (the ``projection`` annotation context)."""
        self.rec.log(
            "projection/policy",
            rr.SegmentationImage(policy_classes(frame.policy, frame.n_actions), opacity=0.45, draw_order=0.0),
        )

    def _log_states(self, frame: AnalysisFrame, pixels: np.ndarray) -> None:
        """The states of successful trials: outlined discs in their target's colour."""
        # Many states: smaller discs, so that they do not bury each other.
        radius = styles.STATE.size_points * (1.0 if len(pixels) <= 200 else 0.75)
        ok = frame.success
        self.rec.log(
            "projection/states/outline",
            rr.Points2D(pixels[ok], radii=[-(radius + 1.2)], colors=[styles.STATE_OUTLINE], draw_order=2.0),
        )
        self.rec.log(
            "projection/states/fill",
            rr.Points2D(
                pixels[ok], class_ids=frame.targets[ok] + 1, radii=[-radius], draw_order=2.1, show_labels=False
            ),
        )

    def _log_attribution_halos(self, attribution: AttributionSnapshot, pixels: np.ndarray) -> None:
        """A halo behind each failure in the colour of its causal verdict (``app.experiment.verdicts``)."""
        labels = np.asarray(attribution.labels)
        chosen = np.flatnonzero(labels != TrialLabel.SUCCESS)
        colors = [
            styles.with_alpha(
                styles.verdict_color(word_of(labels[i])),
                styles.HALO_ALPHA,
            )
            for i in chosen
        ]
        self.rec.log(
            "projection/attribution",
            rr.Points2D(pixels[chosen], radii=[-styles.ATTRIBUTION.size_points], colors=colors, draw_order=1.8),
        )

    def _log_failures_paper(self, frame: AnalysisFrame, pixels: np.ndarray, *, size: float) -> None:
        """Two targets: missed A trials as the paper's stars, missed B trials as its filled dots."""
        rec = self.rec
        failed, targets = ~frame.success, frame.targets
        missed_a = pixels[failed & (targets == 0)]
        # One (n, points, 2) array per batch: Rerun converts it in one go (a list of strips costs ~0.1 ms each).
        stars = missed_a[:, None, :] + styles.STAR_OUTLINE[None] * 3.2 * size
        rec.log(
            "projection/failures/missed_a",
            rr.LineStrips2D(
                np.concatenate([stars, stars]),
                colors=[styles.OUTLINE] * len(stars) + [self.colors[0]] * len(stars),
                radii=[-2.6] * len(stars) + [-1.3] * len(stars),
                draw_order=3.0,
            ),
        )
        missed_b = pixels[failed & (targets == 1)]
        rec.log(
            "projection/failures/missed_b/outline",
            rr.Points2D(
                missed_b, radii=[-(styles.MISSED_B.size_points + 1.2)], colors=[styles.OUTLINE], draw_order=3.0
            ),
        )
        rec.log(
            "projection/failures/missed_b/fill",
            rr.Points2D(
                missed_b,
                radii=[-styles.MISSED_B.size_points],
                colors=[self.colors[-1 if len(self.colors) < 2 else 1]],
                draw_order=3.1,
            ),
        )

    def _log_failures_crosses(self, frame: AnalysisFrame, pixels: np.ndarray, *, size: float) -> None:
        """More than two targets: every missed trial as a cross in its target's colour, outlined."""
        chosen = np.flatnonzero(~frame.success)
        arm = 2.2 * size
        crosses = (pixels[chosen][:, None, None, :] + styles.CROSS[None] * arm).reshape(-1, 2, 2)
        palette = np.asarray(self.colors, dtype=np.uint8)
        outline = np.broadcast_to(np.asarray(styles.OUTLINE, dtype=np.uint8), (len(crosses), 3))
        self.rec.log(
            "projection/failures/missed",
            rr.LineStrips2D(
                np.concatenate([crosses, crosses]),
                colors=np.concatenate([outline, palette[frame.targets[chosen]].repeat(len(styles.CROSS), axis=0)]),
                radii=np.repeat(np.array([-2.2, -1.1], dtype=np.float32), len(crosses)),
                draw_order=3.0,
            ),
        )

    def _log_lapses(self, pixels: np.ndarray) -> None:
        """The ground-truth lapses of the simulated subject, as centre dots."""
        lapsed = np.asarray(self._lapses[: len(pixels)], dtype=bool)
        self.rec.log(
            "projection/lapses",
            rr.Points2D(pixels[lapsed], radii=[-styles.LAPSE.size_points], colors=[styles.OUTLINE], draw_order=3.5),
        )

    def _log_current(self, current: np.ndarray, *, trial: int, size: float) -> None:
        """The selected trial's state, ringed black and white and labelled."""
        ring = current + styles.RING * 6.0 * size
        self.rec.log(
            "projection/current",
            rr.LineStrips2D(
                [ring, ring],
                colors=[styles.OUTLINE, styles.HIGHLIGHT],
                radii=[-2.4, -1.1],
                labels=["", f"trial {trial}"],
                show_labels=True,
                draw_order=4.0,
            ),
        )

    def _log_axis_names_and_ticks(self, frame: AnalysisFrame, plane: _Plane) -> None:
        """Per frame: the axis names with their shares (``AnalysisFrame.axis_labels``) beside the image, and the
        tick values along its bottom and left edges (``AnalysisFrame.ticks``, the report's Fig. 3 draws the same)."""
        gx, gy, u = plane.gx, plane.gy, plane.u
        self.rec.log(
            "projection/axes",
            rr.Points2D(
                # x's name below the ticks; y's above the image's top left corner, clear of its tick labels
                [[gx / 2.0, gy + 7.0 * u], [19.0 * u, -6.0 * u]],
                radii=[0.0],
                labels=list(frame.axis_labels),
                show_labels=True,
                colors=[styles.HIGHLIGHT],
            ),
        )
        (x_values, x_labels), (y_values, y_labels) = frame.ticks()
        x0, _, y0, _ = frame.extent
        below = plane.to_pixels(np.column_stack([x_values, np.full(x_values.size, y0)])) + np.array([0.0, 3.0 * u])
        left = plane.to_pixels(np.column_stack([np.full(y_values.size, x0), y_values])) - np.array([4.0 * u, 0.0])
        self.rec.log(
            "projection/axes/ticks",
            rr.Points2D(
                np.vstack([below, left]),
                radii=[0.0],
                labels=[*x_labels, *y_labels],
                show_labels=True,
                colors=[styles.HIGHLIGHT],
            ),
        )

    def _log_axes(self, gx: int, gy: int) -> None:
        """The colour scale's gradient beside the image (once: it carries forward)."""
        rec = self.rec
        self._axes_logged = True
        u = max(gx, gy) / 128.0
        # Depth 0 reads as "no depth": the gradient runs over (0, 1].
        gradient = np.linspace(1.0, 1.0 / _COLORBAR_STEPS, _COLORBAR_STEPS, dtype=np.float32)[:, None].repeat(2, 1)
        rec.log(
            "projection/colorbar/bar",
            rr.Transform3D(translation=[gx + 4.0 * u, 0.0, 0.0], scale=[3.0 * u, gy / _COLORBAR_STEPS, 1.0]),
        )
        rec.log(
            "projection/colorbar/bar/image",
            rr.DepthImage(
                gradient, meter=1.0, colormap="viridis", depth_range=[1.0 / _COLORBAR_STEPS, 1.0], draw_order=0.0
            ),
        )
