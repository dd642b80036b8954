"""Every kind of recording opened in the real viewer, and the web viewer in a light and a dark browser.

The native viewer runs headless (``rerun.experimental.ViewerClient``, Vulkan on the CPU through lavapipe): each
recording (a run with 2 and with 8 targets, a replay, an epochs replay with and without held-out trials, a
comparison, a study, a live session) is opened in one viewer shared by the module, shot at 1920x1080 at its last
trial, and every view's own error reports are asserted empty; every tab of a run is made active in turn
(through the blueprint's ``active_tab``) and shot too. The web viewer is opened in headless Chromium driven
over its DevTools protocol, with ``prefers-color-scheme`` emulated light and dark, and the URL ``--serve`` prints
(its theme pinned to dark): the page must hold the app's full-size canvas, not an error text, and the shot must
show the dark theme's background in both browsers.

Small recordings (few trials, small grids) keep the module within a few minutes on 2 cores. Skipped, with the
reason, where Vulkan or Chromium is missing (``.ci/run`` installs both).
"""

from __future__ import annotations

import copy
import os
import subprocess
import time
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from browser import CANVAS_PROBE, Browser, chromium_binary
from conftest import free_port, read_table, vulkan_available, write_eight_target_npz
from live_rig import scenario_session  # first: it names LSLAPICFG before pylsl loads

from app.cli.main import main
from app.runs.options import RunOptions
from app.study.summary import LearningCurve
from app.viz.recorder import rerun_binary, web_viewer_url
from app.viz.study import write_recording

ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"

needs_viewer = pytest.mark.skipif(
    not os.environ.get("CI") and (not vulkan_available() or not Path(rerun_binary()).exists()),
    reason="the real viewer needs a Vulkan driver (mesa-vulkan-drivers, installed by .ci/run)",
)
needs_chromium = pytest.mark.skipif(
    not os.environ.get("CI") and chromium_binary() is None,
    reason="the web viewer test needs Chromium (apt-get install chromium, done by .ci/run)",
)


def _run(*args: str | Path) -> None:
    assert main([str(a) for a in args]) == 0, args


def _live(path: Path) -> None:
    """A live session over LSL (paper-exp2's subject streamed at 20x), saved as it runs, ended after 12 trials."""
    metrics = path.with_suffix(".csv")
    options = RunOptions(save=path, metrics=metrics, grid_size=24, headless=True)
    with scenario_session(options, speed=20.0):
        deadline = time.monotonic() + 120  # the table grows a row per trial as the session runs
        while time.monotonic() < deadline and (not metrics.exists() or len(read_table(metrics)) < 12):
            time.sleep(0.2)
        assert len(read_table(metrics)) >= 12


def _study(path: Path) -> None:
    """A study's recording: two conditions' learning curves (mean and interval over seeds) and its summary."""
    trials = np.arange(1, 21)
    curves = []
    for k, condition in enumerate(("kernel_size=1", "kernel_size=2")):
        mean = np.clip(0.4 + 0.02 * (k + 1) * trials, 0.0, 1.0)
        curves.append(LearningCurve("paper-exp2", condition, trials, mean, mean - 0.1, np.minimum(mean + 0.1, 1), 4))
    table = "| source | condition | runs |\n|---|---|---|\n| paper-exp2 | kernel_size=1 | 4 |"
    assert write_recording(path, curves, summary_markdown=f"# Study\n\n{table}") == path


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, tuple[Path, str, int, int, str]]:
    """kind -> (recording, timeline, the time shot, views expected at least, a view name of its own layout)."""
    folder = tmp_path_factory.mktemp("viewer")
    eight = write_eight_target_npz(folder / "eight.npz", trials=24, units=12)
    two = write_eight_target_npz(folder / "two.npz", trials=12, units=8, labels=["A", "B"] * 4)
    save = {kind: folder / f"{kind}.rrd" for kind in ("run2", "run8", "replay", "epochs", "epochs1", "compare")}
    small = ["--headless", "--grid-size", "24"]
    _run("run", "--scenario", "paper-exp1", "--trials", "6", *small, "--save", save["run2"])
    _run("run", "--scenario", "cortex-center-out", "--trials", "10", *small, "--save", save["run8"])
    _run("replay", eight, *small, "--save", save["replay"])
    epochs = ["--epochs", "3", "--runs", "2", "--quiet"]
    _run("replay", eight, *epochs, "--test-fraction", "0.34", *small, "--save", save["epochs"])
    _run("replay", two, "--epochs", "2", "--quiet", *small, "--save", save["epochs1"])
    _run("compare", "--decoders", "qktd,linear,mlp,supervised", "--recording", two, *small, "--save", save["compare"])
    _study(folder / "study.rrd")
    _live(folder / "live.rrd")
    return {
        "run2": (save["run2"], "trial", 6, 12, "Arm"),
        "run8": (save["run8"], "trial", 10, 12, "Arm"),
        "replay": (save["replay"], "trial", 24, 12, "Legend"),
        "epochs": (save["epochs"], "epoch", 3, 14, "Success per epoch: held-out test trials"),
        "epochs1": (save["epochs1"], "epoch", 2, 14, "Success per epoch: held-out test trials"),
        "compare": (save["compare"], "trial", 12, 16, "Running success"),
        "study": (folder / "study.rrd", "trial", 20, 2, "paper-exp2: success per trial"),
        "live": (folder / "live.rrd", "trial", 12, 8, "Legend"),
    }


@pytest.fixture(scope="module")
def viewer():
    """One headless native viewer for the module (each start costs seconds on 2 cores)."""
    from rerun.experimental import ViewerClient

    path = os.environ.get("PATH", "")
    os.environ["PATH"] = os.pathsep.join([str(Path(rerun_binary()).parent), path])  # spawn looks it up there
    client = ViewerClient.spawn(headless=True, port=free_port(), hide_welcome_screen=True)
    try:
        yield client
    finally:
        client.quit()
        os.environ["PATH"] = path


def assert_picture(shot: Path) -> np.ndarray:
    """A 1920x1080 shot with something drawn in it (not one flat colour)."""
    image = matplotlib.image.imread(shot)
    assert image.shape[:2] == (1080, 1920) and float(np.std(image[..., :3])) > 0.05, shot
    return image


KINDS = ("run2", "run8", "replay", "epochs", "epochs1", "compare", "study", "live")


@pytest.mark.slow
@needs_viewer
@pytest.mark.parametrize("kind", KINDS)
def test_the_real_viewer_opens_every_kind_of_recording_without_view_errors(kind, recordings, viewer) -> None:
    path, timeline, at, min_views, own_view = recordings[kind]
    viewer.close("all")
    viewer.open(str(path.resolve()))
    state = viewer.get_state()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and state.loading:
        time.sleep(0.5)
        state = viewer.get_state()
    # Every recording has the app's id: the viewer would keep the layout of the one opened before.
    viewer.run_command("recording.reset_blueprint_to_default")
    while time.monotonic() < deadline and not any(own_view in v.name for v in state.views):
        time.sleep(0.5)
        state = viewer.get_state()
    assert any(own_view in v.name for v in state.views), [v.name for v in state.views]
    viewer.set_time(timeline, sequence=at, play_state="paused")
    time.sleep(3.0)
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / f"viewer-kind-{kind}.png"
    viewer.save_screenshot(str(shot))
    state = viewer.get_state()
    reports = [(v.name, r.summary) for v in state.views for r in v.reports]
    assert reports == []
    assert len(state.views) >= min_views, [v.name for v in state.views]
    assert_picture(shot)


@pytest.mark.slow
@needs_viewer
def test_every_tab_of_a_run_shows_without_view_errors(recordings, viewer) -> None:
    """Each tab of each Tabs container (Summary, About, Q readout, Events, the series tabs) made active in turn, by
    writing the container's ``active_tab`` into the recording's blueprint, and shot: the tabs behind the first are
    looked at too."""
    path, timeline, at, _, own_view = recordings["run2"]
    viewer.close("all")
    viewer.open(str(path.resolve()))
    viewer.run_command("recording.reset_blueprint_to_default")
    deadline = time.monotonic() + 60
    state = viewer.get_state()
    while time.monotonic() < deadline and (state.loading or not any(own_view in v.name for v in state.views)):
        time.sleep(0.5)
        state = viewer.get_state()
    viewer.set_time(timeline, sequence=at, play_state="paused")
    names = {str(v.view_id): v.name for v in state.views}
    blueprint = viewer.get_blueprint().blueprint
    tabs = {
        container: parts["ContainerBlueprint"]["contents"]
        for container, parts in blueprint.items()
        if parts.get("ContainerBlueprint", {}).get("container_kind") == "Tabs"
    }
    shown, reports = [], []
    ARTIFACTS.mkdir(exist_ok=True)
    for container, children in tabs.items():
        for child in children:
            changed = copy.deepcopy(blueprint)
            changed[container]["ContainerBlueprint"]["active_tab"] = child
            viewer.set_blueprint(changed, of="recording")
            time.sleep(2.0)
            name = names.get(child.rsplit("/", 1)[-1], child)
            shot = ARTIFACTS / f"viewer-tab-{''.join(c if c.isalnum() else '_' for c in name)[:40]}.png"
            viewer.save_screenshot(str(shot))
            assert_picture(shot)
            shown.append(name)
            reports += [(name, v.name, r.summary) for v in viewer.get_state().views for r in v.reports]
    assert {"Summary", "About", "Q readout", "Events"} <= set(shown), shown
    assert reports == []


def _web_viewer(rrd: Path):
    """``rerun FILE --web-viewer`` on free ports: (the server, its grpc port, its web port)."""
    grpc, web = free_port(), free_port()
    server = subprocess.Popen(
        [rerun_binary(), str(rrd), "--web-viewer", "--web-viewer-port", str(web), "--port", str(grpc)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    return server, grpc, web


@pytest.mark.slow
@needs_chromium
def test_the_web_viewer_opens_dark_in_a_light_and_a_dark_browser(recordings) -> None:
    if not os.environ.get("CI"):
        pytest.importorskip("websocket", reason="websocket-client (the dev extra) drives Chromium")
    path = recordings["run2"][0]
    server, grpc, web = _web_viewer(path)
    try:
        url = web_viewer_url("127.0.0.1", grpc_port=grpc, web_port=web)
        assert "theme=dark" in url
        for scheme in ("light", "dark"):
            with Browser() as browser:
                browser.color_scheme(scheme)
                browser.open(url)
                time.sleep(25.0)  # the WebAssembly app loads and draws (SwiftShader: slow)
                ARTIFACTS.mkdir(exist_ok=True)
                shot = browser.screenshot(ARTIFACTS / f"web-viewer-{scheme}.png")
                page = browser.evaluate(CANVAS_PROBE)
            assert page["scheme"] == scheme  # the emulation took: the page saw the browser's theme
            assert page["canvas"] == [1920, 1080], page  # the app's canvas, full size: no error page
            image = assert_picture(shot)
            # The dark theme's panels (near black) fill most of the page whatever the browser's theme: grey labels
            # and the colours chosen for a dark background stay readable.
            dark_share = float(np.mean(image[..., :3].max(axis=2) < 0.15))
            assert dark_share > 0.5, f"{scheme} browser: only {dark_share:.0%} of the page is dark"
    finally:
        server.terminate()
        server.wait(timeout=10)
