"""Replay over epochs and Monte Carlo runs with a held-out test set (app.experiment.epochs, rlbmi replay)."""

from __future__ import annotations

import csv
import os
import socket
import time
from collections import Counter
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from conftest import rrd_verify
from rerun.chunk import RrdReader

from app.cli.main import main
from app.cli.parser import EPOCH_ATTRIBUTION
from app.experiment.epochs import (
    ATTRIBUTION_CHOICES,
    TEST,
    TRAIN,
    EpochEnd,
    EpochPlan,
    EpochTrial,
    epoch_loop,
    heldout_split,
    summarize,
)
from app.experiment.replay import replay_session
from app.recordings.examples import synthetic_recording, write_example_nwb
from app.viz.recorder import rerun_binary
from app.viz.styles import line_color

ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"


def _small(n_trials: int = 48, seed: int = 0):
    return synthetic_recording(n_trials=n_trials, n_units=12, n_targets=4, seed=seed, depth_hz=6.0)


def _collect(recording, plan, settings=None) -> tuple[list[EpochTrial], list[EpochEnd]]:
    trials, ends = [], []
    for item in epoch_loop(recording, plan, decoder_settings=settings):
        (trials if isinstance(item, EpochTrial) else ends).append(item)
    return trials, ends


def _write_npz(path: Path, recording) -> Path:
    np.savez(path, states=recording.states, targets=np.array(recording.target_labels)[recording.targets])
    return path


def test_epochs_and_runs_bookkeeping() -> None:
    recording = _small()
    plan = EpochPlan(epochs=3, runs=2, test_fraction=0.25, seed=4)
    trials, ends = _collect(recording, plan)
    n_test = 12  # ceil(0.25 * 48)
    n_train = 48 - n_test
    assert len(trials) == 2 * 3 * n_train and len(ends) == 2 * 3
    for run in (1, 2):
        mine = [t for t in trials if t.run == run]
        assert [t.trial for t in mine] == list(range(1, 3 * n_train + 1))  # numbered over the run's epochs
        per_epoch = [sorted(t.file_trial for t in mine if t.epoch == e) for e in (1, 2, 3)]
        assert per_epoch[0] == per_epoch[1] == per_epoch[2]  # every epoch presents every training trial once
        orders = [[t.file_trial for t in mine if t.epoch == e] for e in (1, 2, 3)]
        assert orders[0] != orders[1] != orders[2]  # a new order per epoch
        run_ends = [e for e in ends if e.run == run]
        assert [e.epoch for e in run_ends] == [1, 2, 3] and [e.last for e in run_ends] == [False, False, True]
        for end in run_ends:
            train = [t for t in mine if t.epoch == end.epoch]
            (score_train, score_test) = end.scores
            assert (score_train.split, score_train.n) == (TRAIN, n_train)
            assert score_train.success == sum(t.success for t in train) / n_train
            assert (score_test.split, score_test.n) == (TEST, n_test)
            assert score_test.success == sum(t.success for t in end.test_trials) / n_test
            assert {t.split for t in end.test_trials} == {TEST}
            assert {t.trial for t in end.test_trials} == {end.trial} == {train[-1].trial}
    test_1 = {t.file_trial for t in ends[0].test_trials}
    test_2 = {t.file_trial for t in ends[3].test_trials}
    assert test_1 != test_2  # each run draws its own split
    assert not test_1 & {t.file_trial for t in trials if t.run == 1}
    summary = summarize([s for e in ends for s in e.scores])
    assert [(s.epoch, s.split) for s in summary] == [(e, s) for e in (1, 2, 3) for s in (TRAIN, TEST)]
    first = [s.success for e in ends if e.epoch == 1 for s in e.scores if s.split == TRAIN]
    assert summary[0].mean == pytest.approx(np.mean(first))
    assert (summary[0].low, summary[0].high) == (min(first), max(first))


def test_the_order_per_run_is_kept_over_epochs_and_the_file_order_is_the_single_pass() -> None:
    recording = _small()
    trials, _ = _collect(recording, EpochPlan(epochs=3, order="run", seed=1))
    orders = [[t.file_trial for t in trials if t.epoch == e] for e in (1, 2, 3)]
    assert orders[0] == orders[1] == orders[2] != sorted(orders[0])
    single = EpochPlan()
    assert single.single_pass and single.trial_order == "file"
    trials, _ = _collect(recording, single)
    replayed = replay_session(recording)
    assert [t.file_trial for t in trials] == list(range(1, 49))
    assert [t.action for t in trials] == [t.action for t in replayed.trials]
    assert [t.td_error for t in trials] != [] and [t.td_error for t in trials] == [t.td_error for t in replayed.trials]


def test_the_held_out_trials_are_stratified_and_never_learned_from() -> None:
    recording = _small(n_trials=60)
    train, test = heldout_split(recording.targets, 0.2, seed=3)
    assert Counter(recording.targets[test].tolist()) == {0: 3, 1: 3, 2: 3, 3: 3}  # 60 trials, 15 per target
    assert sorted([*train, *test]) == list(range(60))
    plan = EpochPlan(epochs=4, runs=2, test_fraction=0.2, seed=3)
    for item in epoch_loop(recording, plan):
        if isinstance(item, EpochEnd):
            centers = item.decoder.centers
            held = recording.states[[t.file_trial - 1 for t in item.test_trials]]
            # The dictionary holds every training state (no quantization) and no held-out one.
            assert item.decoder.n_centers == item.trial
            assert not any(np.any(np.all(centers == x, axis=1)) for x in held)


def test_epsilon_decays_every_n_epochs_as_the_lab_code() -> None:
    recording = _small()
    plan = EpochPlan(epochs=5, epsilon_decay_epochs=2, seed=0)
    settings = {"epsilon": 0.2, "epsilon_decay": 0.5}
    rates = [
        e.decoder.epsilon_ for e in epoch_loop(recording, plan, decoder_settings=settings) if isinstance(e, EpochEnd)
    ]
    # Decays at the start of epochs 2 and 4: epochs 1..5 run at 0.2, 0.1, 0.1, 0.05, 0.05.
    assert rates == pytest.approx([0.2, 0.1, 0.1, 0.05, 0.05])


def test_a_synthetic_dataset_is_learned_to_95_percent_within_10_epochs() -> None:
    recording = synthetic_recording()  # 800 trials, 98 units, 8 cosine-tuned targets
    plan = EpochPlan(epochs=10, test_fraction=0.2, seed=0)
    _, ends = _collect(recording, plan)
    train = [e.scores[0].success for e in ends]
    test = [e.scores[1].success for e in ends]
    assert train[0] < 0.5  # one pass is far from what the data allow
    assert max(train) >= 0.95
    assert test[-1] > test[0] + 0.2  # the held-out curve rises too


def test_same_seed_same_tables_byte_for_byte_and_another_seed_differs(tmp_path: Path) -> None:
    source = _write_npz(tmp_path / "small.npz", _small())
    outputs = []
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        metrics, summary = tmp_path / f"{name}.csv", tmp_path / f"{name}-summary.csv"
        args = ["replay", str(source), "--epochs", "3", "--runs", "2", "--test-fraction", "0.25", "--seed", str(seed)]
        args += ["--epsilon", "0.1", "--tie-breaking", "random", "--headless"]
        assert main([*args, "--metrics", str(metrics), "--summary", str(summary)]) == 0
        outputs.append((metrics.read_bytes(), summary.read_bytes()))
    assert outputs[0] == outputs[1]
    assert outputs[0][0] != outputs[2][0] and outputs[0][1] != outputs[2][1]
    with open(tmp_path / "a.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0])[:5] == ["run", "epoch", "split", "file_trial", "trial"]
    assert Counter((r["run"], r["split"]) for r in rows) == {
        ("1", "train"): 108,
        ("1", "test"): 36,
        ("2", "train"): 108,
        ("2", "test"): 36,
    }
    with open(tmp_path / "a-summary.csv", newline="") as handle:
        summary_rows = list(csv.DictReader(handle))
    assert list(summary_rows[0]) == ["run", "epoch", "split", "success", "n"]
    assert len(summary_rows) == 2 * 3 * 2
    for row in summary_rows:
        cells = [r for r in rows if (r["run"], r["epoch"], r["split"]) == (row["run"], row["epoch"], row["split"])]
        assert int(row["n"]) == len(cells)
        assert float(row["success"]) == sum(int(r["success"]) for r in cells) / len(cells)


def test_the_recording_has_epoch_and_run_timelines_and_every_runs_curves(tmp_path: Path) -> None:
    source = _write_npz(tmp_path / "small.npz", _small(n_trials=24))
    rrd = tmp_path / "epochs.rrd"
    args = ["replay", str(source), "--epochs", "2", "--runs", "2", "--test-fraction", "0.25", "--headless"]
    assert main([*args, "--save", str(rrd), "--grid-size", "16"]) == 0
    assert rrd_verify(rrd).returncode == 0
    runs_by_entity: dict[str, set[int]] = {}
    epochs_by_entity: dict[str, list[int]] = {}
    for chunk in RrdReader(rrd).stream():
        if "epoch" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        path = chunk.entity_path
        epochs_by_entity.setdefault(path, []).extend(batch.column("epoch").to_pylist())
        if "run" in chunk.timeline_names:
            runs_by_entity.setdefault(path, set()).update(batch.column("run").to_pylist())
    for split in ("train", "test"):
        for run in (1, 2):
            assert sorted(epochs_by_entity[f"/epochs/success/{split}/run_{run}"]) == [1, 2]
        assert sorted(epochs_by_entity[f"/epochs/success/{split}/mean"]) == [1, 2]
    assert runs_by_entity["/metrics/success"] == {1}  # only the first run is drawn trial by trial
    assert sorted(epochs_by_entity["/projection/policy"]) == [1, 2]  # Fig. 3 at the end of each epoch
    # The held-out trials on the plane with each epoch's Fig. 3: one box per held-out trial (ceil(0.25 * 24) = 6),
    # in its target's class; each run's line in the palette's colour, the same in both splits.
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path == "/projection/states/heldout":
            batch = chunk.to_record_batch()
            assert [len(c) for c in batch.column("Boxes2D:centers").to_pylist()] == [6] * batch.num_rows
            assert [len(h) for h in batch.column("Boxes2D:half_sizes").to_pylist()] == [6] * batch.num_rows
    assert sorted(epochs_by_entity["/projection/states/heldout"]) == [1, 2]
    for split in ("train", "test"):
        for run in (1, 2):
            color = _static(rrd, f"/epochs/success/{split}/run_{run}", "SeriesLines:colors")
            r, g, b = line_color(run - 1)
            assert color == [(r << 24) | (g << 16) | (b << 8) | 255]
    every = tmp_path / "every.rrd"
    assert main([*args, "--save", str(every), "--grid-size", "16", "--draw-runs", "all"]) == 0
    trials_by_run: dict[int, list[int]] = {}
    for chunk in RrdReader(every).stream():
        if chunk.entity_path == "/metrics/success" and "run" in chunk.timeline_names:
            batch = chunk.to_record_batch()
            for run, trial in zip(batch.column("run").to_pylist(), batch.column("trial").to_pylist(), strict=True):
                trials_by_run.setdefault(run, []).append(trial)
    # 18 training trials x 2 epochs per run; run 2 continues the trial timeline after run 1.
    assert sorted(trials_by_run[1]) == list(range(1, 37)) and sorted(trials_by_run[2]) == list(range(37, 73))


def _static(path: Path, entity: str, column: str) -> object:
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity and not chunk.timeline_names:
            batch = chunk.to_record_batch()
            if column in batch.schema.names:
                return batch.column(column).to_pylist()[0]
    raise AssertionError(f"no static {column} on {entity}")


def test_rlbmi_replay_over_epochs_of_the_example_nwb_and_bad_plans(tmp_path: Path, capsys) -> None:
    source = write_example_nwb(tmp_path / "example.nwb", n_trials=40, seed=1)
    assert main(["replay", str(source), "--epochs", "3", "--test-fraction", "0.25", "--headless"]) == 0
    out = capsys.readouterr().out
    assert "train: epoch 3 success mean" in out and "test: epoch 3 success mean" in out
    bad = [
        (["--test-fraction", "0.01"], "cannot hold out"),
        (["--kernel-size", "20", "--kernel-size-rule", "lab"], "kernel_size_rule 'lab'"),
    ]
    for extra, fragment in bad:
        assert main(["replay", str(source), "--epochs", "2", "--headless", *extra]) == 2
        err = capsys.readouterr().err
        assert fragment in err and err.count("\n") == 1


@pytest.mark.parametrize("decoder", ["linear", "mlp", "supervised"])
def test_every_decoder_replays_over_epochs_runs_and_a_held_out_test(tmp_path: Path, capsys, decoder: str) -> None:
    data = _write_npz(tmp_path / "d.npz", _small(n_trials=60))
    summaries = []
    for name in ("a", "b"):  # the same seed twice: the same curves
        table, summary = tmp_path / f"m-{name}.csv", tmp_path / f"s-{name}.csv"
        args = ["replay", str(data), "--decoder", decoder, "--epochs", "3", "--runs", "2", "--test-fraction", "0.25"]
        assert main([*args, "--headless", "--metrics", str(table), "--summary", str(summary)]) == 0
        summaries.append(summary.read_text())
    with table.open() as handle:
        rows = list(csv.DictReader(handle))
    assert {(r["run"], r["epoch"]) for r in rows} == {(str(r), str(e)) for r in (1, 2) for e in (1, 2, 3)}
    assert Counter(r["split"] for r in rows) == {"train": 2 * 3 * 45, "test": 2 * 3 * 15}
    assert summaries[0] == summaries[1]
    assert "test: epoch 3 success mean" in capsys.readouterr().out
    assert main(["replay", str(data), "--decoder", decoder, "--protocol", "lab2022", "--headless"]) == 2
    assert "are Q-KTD's" in capsys.readouterr().err


def test_attribution_is_on_each_runs_last_epoch_by_default_on_every_epoch_or_none_when_asked(tmp_path: Path) -> None:
    source = _write_npz(tmp_path / "small.npz", _small(n_trials=24))
    table = tmp_path / "m.csv"
    args = ["replay", str(source), "--epochs", "2", "--runs", "2", "--headless", "--metrics", str(table)]

    def judged_rows(*flags: str) -> list[tuple[dict[str, str], bool]]:
        assert main([*args, *flags]) == 0
        with open(table, newline="") as handle:
            rows = list(csv.DictReader(handle))
        assert len(rows) == 2 * 2 * 24
        cells = ("attribution", "attribution_causal", "p_user", "p_user_causal")
        return [(row, all(row[c] != "" for c in cells)) for row in rows]

    for row, judged in judged_rows():  # the default: each run's last epoch
        assert judged == (row["epoch"] == "2" and row["success"] == "0"), row
    rows = judged_rows("--attribution", "every-epoch")
    assert [int(r["trial"]) for r, _ in rows if r["run"] == "1"] == list(range(1, 49))  # in order, run by run
    for row, judged in rows:
        assert judged == (row["success"] == "0"), row
    assert {row["attribution"] for row, _ in judged_rows("--attribution", "none")} == {""}


def test_the_flag_s_choices_are_the_plan_s() -> None:
    assert EPOCH_ATTRIBUTION == ATTRIBUTION_CHOICES and EpochPlan().attribution == "last-epoch"


def _vulkan_available() -> bool:
    return any(any(Path(folder).glob("*.json")) for folder in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d"))


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("CI") and (not _vulkan_available() or not Path(rerun_binary()).exists()),
    reason="the real viewer needs a Vulkan driver (mesa-vulkan-drivers, installed by .ci/run)",
)
def test_the_real_viewer_opens_an_epoch_recording_without_view_errors(tmp_path: Path, monkeypatch) -> None:
    from rerun.experimental import ViewerClient

    source = _write_npz(tmp_path / "small.npz", _small(n_trials=24))
    rrd = tmp_path / "epochs.rrd"
    args = ["replay", str(source), "--epochs", "3", "--runs", "2", "--test-fraction", "0.25", "--headless"]
    assert main([*args, "--save", str(rrd), "--grid-size", "16", "--draw-runs", "all"]) == 0
    monkeypatch.setenv("PATH", os.pathsep.join([str(Path(rerun_binary()).parent), os.environ.get("PATH", "")]))
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True)
    try:
        viewer.open(str(rrd.resolve()))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            state = viewer.get_state()
            if len(state.views) >= 10:
                break
            time.sleep(1.0)
        viewer.set_time("epoch", sequence=2, play_state="paused")
        time.sleep(4.0)
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "viewer-replay-epochs.png"
        viewer.save_screenshot(str(shot))
        state = viewer.get_state()
        reports = [(v, r.summary) for v in state.views for r in v.reports]
    finally:
        viewer.quit()
    assert len(state.views) >= 10
    assert reports == []
    image = matplotlib.image.imread(shot)
    assert image.shape[0] > 500 and float(np.std(image[..., :3])) > 0.05
