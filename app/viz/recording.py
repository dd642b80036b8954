"""Everything the app logs to Rerun, on two timelines: ``trial`` (sequence, from 1) and ``time`` (simulated s).

Entity paths mirror the views (target labels and action names are escaped as entity path parts, so a label
holding ``/``, spaces or any unicode stays one part):

- ``world/...``: the PyBullet arm (``arm/...``: URDF meshes from Rerun's loader, its visual meshes shown, joint
  transforms under ``arm/joints/<joint>``), the targets, their LEDs (``world/leds``) and the end-effector path.
  On ``time`` every motion frame is logged; on ``trial`` each trial holds the arm's end pose, its path and the
  LED it lit, so scrubbing trials shows every reach;
- ``projection/...``: the paper's Fig. 3 at every trial, in image pixel coordinates, one entity per row of the
  table of layers (``app.viz.layers.PLANE_LAYERS``): every action's Q image (a DepthImage with a colormap) and
  contours, the shared colour bar with its ticks, the policy partition, the plane's axes (names with their share
  of variance, numeric ticks), its title (agreement), the states, the failures, the attribution's rings and
  glyphs (drawn above every marker), the ground-truth lapses, the selected trial and, until there is a plane,
  ``projection/status`` (why it is empty);
- ``metrics/...`` and ``attribution/...``: one entity per row of the series table (``app.viz.series.SERIES_ROWS``):
  the paper's Fig. 2 (success +1/-1, TD error, Q) with moving averages, the running success rate, kernel and
  dictionary size, lapses, session events, who failed so far and the plane's agreement;
- ``data/...``: the neural data, units x trials up to the current trial (``app.viz.data``);
- ``readout``: the current trial's Q value of every action;
- ``events``: a text log of each trial (go cue, LED, decoded action, reward; lapses, scenario events);
- ``legend``: the drawn legend of every mark (``app.viz.legend``, generated from the layer table, as is the About
  text's reading guide); ``description`` and ``summary``: markdown.

The planes and the series are logged from their tables; the arm and the texts by small ``_log_*`` methods.
Timelines and path parts come from
``app.viz.paths``, the default layout from ``app.viz.blueprint``, colours and marker styles from
``app.viz.styles``. Constants and styles are logged once, statically. Every
per-trial method returns at once when the stream is disabled, before any conversion (a disabled ``rr.log``
still converts its arguments).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.urdf as rru

from app.analysis.projection import AnalysisFrame
from app.analysis.separability import separability
from app.experiment.records import ArmScene, AttributionSnapshot, TrialRecord
from app.experiment.scenarios import Scenario
from app.experiment.verdicts import word_of
from app.viz import styles
from app.viz.data import DataView
from app.viz.layers import (
    LegendContext,
    Plane,
    PlaneMarks,
    Verdicts,
    log_colorbar,
    log_plane,
    plane_agreement,
    policy_classes,
    q_range,
)
from app.viz.legend import log_legend, reading_guide
from app.viz.paths import TIME, TRIAL, part
from app.viz.series import SeriesInput, SeriesState, log_series_styles, log_series_values
from app.viz.styles import check_action_count

__all__ = ["SessionRecorder", "policy_classes", "scenario_events", "verdicts_of"]


def verdicts_of(attribution: AttributionSnapshot) -> Verdicts:
    """Each trial's verdict word from the run's attribution snapshot: "user", "decoder", "undetermined" or ""
    (a success), as ``app.experiment.verdicts`` gave it to the snapshot's labels (``word_of``)."""
    return Verdicts(np.array([str(word_of(label)) for label in np.asarray(attribution.labels)], dtype=str))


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
        self.ctx = LegendContext(self.target_labels, self.action_names, self.colors, projection)
        self._series = SeriesState()
        self._data = DataView(rec)
        self.scenario_events = {int(trial): text for trial, text in scenario_events}
        self._lapses: list[bool] = []
        self._ground_truth = True
        self._colorbar_logged = False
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
        log_series_styles(rec, self.ctx)
        log_legend(rec, self.ctx)
        if self.arm is not None:
            self._log_arm_static()

    def _log_arm_static(self) -> None:
        rec, arm = self.rec, self.arm
        assert arm is not None
        rec.log_file_from_path(arm.urdf_path, entity_path_prefix="arm", static=True)
        self._urdf = rru.UrdfTree.from_file_path(arm.urdf_path, entity_path_prefix="arm")
        # Ties the URDF's named frames to the entity tree, so the arm and the world entities share one view.
        rec.log("arm", rr.Transform3D(parent_frame="tf#/", child_frame=self._urdf.root_link().name), static=True)
        home = np.asarray(arm.home_xyz_m, dtype=np.float64)
        for k, xyz in enumerate(arm.target_xyz_m):
            label = f"{self.target_labels[k]} ({self.action_names[k]})"
            rec.log(
                f"world/targets/{part(self.target_labels[k])}",
                rr.Points3D([xyz], radii=[0.035], colors=[self.colors[k]]),
                static=True,
            )
            # The label beyond the target, away from home, so that the arm (which reaches from home) never covers it.
            away = np.asarray(xyz, dtype=np.float64) - home
            where = np.asarray(xyz) + 0.12 * away / max(float(np.linalg.norm(away)), 1e-9) + [0.0, 0.0, 0.05]
            rec.log(
                f"world/targets/{part(self.target_labels[k])}/label",
                rr.Points3D([where], radii=[0.0], labels=[label], colors=[self.colors[k]], show_labels=True),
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
            rr.Points3D([arm.home_xyz_m], radii=[0.015], colors=[(170, 170, 170)], labels=["home"], show_labels=False),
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
        self._series.update(record)
        self._lapses.append(bool(record.lapse))
        self._ground_truth = self._ground_truth and record.lapse_kind != ""
        self._log_events_and_arm(record, motion_stride=motion_stride)
        self.rec.set_time(TRIAL, sequence=record.trial)
        ready = frame is not None and frame.ready
        event = record.trial in self.scenario_events
        agreement = plane_agreement(frame) if ready else None
        log_series_values(self.rec, self.ctx, SeriesInput(record, self._series, attribution, event, agreement))
        self._log_readout(record)
        self._log_data(record, event=event)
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
            axes = frame.axis_labels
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
        self._data.log()  # the data view up to the last trial (it is otherwise redrawn every few trials)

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

    def _log_readout(self, record: TrialRecord) -> None:
        """This trial's Q value of every action at the decoded state, the decoded one (and the target) marked."""
        q = np.asarray(record.q, dtype=np.float64)
        rows = []
        for k, name in enumerate(self.action_names):
            marks = ("decoded" if k == record.action else "") + (" target" if k == record.target else "")
            value = f"**{q[k]:+.3f}**" if k == record.action else f"{q[k]:+.3f}"
            rows.append(f"| {name} | {value} | {marks.strip()} |")
        text = "\n".join(
            [f"Trial {record.trial}: Q(x, a) at its state", "", "| action | Q | |", "|---|---:|---|", *rows]
        )
        self.rec.log("readout", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))

    def _log_data(self, record: TrialRecord, *, event: bool) -> None:
        """The data view: the trial's first state joins the units x trials image (redrawn every few trials)."""
        states = np.asarray(record.states)
        if states.size == 0:
            return
        self._data.add(states.reshape(len(states), -1)[0], lapse=record.lapse, event=event)
        if self._data.due(record.trial):
            self._data.log()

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
        """The trial's Fig. 3 planes: every row of the layer table (``app.viz.layers.PLANE_LAYERS``)."""
        self._last_frame = frame
        plane = Plane.of(frame)
        if self._status_shown:
            self.rec.log("projection/status", rr.Clear(recursive=False))
            self._status_shown = False
        if not self._colorbar_logged:
            log_colorbar(self.rec, "projection", plane)
            self._colorbar_logged = True
        lo, hi = q_range(frame.q_images)
        n = len(frame.projected_states)
        lapses = np.asarray(self._lapses[:n], dtype=bool) if self._ground_truth and len(self._lapses) >= n else None
        marks = PlaneMarks(
            frame,
            plane,
            plane.to_pixels(frame.projected_states),
            self.colors,
            lo,
            hi,
            trial=record.trial,
            verdicts=None if attribution is None else verdicts_of(attribution),
            lapses=lapses,
        )
        log_plane(self.rec, "projection", marks, self.ctx)
