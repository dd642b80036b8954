"""rlbmi compare: decoders side by side on the same trials, the recording read back, the table and the PNGs."""

from __future__ import annotations

import csv
import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from app.cli.main import main
from app.experiment.compare import CRITERION, Criterion, parse_decoders
from app.experiment.scenarios import get_scenario
from app.recordings import load_recording
from app.runs.compare import run_comparison
from app.viz import styles
from app.viz.paths import part
from app.viz.recorder import rerun_binary
from tests.conftest import rrd_verify


def write_npz(path: Path, *, n: int = 16, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    targets = np.arange(n) % 2
    rates = np.where(
        np.arange(8)[None, :] < 4, 10.0 + 8.0 * (targets[:, None] == 0), 10.0 + 8.0 * (targets[:, None] == 1)
    )
    np.savez(path, states=rng.poisson(rates).astype(np.float64), targets=np.array(["A", "B"])[targets])
    return path


def test_trials_to_criterion_by_hand() -> None:
    # Windows of 4: trials 1-4 -> 0.5, 2-5 -> 0.75, 3-6 -> 0.75, 4-7 -> 1.0: 0.8 is first reached at trial 7.
    assert Criterion(0.8, 4).first_trial([0, 1, 0, 1, 1, 1, 1]) == 7
    assert Criterion(0.8, 4).first_trial([1, 1, 1, 1]) == 4
    assert Criterion(0.8, 4).first_trial([1, 0, 1, 0, 1, 0]) is None
    assert Criterion(0.8, 10).first_trial([1, 1, 1, 1, 0]) is None  # fewer trials than the window: not reached
    assert CRITERION.first_trial([]) is None
    # The default criterion: 16 of the last 20. A decoder that learns late is told from one that learns early.
    early = [True] * 30
    late = [False] * 10 + [True] * 20
    assert CRITERION.first_trial(early) == 20 and CRITERION.first_trial(late) == 10 + 16
    rate = CRITERION.running_rate(late)
    assert np.isnan(rate[:19]).all() and rate[19] == 10 / 20 and rate[-1] == 1.0
    with pytest.raises(ValueError, match="window"):
        Criterion(0.8, 0)


def test_parse_decoders_refuses_unknown_repeated_or_no_names() -> None:
    assert parse_decoders("qktd, mlp,supervised") == ("qktd", "mlp", "supervised")
    for text, message in (("qktd,svm", "unknown decoder svm"), ("mlp,mlp", "named twice"), (" , ", "no decoder")):
        with pytest.raises(ValueError, match=message):
            parse_decoders(text)


def test_on_a_replay_every_decoder_sees_the_same_states_on_one_projection(tmp_path) -> None:
    recording = load_recording(write_npz(tmp_path / "s.npz"))
    comparison = run_comparison(["qktd", "linear", "mlp", "supervised"], recording=recording, grid_size=12)
    assert comparison.replay and comparison.action_names == recording.action_names
    first = comparison.runs[0]
    for run in comparison.runs[1:]:
        for a, b in zip(first.session.trials, run.session.trials, strict=True):
            assert np.array_equal(a.state, b.state) and a.target == b.target
        for trial, frame in first.frames.items():
            other = run.frames[trial]
            assert frame.ready == other.ready
            if frame.ready:  # the same projection: same mean, basis and grid, bit for bit
                assert np.array_equal(frame.basis, other.basis) and np.array_equal(frame.xs, other.xs)
                assert np.array_equal(frame.projected_states, other.projected_states)
        # Hindsight attribution reads the states: with the same states, the same trials are blamed on the user.
        assert {t for t, a in first.attribution.hindsight.items() if a.is_user} >= {
            t for t, a in run.attribution.hindsight.items() if a.is_user and t in first.attribution.hindsight
        }
    rows = {row.decoder: row for row in comparison.rows()}
    assert not rows["supervised"].reinforcement and "not RL" in rows["supervised"].label
    for row, run in zip(comparison.rows(), comparison.runs, strict=True):
        assert row.successes == sum(t.success for t in run.session.trials) and row.n_trials == 16
        assert row.user_failures + row.decoder_failures + row.undetermined_failures == 16 - row.successes
    assert "not RL" in comparison.table() and "same recorded states" in comparison.handling()


def test_on_a_scenario_each_decoder_runs_its_own_loop_with_the_same_seed() -> None:
    scenario = get_scenario("paper-exp1").with_overrides(n_trials=5)
    comparison = run_comparison(["qktd", "mlp"], scenario=scenario, seed=4, frames=False)
    qktd, mlp = (run.session for run in comparison.runs)
    assert [t.target for t in qktd.trials] == [t.target for t in mlp.trials]  # same target order
    assert np.array_equal(qktd.trials[0].state, mlp.trials[0].state)  # same subject: the same first state
    assert qktd.decoder.name == "qktd" and mlp.decoder.name == "mlp"
    assert "own closed loop with seed 4" in comparison.handling()
    with pytest.raises(ValueError, match="a scenario or a recording"):
        run_comparison(["qktd"])


def _entities(path: Path) -> set[str]:
    return set(RrdReader(path).stream().collect().schema().entity_paths())


def _text(path: Path, entity: str) -> str:
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            column = next(n for n in batch.schema.names if n.endswith(":text"))
            return str(batch.column(column).to_pylist()[-1][0])
    raise AssertionError(f"{entity} not in {path}")


def test_compare_cli_records_every_decoder_side_by_side_and_writes_the_figures(tmp_path, capsys) -> None:
    data = write_npz(tmp_path / "session.npz", n=12)
    rrd, out = tmp_path / "compare.rrd", tmp_path / "figures"
    args = ["compare", "--decoders", "qktd,mlp,supervised", "--recording", str(data)]
    assert main([*args, "--headless", "--save", str(rrd), "--out", str(out), "--grid-size", "16"]) == 0
    printed = capsys.readouterr().out
    assert "supervised LDA (not RL)" in printed and "same recorded states" in printed
    assert rrd_verify(rrd).returncode == 0
    entities = _entities(rrd)
    for name in ("qktd", "mlp", "supervised"):
        # The session recording's table of layers, under each decoder's root.
        for entity in ("q/A/image", "q/B/image", "q/A/contours", "policy", "states/fill", "attribution/rings"):
            assert f"/decoders/{name}/{entity}" in entities
        assert f"/decoders/{name}/current" in entities and f"/decoders/{name}/axes/values" in entities
        for series in ("success", "running_success", "q/A"):
            assert f"/series/{series}/{name}" in entities
    assert "/series/td_error/qktd" in entities and "/series/td_error/supervised" not in entities  # no TD error
    summary = _text(rrd, "/summary")
    assert "supervised LDA (not RL)" in summary and "| **no** |" in summary
    # The summary is whole from the first trial on (static), one table row per decoder, the criterion stated.
    assert all(not c.timeline_names for c in RrdReader(rrd).stream() if c.entity_path == "/summary")
    assert sum(line.startswith("| ") for line in summary.splitlines()) == 1 + 3
    assert "running success over the last 20 trials >= 0.8" in summary
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == [
        "compare-session_npz-seed0-fig2.png",
        "compare-session_npz-seed0-fig3-mlp.png",
        "compare-session_npz-seed0-fig3-qktd.png",
        "compare-session_npz-seed0-fig3-supervised.png",
    ]
    with open(out / "compare-session_npz-seed0-summary.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["decoder"] for r in rows] == ["qktd", "mlp", "supervised"] and rows[2]["reinforcement"] == "0"
    counts = ("successes", "user_failures", "decoder_failures", "undetermined_failures")
    assert all(sum(int(r[c]) for c in counts) == 12 for r in rows)


def test_decoder_flags_on_the_command_line(tmp_path, capsys) -> None:
    metrics = tmp_path / "m.csv"
    assert main(["run", "--scenario", "paper-exp1", "--trials", "4", "--decoder", "supervised", "--headless",
                 "--metrics", str(metrics)]) == 0  # fmt: skip
    assert "not a reinforcement learner" in capsys.readouterr().out
    with open(metrics, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["td_error"] for r in rows] == [""] * 4 and [r["n_centers"] for r in rows] == [""] * 4
    assert main(["run", "--decoder", "mlp", "--kernel-size", "3", "--headless"]) == 2
    assert "--kernel-size does not apply to the mlp decoder" in capsys.readouterr().err
    assert main(["run", "--shrinkage", "0.2", "--headless"]) == 2  # the default decoder is Q-KTD
    assert main(["compare", "--decoders", "qktd,svm", "--headless"]) == 2
    assert "unknown decoder svm" in capsys.readouterr().err
    data = write_npz(tmp_path / "s.npz")
    assert main(["replay", str(data), "--decoder", "mlp", "--hidden-sizes", "4x3", "--headless"]) == 0
    assert "MLP Q" in capsys.readouterr().out
    assert main(["report", "--scenario", "paper-exp1", "--trials", "6", "--decoders", "linear,qktd", "--out",
                 str(tmp_path / "r"), "--grid-size", "16"]) == 0  # fmt: skip
    assert len(list((tmp_path / "r").glob("compare-paper-exp1-seed0-fig3-*.png"))) == 2


def _vulkan_available() -> bool:
    return any(any(Path(folder).glob("*.json")) for folder in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d"))


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("CI") and (not _vulkan_available() or not Path(rerun_binary()).exists()),
    reason="the real viewer needs a Vulkan driver (mesa-vulkan-drivers, installed by .ci/run)",
)
def test_the_real_viewer_opens_the_comparison_without_view_errors(tmp_path, monkeypatch) -> None:
    from rerun.experimental import ViewerClient

    monkeypatch.setenv("PATH", os.pathsep.join([str(Path(rerun_binary()).parent), os.environ.get("PATH", "")]))
    rrd = tmp_path / "compare.rrd"
    data = write_npz(tmp_path / "session.npz", n=10)
    args = ["compare", "--decoders", "qktd,linear,mlp,supervised", "--recording", str(data), "--grid-size", "32"]
    assert main([*args, "--headless", "--save", str(rrd)]) == 0
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True)
    expected_views = 4 * 3 + 3 + 2 + 2  # per decoder 2 Q views and the policy; series; summary, about
    try:
        viewer.open(str(rrd.resolve()))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(viewer.get_state().views) < expected_views:
            time.sleep(1.0)
        viewer.set_time("trial", sequence=8, play_state="paused")
        time.sleep(4.0)
        state = viewer.get_state()
        reports = [(v, r.summary) for v in state.views for r in v.reports]
    finally:
        viewer.quit()
    assert len(state.views) >= expected_views
    assert reports == []


def _stars(path: Path, entity: str) -> list[np.ndarray]:
    """Every star logged on ``entity`` (a LineStrips2D), centred on its centre and scaled to radius 1."""
    stars = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        column = next((n for n in batch.schema.names if n.endswith(":strips")), None)
        for strips in batch.column(column).to_pylist() if column else ():
            for strip in strips or ():
                points = np.asarray(strip, dtype=np.float64)
                centre = points[:-1].mean(axis=0)  # the last point closes the outline
                stars.append((points - centre) / np.linalg.norm(points[0] - centre))
    return stars


def test_the_comparison_escapes_names_and_draws_the_star_as_the_recording_does(tmp_path) -> None:
    rng = np.random.default_rng(0)
    targets = np.arange(20) % 2
    rates = 10.0 + 6.0 * (targets[:, None] == (np.arange(6)[None, :] < 3))
    data = tmp_path / "names.npz"
    np.savez(data, states=rng.poisson(rates).astype(np.float64), targets=np.array(["left hand", "a/b"])[targets])
    compared, replayed = tmp_path / "compare.rrd", tmp_path / "replay.rrd"
    common = ["--headless", "--grid-size", "12"]
    assert main(["compare", "--decoders", "qktd,mlp", "--recording", str(data), *common, "--save", str(compared)]) == 0
    assert main(["replay", str(data), *common, "--save", str(replayed)]) == 0
    ours, theirs = _entities(compared), _entities(replayed)
    actions = load_recording(data).action_names
    assert set(actions) == {"left hand", "a/b"}
    for action in actions:
        escaped = part(action)
        assert f"/projection/q/{escaped}/image" in theirs  # the recording's path part ...
        for name in ("qktd", "mlp"):  # ... is the comparison's
            assert f"/decoders/{name}/q/{escaped}/image" in ours and f"/decoders/{name}/q/{escaped}/contours" in ours
            assert f"/series/q/{escaped}/{name}" in ours
    assert not any(e.startswith(("/decoders/qktd/q/a/b", "/series/q/a/b")) for e in ours)  # "a/b" stayed one part
    # One star outline, its top point up on screen (image y points down), in both recordings.
    outline = styles.STAR_OUTLINE
    assert np.allclose(outline[0], [0.0, -1.0]) and np.allclose(outline[-1], outline[0])
    assert outline[:, 1].argmin() == 0 and np.allclose(outline[:-1].mean(axis=0), 0.0)
    for path, entity in ((compared, "/decoders/qktd/failures/missed_a"), (replayed, "/projection/failures/missed_a")):
        stars = _stars(path, entity)
        assert stars, entity
        for star in stars:
            np.testing.assert_allclose(star, outline, atol=1e-4, err_msg=entity)
