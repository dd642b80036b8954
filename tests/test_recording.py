"""The Rerun recording: written only when asked, read back with Rerun's own reader, opened in the real viewer."""

from __future__ import annotations

import dataclasses
import os
import time
from collections import defaultdict
from pathlib import Path

import matplotlib.image
import numpy as np
import pybullet_data
import pytest
import rerun as rr
import rerun.urdf as rru
from conftest import free_port, read_table, rrd_series, rrd_verify, vulkan_available, write_eight_target_npz
from rerun.chunk import RrdReader
from rerun.encodings import ChannelDatatype

from app.analysis.projection import ProjectionTracker
from app.cli.main import main
from app.experiment.records import AttributionSnapshot
from app.experiment.scenarios import SCENARIOS
from app.runs.options import RunOptions
from app.runs.pipeline import run_recorded
from app.runs.sources import ScenarioSource
from app.viz import styles
from app.viz.blueprint import build_blueprint
from app.viz.data import DataView
from app.viz.layers import LegendContext, layers_for, view_contents
from app.viz.paths import COLLISION_MESHES
from app.viz.recorder import rerun_binary
from app.viz.recording import SessionRecorder, policy_classes, scenario_events, verdicts_of
from app.viz.series import MOVING_WINDOW_TRIALS, rows_for
from app.viz.styles import check_action_count
from decoder import QKTD
from sim import LapseConfig
from sim.arm import KUKA_URDF

ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, list[dict[str, str]]]:
    folder = tmp_path_factory.mktemp("recording")
    rrd, metrics = folder / "exp1.rrd", folder / "exp1.csv"
    args = ["run", "--scenario", "paper-exp1", "--seed", "2", "--headless", "--save", str(rrd)]
    assert main([*args, "--metrics", str(metrics), "--grid-size", "64"]) == 0
    return rrd, read_table(metrics)


def rows_on(path: Path, entity: str, timeline: str, column: str) -> list[tuple[object, object]]:
    """(index, value) of every row of ``entity``'s ``column`` that has the ``timeline`` index."""
    out = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or timeline not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        if column not in batch.schema.names:
            continue
        out += list(zip(batch.column(timeline).to_pylist(), batch.column(column).to_pylist(), strict=True))
    return out


def static_value(path: Path, entity: str, column: str) -> object:
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity and not chunk.timeline_names:
            batch = chunk.to_record_batch()
            if column in batch.schema.names:
                return batch.column(column).to_pylist()[0]
    raise AssertionError(f"no static {column} on {entity}")


def rgba(packed: int) -> tuple[int, int, int, int]:
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255, packed & 255)


def test_headless_without_save_records_nothing_and_never_calls_rerun(tmp_path, monkeypatch) -> None:
    def forbidden(*args, **kwargs):
        raise AssertionError("a Rerun logging call was made on a headless run")

    monkeypatch.setattr(rr.RecordingStream, "log", forbidden)
    monkeypatch.setattr(rr.RecordingStream, "send_columns", forbidden)
    monkeypatch.setattr("app.analysis.projection.ProjectionTracker.frame", forbidden)
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--scenario", "paper-exp1", "--headless", "--metrics", "m.csv"]) == 0
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["m.csv"]


def test_rerun_off_records_nothing(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("RERUN", "off")
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--scenario", "paper-exp1", "--save", "x.rrd"]) == 0
    assert list(tmp_path.iterdir()) == []


def test_the_recording_holds_the_views_and_the_metrics(recorded) -> None:
    rrd, rows = recorded
    store = RrdReader(rrd).stream().collect()
    schema = store.schema()
    paths = set(schema.entity_paths())
    ctx = LegendContext(("A", "B"), ("left", "right"), styles.target_colors(("left", "right")))
    # Every layer of the planes' table, its legend swatch, and every series of the series table.
    from_tables = [f"/projection/{path}" for layer in layers_for(ctx) for path in layer.paths(ctx)]
    from_tables += [f"/legend/{layer.path}/0" for layer in layers_for(ctx) if layer.swatch is not None]
    from_tables += [f"/{path}" for row in rows_for(ctx) for path in row.paths(ctx)]
    assert "/projection/attribution/rings" in from_tables and "/metrics/success_rate/moving" in from_tables
    assert "/projection/agreement" in from_tables
    for entity in (
        *from_tables,
        "/description",
        "/events",
        "/readout",
        "/data/rates/image",
        "/projection/colorbar/bar/image",
        "/legend/targets/labels",
        "/legend/markers/labels",
        "/world/targets/A",
        "/world/leds",
        "/arm/joints/lbr_iiwa_joint_1",
        "/summary",
    ):
        assert entity in paths, entity
    assert {"trial", "time"} <= {c.name for c in schema.index_columns()}

    # One value per trial, equal to the metrics table.
    n = len(rows)
    success = rrd_series(rrd, "/metrics/success")
    assert sorted(success) == list(range(1, n + 1))
    for row in rows:
        k = int(row["trial"])
        assert success[k] == [[1.0 if row["success"] == "1" else -1.0]]
        assert rrd_series(rrd, "/metrics/td_error")[k] == [[float(row["td_error"])]]
        assert rrd_series(rrd, "/metrics/q/left")[k] == [[float(row["q_left"])]]
        assert rrd_series(rrd, "/metrics/n_centers")[k] == [[float(row["n_centers"])]]
    # One analysis frame per trial once the projection exists (3 states).
    images = rrd_series(rrd, "/projection/q/left/image")
    assert sorted(images) == list(range(3, n + 1))
    assert all(len(v) == 1 for v in images.values())
    # The arm moves on every trial: many frames of joint transforms per trial on the time timeline, and on the
    # trial timeline one per trial, where the reach ended (not home).
    joints = rrd_series(rrd, "/arm/joints/lbr_iiwa_joint_2")
    assert sorted(joints) == list(range(0, n + 1)) and all(len(joints[k]) == 1 for k in joints)
    on_time = rows_on(rrd, "/arm/joints/lbr_iiwa_joint_2", "time", "Transform3D:quaternion")
    assert len(on_time) >= 30 * n
    assert sorted(rrd_series(rrd, "/events")) == list(range(1, n + 1))
    # Who failed, causally, counted as the table says; the summary closes the recording at the last trial.
    users = rrd_series(rrd, "/attribution/failures/user")
    assert users[n] == [[float(sum(r["attribution_causal"] == "user" for r in rows))]]
    assert sorted(rrd_series(rrd, "/summary")) == [n]
    # The three "who failed" series add up to the failures at every trial (undetermined ones are not left out).
    kinds = ("user", "decoder", "undetermined")
    counts = {kind: rrd_series(rrd, f"/attribution/failures/{kind}") for kind in kinds}
    for k in counts["user"]:
        failed = sum(r["success"] != "1" for r in rows[:k])
        assert sum(counts[kind][k][0][0] for kind in kinds) == failed, k
    undetermined = sum(r["attribution_causal"] == "undetermined" for r in rows)
    assert counts["undetermined"][n] == [[float(undetermined)]]
    # The data view reaches the last trial (it is redrawn every few trials, and at the end).
    (buffer,) = dict(rows_on(rrd, "/data/rates/image", "trial", "DepthImage:buffer"))[n]
    assert np.frombuffer(bytes(buffer), dtype=np.float32).size == n * 14  # 14 units x every trial


def test_rrd_verify_accepts_the_recording(recorded) -> None:
    rrd, _ = recorded
    result = rrd_verify(rrd)
    assert result.returncode == 0, result.stderr


def viewer_screenshots(rrd: Path, trials: list[int], stem: str, *, min_views: int) -> tuple[int, list, list[Path]]:
    """Open ``rrd`` in the real viewer (headless, 1920x1080) and shoot it at each trial of the ``trial`` timeline:
    (views, each view's error reports at any trial, the PNG files in artifacts/)."""
    from rerun.experimental import ViewerClient

    viewer = ViewerClient.spawn(headless=True, port=free_port(), hide_welcome_screen=True)
    shots, reports = [], []
    try:
        viewer.open(str(rrd.resolve()))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(viewer.get_state().views) < min_views:
            time.sleep(1.0)
        ARTIFACTS.mkdir(exist_ok=True)
        for trial in trials:
            viewer.set_time("trial", sequence=trial, play_state="paused")
            time.sleep(4.0)
            shot = ARTIFACTS / f"viewer-{stem}-trial{trial}.png"
            viewer.save_screenshot(str(shot))
            shots.append(shot)
            state = viewer.get_state()
            reports += [(trial, v, r.summary) for v in state.views for r in v.reports]
        views = len(state.views)
    finally:
        viewer.quit()
    return views, reports, shots


needs_viewer = pytest.mark.skipif(
    not os.environ.get("CI") and (not vulkan_available() or not Path(rerun_binary()).exists()),
    reason="the real viewer needs a Vulkan driver (mesa-vulkan-drivers, installed by .ci/run)",
)


def assert_picture(shot: Path) -> None:
    image = matplotlib.image.imread(shot)
    assert image.shape[:2] == (1080, 1920) and float(np.std(image[..., :3])) > 0.05


@pytest.mark.slow
@needs_viewer
def test_the_real_viewer_shows_two_targets_without_view_errors(recorded, monkeypatch) -> None:
    # ViewerClient.spawn looks the viewer up on PATH: this interpreter's, activated venv or not.
    monkeypatch.setenv("PATH", os.pathsep.join([str(Path(rerun_binary()).parent), os.environ.get("PATH", "")]))
    rrd, rows = recorded
    views, reports, shots = viewer_screenshots(rrd, [2, len(rows) // 2, len(rows)], "paper-exp1", min_views=18)
    assert views >= 18  # arm, legend, 4 texts, 2 Q + policy, 8 series views, data
    assert reports == []
    for shot in shots:
        assert_picture(shot)


@pytest.mark.slow
@needs_viewer
def test_the_real_viewer_shows_eight_targets_without_view_errors(eight_targets, monkeypatch) -> None:
    monkeypatch.setenv("PATH", os.pathsep.join([str(Path(rerun_binary()).parent), os.environ.get("PATH", "")]))
    rrd, rows = eight_targets
    views, reports, shots = viewer_screenshots(rrd, [3, len(rows)], "replay-eight-targets", min_views=24)
    assert views >= 24  # legend, 4 texts, policy + 8 Q views, 9 series views, data
    assert reports == []
    for shot in shots:
        assert_picture(shot)


@pytest.mark.parametrize(
    ("flag", "name", "axes"), [("kernel-pca", "KERNEL PCA", "kernel PC 1"), ("lda", "LDA", "LD 1")]
)
def test_other_projections_are_recorded_too_and_the_summary_names_them(tmp_path, flag, name, axes) -> None:
    rrd = tmp_path / "other.rrd"
    args = ["run", "--scenario", "paper-exp1", "--trials", "12", "--headless", "--projection", flag]
    assert main([*args, "--grid-size", "24", "--save", str(rrd)]) == 0
    images = rrd_series(rrd, "/projection/q/right/image")
    assert sorted(images) == list(range(3, 13))
    assert rrd_verify(rrd).returncode == 0
    (summary,) = [text for _, text in rows_on(rrd, "/summary", "trial", "TextDocument:text")]
    assert f"Every plane view uses **{name}** ({axes} (" in summary[0]
    assert "Targets told apart from the plane's two coordinates alone" in summary[0]
    names = next(labels for _, labels in rows_on(rrd, "/projection/axes/names", "trial", "Points2D:labels"))
    assert names[0].startswith(f"{axes} (") and names[0].endswith("var)")


# ------------------------------------------------------------------ the picture (issue 11)
def test_the_trial_timeline_shows_each_reach_and_the_led_it_lit(recorded) -> None:
    rrd, rows = recorded
    home = dict(rows_on(rrd, "/arm/joints/lbr_iiwa_joint_1", "trial", "Transform3D:quaternion"))[0]
    ends = dict(rows_on(rrd, "/arm/joints/lbr_iiwa_joint_1", "trial", "Transform3D:quaternion"))
    by_action: dict[str, set] = defaultdict(set)
    for row in rows:
        end = ends[int(row["trial"])]
        assert not np.allclose(end, home, atol=1e-3), "the trial timeline shows the arm at home"
        by_action[row["action"]].add(tuple(np.round(np.ravel(end), 4)))
    assert len(by_action["left"]) == len(by_action["right"]) == 1  # one reach per decoded target
    assert by_action["left"] != by_action["right"]
    # LEDs on the trial timeline: the trial's target lit, the other dim.
    leds = dict(rows_on(rrd, "/world/leds", "trial", "Ellipsoids3D:colors"))
    for row in rows:
        colors = [rgba(c)[:3] for c in leds[int(row["trial"])]]
        lit = 0 if row["target"] == "left" else 1
        assert colors[lit] == styles.target_colors(("left", "right"))[lit]
        assert colors[1 - lit] == styles.dimmed(styles.target_colors(("left", "right"))[1 - lit], 0.22)
    # Before there are 3 states the planes say why they are empty.
    status = dict(rows_on(rrd, "/projection/status", "trial", "Points2D:labels"))
    assert sorted(status) == [1, 2] and all("not enough states" in status[k][0] for k in (1, 2))
    texts = [t for _, t in rows_on(rrd, "/events", "trial", "TextLog:text")]
    assert any("target A LED on (red)" in t[0] for t in texts) and any("target B LED on (green)" in t[0] for t in texts)


def test_colours_come_from_one_place_in_the_recording(recorded) -> None:
    rrd, _ = recorded
    assert styles.target_colors(("left", "right")) == (styles.RED, styles.GREEN)
    for name, color in (("left", styles.RED), ("right", styles.GREEN)):
        assert rgba(static_value(rrd, f"/metrics/q/{name}", "SeriesLines:colors")[0])[:3] == color
    fills = static_value(rrd, "/legend/states/outline/0", "Points2D:colors")
    assert [rgba(c)[:3] for c in fills] == [styles.RED, styles.GREEN]
    assert rgba(static_value(rrd, "/metrics/success", "SeriesPoints:colors")[0])[:3] == styles.SUCCESS_INDEX


def test_one_colour_per_target_in_every_task() -> None:
    names = ("right", "up", "left", "down")
    center_out_4 = dict(zip(names, styles.target_colors(names), strict=True))
    assert center_out_4["left"] == styles.RED and center_out_4["right"] == styles.GREEN  # as in the two-target task
    eight = [f"deg{round(45 * k):03d}" for k in range(8)]
    colors = dict(zip(eight, styles.target_colors(eight), strict=True))
    assert colors["deg180"] == styles.RED and colors["deg000"] == styles.GREEN and len(set(colors.values())) == 8
    assert styles.target_colors(("x", "y", "z"))[:2] == (styles.RED, styles.GREEN)  # a replay: A red, B green
    assert len(set(styles.target_colors([f"t{k}" for k in range(300)]))) == 300


def test_the_arm_view_hides_the_collision_meshes_and_frames_the_task() -> None:
    tree = rru.UrdfTree.from_file_path(Path(pybullet_data.getDataPath()) / KUKA_URDF, entity_path_prefix="arm")
    links = [tree.root_link()] + [tree.get_joint_child(j) for j in tree.joints()]
    collision = [p for link in links for p in tree.get_collision_geometry_paths(link)]
    visual = [p for link in links for p in tree.get_visual_geometry_paths(link)]
    assert collision and all(p.startswith(f"/{COLLISION_MESHES}/") for p in collision)
    assert visual and not any(p.startswith(f"/{COLLISION_MESHES}/") for p in visual)
    blueprint = build_blueprint(("left", "right"))
    arm_view = blueprint.root_container.contents[0].contents[0]
    assert arm_view.name == "Arm" and f"- {COLLISION_MESHES}/**" in arm_view.contents
    # Up to 8 targets every Q view at once, in a grid, the policy beside it; beyond, the Q views are tabs.
    many = build_blueprint([f"T{k}" for k in range(8)], arm=False)
    projection = many.root_container.contents[1].contents[0]
    assert [type(c).__name__ for c in projection.contents] == ["Grid", "Spatial2DView"]
    assert len(projection.contents[0].contents) == 8 and projection.contents[0].grid_columns == 4
    more = build_blueprint([f"T{k}" for k in range(9)], arm=False).root_container.contents[1].contents[0]
    assert [type(c).__name__ for c in more.contents] == ["Spatial2DView", "Tabs"]


LABELS = ["a", "a/b", "c d", "é", "E", "SE", "S", "SW"]


@pytest.fixture(scope="module")
def eight_targets(tmp_path_factory) -> tuple[Path, list[dict[str, str]]]:
    folder = tmp_path_factory.mktemp("eight")
    data = write_eight_target_npz(folder / "eight.npz", trials=20, units=16, labels=LABELS)
    rrd, metrics = folder / "eight.rrd", folder / "eight.csv"
    args = ["replay", str(data), "--headless", "--save", str(rrd), "--metrics", str(metrics), "--grid-size", "24"]
    assert main(args) == 0
    return rrd, read_table(metrics)


def test_labels_with_slashes_spaces_and_unicode_are_escaped_in_entity_paths(eight_targets) -> None:
    rrd, rows = eight_targets
    paths = set(RrdReader(rrd).stream().collect().schema().entity_paths())
    for label in LABELS:
        escaped = rr.escape_entity_path_part(label)
        assert f"/projection/q/{escaped}/image" in paths and f"/metrics/q/{escaped}" in paths
        values = rrd_series(rrd, f"/metrics/q/{escaped}")
        assert [values[int(r["trial"])] for r in rows] == [[[float(r[f"q_{label}"])]] for r in rows]
    assert "/projection/q/a/b/image" not in paths  # "a/b" did not become a child of "a"
    assert len(rrd_series(rrd, "/projection/q/a/image")) == len(
        rrd_series(rrd, f"/projection/q/{rr.escape_entity_path_part('a/b')}/image")
    )
    assert rrd_verify(rrd).returncode == 0


def test_more_than_255_targets_get_wider_class_ids_and_too_many_are_refused(tmp_path) -> None:
    n = 300
    classes = policy_classes(np.array([[0, 254], [255, 299]]), n)
    assert classes.dtype == np.uint16 and classes.tolist() == [[256, 300], [1, 255]]  # rows flipped, no wrap
    assert policy_classes(np.zeros((2, 2), dtype=np.int64), 2).dtype == np.uint8
    with pytest.raises(ValueError, match="at most 65534"):
        check_action_count(70_000)
    rng = np.random.default_rng(0)
    decoder = QKTD(n_actions=n, kernel_size=5.0)
    tracker = ProjectionTracker("pca", grid_size=8)
    for k in range(4):
        state = rng.normal(10.0, 3.0, size=6)
        decoder.update(state, 280 + k, 1.0)
        tracker.observe(state, target=280 + k, success=True)
    frame = tracker.frame(decoder, trial=4)
    rec = rr.RecordingStream("rlbmi-test", recording_id="wide")
    rec.save(str(tmp_path / "wide.rrd"))
    rec.set_time("trial", sequence=4)
    names = [f"t{k}" for k in range(n)]
    recorder = SessionRecorder(rec, action_names=names, target_labels=names, arm=None, description="wide")
    recorder._log_frame(frame, type("Record", (), {"trial": 4})(), attribution=None)
    rec.flush()
    rec.disconnect()
    formats = [f for _, f in rows_on(tmp_path / "wide.rrd", "/projection/policy", "trial", "SegmentationImage:format")]
    assert formats and formats[0][0]["channel_datatype"] == ChannelDatatype.U16.value


def test_scenario_events_lapses_and_uncertain_attributions_are_shown(tmp_path) -> None:
    base = SCENARIOS["reorganization"]
    subject = dataclasses.replace(
        base.subject,
        reorganization=dataclasses.replace(base.subject.reorganization, at_trial=4),
        lapses=LapseConfig(rate=0.5, mean_run_trials=1.5, engaged_from_start=2),
    )
    scenario = dataclasses.replace(base, n_trials=10, subject=subject)
    assert scenario_events(scenario) == ((5, "reorganization: 50% of the channels go silent, 20% swap their tuning"),)
    rrd, table = tmp_path / "events.rrd", tmp_path / "events.csv"
    options = RunOptions(save=rrd, headless=True, grid_size=16, metrics=table, progress=False)
    run_recorded(ScenarioSource(scenario, 3), options=options)
    rows = read_table(table)
    # The reorganization: a line in the events log and a marker on the success series, at its trial.
    texts: dict[int, list[str]] = defaultdict(list)
    for trial, text in rows_on(rrd, "/events", "trial", "TextLog:text"):
        texts[trial] += text
    assert any("reorganization" in t for t in texts[5]) and not any("reorganization" in t for t in texts[4])
    assert [k for k, _ in rows_on(rrd, "/metrics/events/scenario", "trial", "Scalars:scalars")] == [5]
    # Ground-truth lapses: on the success series and, in the plane, one centre dot per lapsed trial so far.
    lapsed = [int(r["trial"]) for r in rows if r["lapse"] == "1"]
    assert lapsed, "the scenario should lapse"
    assert [k for k, _ in rows_on(rrd, "/metrics/lapse", "trial", "Scalars:scalars")] == lapsed
    dots = dict(rows_on(rrd, "/projection/lapses", "trial", "Points2D:positions"))
    assert len(dots[10]) == len(lapsed)
    # The first failures are judged on too few states: their rings and glyphs say undetermined, not a verdict.
    glyphs = {k: v for k, v in rows_on(rrd, "/projection/attribution/glyphs", "trial", "Points2D:labels") if v}
    colors = dict(rows_on(rrd, "/projection/attribution/glyphs", "trial", "Points2D:colors"))
    first = min(glyphs)
    assert set(glyphs[first]) == {"?"} and {rgba(c)[:3] for c in colors[first]} == {styles.UNCERTAIN}


def test_a_replay_of_more_targets_than_class_ids_is_refused_in_one_line(tmp_path, capsys, monkeypatch) -> None:
    data = write_eight_target_npz(tmp_path / "eight.npz", trials=8, units=4)
    monkeypatch.setattr("app.viz.styles.MAX_CLASS_ID", 8)  # as if 8 targets were more than uint16 holds
    assert main(["replay", str(data), "--headless"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "8 targets: the policy view draws at most 7" in err[0]


# ------------------------------------------------------------------ the tables of layers and series (issue 23)
def test_the_legend_and_the_guide_are_made_from_the_layer_table(recorded, eight_targets) -> None:
    for rrd, names in ((recorded[0], ("left", "right")), (eight_targets[0], tuple(LABELS))):
        labels = ("A", "B") if len(names) == 2 else names
        ctx = LegendContext(labels, names, styles.target_colors(names))
        shown = static_value(rrd, "/legend/markers/labels", "Points2D:labels")
        shown += static_value(rrd, "/legend/targets/labels", "Points2D:labels")
        (guide,) = static_value(rrd, "/description", "TextDocument:text")
        for layer in layers_for(ctx):
            for text in layer.legend(ctx) if layer.legend is not None else ():
                assert text in shown, text
            sentence = layer.guide(ctx) if callable(layer.guide) else layer.guide
            assert sentence in guide, sentence
        # Two targets: the paper's star and dot; more: crosses. Never both.
        assert ("missed A (star)" in shown) == (len(names) == 2) and ("missed (cross, target's colour)" in shown) == (
            len(names) > 2
        )


def test_who_failed_is_drawn_on_the_policy_view_and_the_held_out_trials_have_a_legend_row() -> None:
    names = tuple(f"deg{45 * k:03d}" for k in range(8))
    ctx = LegendContext(names, names, styles.target_colors(names), held_out=True)
    policy = view_contents("projection", ctx, view="policy")
    q_views = [view_contents("projection", ctx, view="q", action=k) for k in range(8)]
    for path in ("attribution/rings", "attribution/glyphs"):
        # In a 2x2 or 4x2 grid of small Q maps the rings buried the maps: the policy carries who failed.
        assert f"+ projection/{path}/**" in policy and not any(f"+ projection/{path}/**" in q for q in q_views)
    assert all("+ projection/failures/missed/**" in q for q in q_views)
    texts = [text for layer in layers_for(ctx) if layer.legend is not None for text in layer.legend(ctx)]
    assert "held-out trial (hollow square)" in texts and "failed: undetermined" in texts


def test_adding_a_view_is_one_row_of_the_layer_table(tmp_path, monkeypatch) -> None:
    import app.viz.layers as layers

    extra = layers.Layer(
        "extra/marks",
        "policy",
        lambda m, k: rr.Points2D(m.pixels[:1], radii=[-2.0]),
        guide="EXTRA: the first state, marked.",
        legend=lambda ctx: ("extra mark",),
        swatch=lambda at, ctx: rr.Points2D(at, radii=[-2.0]),
    )
    monkeypatch.setattr(layers, "PLANE_LAYERS", (*layers.PLANE_LAYERS, extra))
    rng = np.random.default_rng(0)
    decoder = QKTD(n_actions=2, kernel_size=5.0)
    tracker = ProjectionTracker("pca", grid_size=8)
    for k in range(4):
        state = rng.normal(10.0, 3.0, size=6)
        decoder.update(state, k % 2, 1.0)
        tracker.observe(state, target=k % 2, success=True)
    rrd = tmp_path / "extra.rrd"
    rec = rr.RecordingStream("rlbmi-test", recording_id="extra")
    rec.save(str(rrd))
    rec.set_time("trial", sequence=4)
    recorder = SessionRecorder(rec, action_names=["l", "r"], target_labels=["A", "B"], arm=None, description="x")
    recorder._log_frame(tracker.frame(decoder, trial=4), type("Record", (), {"trial": 4})(), attribution=None)
    rec.flush()
    rec.disconnect()
    paths = set(RrdReader(rrd).stream().collect().schema().entity_paths())
    assert "/projection/extra/marks" in paths and "/legend/extra/marks/0" in paths
    assert "extra mark" in static_value(rrd, "/legend/markers/labels", "Points2D:labels")
    assert "EXTRA: the first state, marked." in static_value(rrd, "/description", "TextDocument:text")[0]
    policy = build_blueprint(["l", "r"], arm=False).root_container.contents[1].contents[0].contents[1]
    assert "+ projection/extra/marks/**" in policy.contents
    q_view = build_blueprint(["l", "r"], arm=False).root_container.contents[1].contents[0].contents[0].contents[0]
    assert "+ projection/extra/marks/**" not in q_view.contents  # a "policy" row: not in the Q views


def test_more_than_two_actions_show_the_decoded_q_and_the_best_other(eight_targets) -> None:
    rrd, rows = eight_targets
    decoded = rrd_series(rrd, "/metrics/q_pair/decoded")
    best = rrd_series(rrd, "/metrics/q_pair/best_other")
    for row in rows:
        q = {label: float(row[f"q_{label}"]) for label in LABELS}
        k = int(row["trial"])
        assert decoded[k] == [[q[row["action"]]]]
        assert best[k] == [[max(v for label, v in q.items() if label != row["action"])]]
    view = build_blueprint(LABELS, arm=False).root_container.contents[1].contents[1].contents[0].contents[2]
    first = view.contents[0]  # the Q view in front shows the pair, the per-action lines are behind it
    assert first.contents == ["+ metrics/q_pair/decoded", "+ metrics/q_pair/best_other"]


def test_moving_averages_state_their_window_and_match_the_table(recorded) -> None:
    rrd, rows = recorded
    moving = rrd_series(rrd, "/metrics/success_rate/moving")
    successes = [1.0 if r["success"] == "1" else 0.0 for r in rows]
    for k in range(1, len(rows) + 1):
        window = successes[max(0, k - MOVING_WINDOW_TRIALS) : k]
        assert moving[k] == [[pytest.approx(sum(window) / len(window))]]
    name = static_value(rrd, "/metrics/success_rate/moving", "SeriesLines:names")
    assert name == [f"success rate, last {MOVING_WINDOW_TRIALS} trials"]


def test_verdicts_come_from_the_snapshot_and_are_drawn_in_colours_no_target_uses() -> None:
    snapshot = AttributionSnapshot(
        labels=np.array([0, 1, 2, 3], dtype=np.int8),
        confidence=np.array([1.0, 0.9, 0.7, 0.0]),
        user_failures=1,
        decoder_failures=1,
        decoder_success=0.5,
        separability=0.8,
        undetermined_failures=1,
    )
    assert verdicts_of(snapshot).words.tolist() == ["", "user", "decoder", "undetermined"]
    eight = styles.target_colors([f"deg{45 * k:03d}" for k in range(8)])
    okabe_ito = {(213, 94, 0), (0, 158, 115), (86, 180, 233), (230, 159, 0), (0, 114, 178), (204, 121, 167)}
    assert okabe_ito <= set(eight) and len(set(eight)) == 8
    drawn = {v.color for v in styles.VERDICTS.values()}
    assert len(drawn) == 3 and not drawn & set(eight)
    # Not only different: far from every target colour (the undetermined dark grey 110 sat 43 levels from the
    # eighth target's grey 153 and all but vanished on the dark theme).
    distance = min(float(np.abs(np.subtract(v, t)).max()) for v in drawn for t in eight)
    assert distance >= 60, distance
    assert min(styles.UNCERTAIN) >= 200  # light: it reads on the dark planes and label chips
    assert [v.glyph for v in styles.VERDICTS.values()] == ["U", "D", "?"]
    assert [styles.verdict_color(w) for w in ("user", "decoder", "undetermined")] == [
        styles.USER,
        styles.DECODER,
        styles.UNCERTAIN,
    ]


def test_the_data_view_is_the_rates_normalized_per_unit_up_to_the_cursor(tmp_path) -> None:
    rng = np.random.default_rng(3)
    rates = rng.gamma(3.0, 4.0, size=(12, 5))  # 12 trials, 5 units
    rrd = tmp_path / "data.rrd"
    rec = rr.RecordingStream("rlbmi-test", recording_id="data")
    rec.save(str(rrd))
    view = DataView(rec)
    lapses = [k in (2, 7) for k in range(12)]
    for k in range(12):
        rec.set_time("trial", sequence=k + 1)
        view.add(rates[k], lapse=lapses[k], event=k == 9)
        view.log()
    rec.flush()
    rec.disconnect()
    (buffer,) = dict(rows_on(rrd, "/data/rates/image", "trial", "DepthImage:buffer"))[8]
    shown = np.frombuffer(bytes(buffer), dtype=np.float32).reshape(5, 8)  # units x trials, up to trial 8
    seen = rates[:8].T
    expected = 1.0 + 254.0 * (seen - seen.min(1, keepdims=True)) / np.ptp(seen, axis=1, keepdims=True)
    np.testing.assert_allclose(shown, expected, rtol=1e-5)
    ticks = dict(rows_on(rrd, "/data/lapses", "trial", "LineStrips2D:strips"))
    assert len(ticks[12]) == 2 and len(ticks[6]) == 1
    events = dict(rows_on(rrd, "/data/events", "trial", "LineStrips2D:labels"))
    assert events[12] == ["reorganization"]


def test_the_q_readout_names_every_action_and_marks_the_decoded_one(eight_targets) -> None:
    rrd, rows = eight_targets
    texts = dict(rows_on(rrd, "/readout", "trial", "TextDocument:text"))
    last = rows[-1]
    text = texts[int(last["trial"])][0]
    for label in LABELS:
        assert f"| {label} |" in text
    decoded = float(last["q_" + last["action"]])
    assert f"**{decoded:+.3f}**" in text and "decoded" in text
