"""The Python API (``app.api``): the same results, bit for bit, as the commands with the same settings; its
arguments checked as the command line checks its flags; ``import app.api`` light."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import rrd_compare

from app import api

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str, cwd: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "app", *args], cwd=cwd, capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, done.stderr


def _rrd_equal(a: Path, b: Path) -> None:
    done = rrd_compare(a, b, folder=a.parent)
    assert done.returncode == 0, done.stdout + done.stderr


def _same_table(frame, path: Path, own: tuple[str, ...] = ()) -> None:
    """The API's DataFrame cell by cell against the command's CSV, each cell parsed by its own column's parser
    (``own``: columns of another table, compared as text)."""
    import pandas as pd

    from app.experiment.table import COLUMN, actions_of

    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    assert list(frame.columns) == header
    assert len(frame) == len(body)
    per_action = actions_of(header)
    for index, name in enumerate(header):
        column = None if name in own else COLUMN["q_{action}"] if name in per_action else COLUMN.get(name)
        for got, text in zip(frame[name].tolist(), (row[index] for row in body), strict=True):
            if column is None:  # an epoch column (run, epoch, split, file_trial)
                assert ("" if pd.isna(got) else str(got)) == text, name
                continue
            want = column.kind.value(column.parse(text))
            if want is None:
                assert pd.isna(got), name  # missing: pandas.NA / NaN
            else:
                assert got == want, name


def test_import_is_light() -> None:
    code = "import sys, app.api; print(sorted({'torch', 'rerun', 'pandas', 'ray'} & set(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert done.stdout.strip() == "[]"


def test_run_is_the_command_bit_for_bit(tmp_path: Path) -> None:
    result = api.run("lapses", seed=2, trials=25, step_size=0.4)
    _cli(
        "run", "--scenario", "lapses", "--seed", "2", "--trials", "25", "--step-size", "0.4",
        "--save", str(tmp_path / "cli.rrd"), "--metrics", str(tmp_path / "cli.csv"), "--quiet",
        cwd=tmp_path,
    )  # fmt: skip
    _same_table(result.trials, tmp_path / "cli.csv")
    saved = result.save(tmp_path / "api.rrd")
    _rrd_equal(saved, tmp_path / "cli.rrd")
    assert result.summary["trials"] == 25
    assert result.summary["successes"] == int(result.trials["success"].sum())
    words = list(result.trials["attribution"].dropna())
    assert [result.summary[f"{w}_failures"] for w in ("user", "decoder", "undetermined")] == [
        words.count(w) for w in ("user", "decoder", "undetermined")
    ]
    success = [bool(v) for v in result.trials["success"]]
    running = [sum(success[max(0, t - 20) : t]) / 20 for t in range(1, 26)]  # the criterion worked by hand
    reached = [t for t in range(20, 26) if running[t - 1] >= 0.8]
    assert result.summary["trials_to_criterion"] == (reached[0] if reached else None)
    who = api.attribute(result)
    assert who.summary["failures"] == 25 - result.summary["successes"]
    assert set(who.trials["attribution"].dropna()) <= {"user", "decoder", "undetermined"}


def test_replay_over_epochs_is_the_command(tmp_path: Path) -> None:
    from app.recordings.examples import write_example_nwb

    nwb = write_example_nwb(tmp_path / "session.nwb", n_trials=30)
    result = api.replay(nwb, epochs=2, runs=2, test_fraction=0.2, seed=1, record=False)
    _cli(
        "replay", str(nwb), "--epochs", "2", "--runs", "2", "--test-fraction", "0.2", "--seed", "1", "--headless",
        "--metrics", str(tmp_path / "cli.csv"), "--summary", str(tmp_path / "curves.csv"), "--quiet",
        cwd=tmp_path,
    )  # fmt: skip
    _same_table(result.trials, tmp_path / "cli.csv")
    _same_table(result.curves, tmp_path / "curves.csv", own=tuple(api.CURVE_COLUMNS))
    assert result.recording is None
    with pytest.raises(ValueError, match="no recording"):
        result.save(tmp_path / "x.rrd")


def test_compare_is_the_command(tmp_path: Path) -> None:
    result = api.compare(["qktd", "linear"], scenario="paper-exp2", seed=1, trials=15, grid_size=16)
    _cli(
        "compare", "--decoders", "qktd,linear", "--scenario", "paper-exp2", "--seed", "1", "--trials", "15",
        "--grid-size", "16", "--save", str(tmp_path / "cli.rrd"),
        cwd=tmp_path,
    )  # fmt: skip
    _rrd_equal(result.save(tmp_path / "api.rrd"), tmp_path / "cli.rrd")
    assert list(result.summary["decoder"]) == ["qktd", "linear"]
    for row in result.summary.itertuples():
        own = result.trials[result.trials["decoder"] == row.decoder]
        assert row.successes == int(own["success"].sum()) and row.n_trials == len(own) == 15


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: api.run("nope"), "unknown scenario 'nope'"),
        (lambda: api.run(step_size=5), "step_size 5: must be in"),
        (lambda: api.run(decoder="mlp", kernel_size=3.0), "kernel_size does not apply to the mlp decoder"),
        (lambda: api.run(decoder="toy"), "unknown decoder 'toy'"),
        (lambda: api.run(grid_size=1), "grid_size must be"),
        (lambda: api.run(projection="tsne"), "projection must be one of"),
        (lambda: api.run(trials=0), "trials must be"),
        (lambda: api.run(kernel_size_factor=0.3), "add kernel_size_rule lab"),
        (lambda: api.replay("x.npz", read={"window_secs": 1.0}), "window_secs applies to NWB files"),
        (lambda: api.replay("x.npz", read={"window": 1.0}), "unknown format option 'window'"),
        (lambda: api.replay("x.npz", order="random"), "order must be one of"),
        (lambda: api.compare("qktd,nope"), "nope"),
    ],
)
def test_bad_arguments_are_one_line_value_errors(call, message: str) -> None:
    with pytest.raises(ValueError, match=message) as caught:
        call()
    assert "\n" not in str(caught.value)


@pytest.mark.slow  # two local Rays
def test_study_is_the_command_and_reads_back(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    spec = {"scenarios": ["paper-exp2"], "seeds": "0-1", "grid": {"step_size": [0.3, 0.6], "trials": [8]}}
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text('scenarios = ["paper-exp2"]\nseeds = "0-1"\n[grid]\nstep_size = [0.3, 0.6]\ntrials = [8]\n')
    result = api.study(spec, out=tmp_path / "api", workers=2)
    _cli("study", "run", str(spec_file), "--out", str(tmp_path / "cli"), "--workers", "1", "--quiet", cwd=tmp_path)
    for name in ("runs", "trials"):
        ours = pq.read_table(tmp_path / "api" / f"{name}.parquet")
        theirs = pq.read_table(tmp_path / "cli" / f"{name}.parquet")
        if name == "runs":  # a run's own time is the only cell that may differ
            ours, theirs = ours.drop_columns(["wall_secs"]), theirs.drop_columns(["wall_secs"])
        assert ours.equals(theirs), name
    again = api.read_study(tmp_path / "cli")
    assert len(again.runs) == 4 and len(again.trials) == 4 * 8
    assert list(again.summary["condition"]) == list(result.summary["condition"])
    per_condition = again.query("select condition, sum(successes) as s from runs group by all order by 1")
    expected = again.runs.groupby("condition")["successes"].sum().sort_index()
    assert per_condition["s"].tolist() == expected.tolist()
