"""Studies without Ray: the spec's checks, a run's row against ``rlbmi run``, the folder's merge and resume rules."""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from app.study.results import StudyDir
from app.study.spec import RECORDING, SCENARIO, RunKey, SpecError, load_spec, parse_seeds, spec_from_args
from app.study.summary import bootstrap_interval, learning_curves, summarize
from app.study.worker import FAILED, OK, RunResult, StudyWorker, failed_run

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "RERUN": "off"}


def rlbmi(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app", *args], capture_output=True, text=True, env=ENV, cwd=cwd, timeout=timeout
    )


# ---------------------------------------------------------------- the spec
def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_spec_file_resolves_sources_seeds_and_grid(tmp_path: Path) -> None:
    spec = load_spec(
        write(
            tmp_path / "s.toml",
            'scenarios = ["paper-exp2", "lapses"]\nseeds = "0-2,7"\n[grid]\nkernel_size = [1, 5.0, "adaptive"]\n'
            "step_size = [0.1, 0.5]\n",
        )
    )
    assert spec.seeds == (0, 1, 2, 7)
    assert spec.grid == (("kernel_size", (1.0, 5.0, "adaptive")), ("step_size", (0.1, 0.5)))
    assert [c.label for c in spec.conditions][:2] == ["kernel_size=1.0 step_size=0.1", "kernel_size=1.0 step_size=0.5"]
    tasks = spec.tasks()
    assert len(tasks) == spec.n_runs == 2 * 6 * 4
    assert len({t.key for t in tasks}) == len(tasks)
    assert tasks[0].scenario().decoder["kernel_size"] == 1.0 and tasks[0].scenario().decoder["step_size"] == 0.1
    # The resolved spec reads back as the same study.
    again = load_spec(write(tmp_path / "resolved.toml", spec.to_toml()))
    assert again.as_dict() == spec.as_dict()


def test_shorthand_equals_the_file(tmp_path: Path) -> None:
    short = spec_from_args(scenarios=["paper-exp2"], recordings=[], seeds="0-3", grid=["kernel_size=1,5,adaptive"])
    file = load_spec(
        write(
            tmp_path / "s.toml",
            'scenarios = ["paper-exp2"]\nseeds = [0, 1, 2, 3]\n[grid]\nkernel_size = [1, 5, "adaptive"]\n',
        )
    )
    assert short.as_dict() == file.as_dict()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('scenarios = ["paper-exp2"]\nseed = "0-3"\n', "unknown key 'seed'"),
        ('scenarios = ["paper-exp9"]\n', "unknown scenario 'paper-exp9'"),
        ('scenarios = ["paper-exp2"]\n[grid]\nkernel_sizes = [1]\n', "unknown grid key 'kernel_sizes'"),
        ('scenarios = ["paper-exp2"]\n[grid]\nkernel_size = [-1]\n', "grid key 'kernel_size': must be a number > 0"),
        ('scenarios = ["paper-exp2"]\n[grid]\ndiscount = [1.5]\n', "grid key 'discount': must be in [0, 1]"),
        ('scenarios = ["paper-exp2"]\n[grid]\ntrials = [2.5]\n', "grid key 'trials': must be a whole number > 0"),
        ('scenarios = ["paper-exp2"]\n[grid]\nstep_size = []\n', "grid key 'step_size': no values"),
        ('scenarios = ["paper-exp2"]\n[grid]\n', "grid: the grid is empty"),
        ('scenarios = ["paper-exp2"]\n[grid]\nstep_size = [0.5, 0.5]\n', "grid key 'step_size': a value appears"),
        ('scenarios = ["paper-exp2"]\nseeds = "5-2"\n', "seeds: range '5-2' runs backwards"),
        ('scenarios = ["paper-exp2"]\nseeds = [1, 1]\n', "seeds: 1 appears more than once"),
        ('scenarios = ["paper-exp2"]\nseeds = []\n', "seeds: no seeds"),
        ("seeds = [1]\n", "a study needs at least one scenario or recording"),
        (
            'scenarios = ["paper-exp2"]\n[grid]\nwindow_secs = [1.0]\n',
            "grid key 'window_secs' does not apply to scenarios",
        ),
        ('recordings = ["missing.nwb"]\n', "recordings: missing.nwb does not exist"),
        ('scenarios = ["paper-exp2"\n', "is not valid TOML"),
        ('scenarios = ["paper-exp2"]\n[grid]\ndecoder = ["qktd", "svm"]\n', "grid key 'decoder': must be one of"),
        ('scenarios = ["paper-exp2"]\n[grid]\nstep_size = [3]\n', "grid key 'step_size': must be in (0, 2)"),
        ('scenarios = ["paper-exp2"]\n[grid]\ntrials = [20000000]\n', "grid key 'trials': must be <= 10,000,000"),
        ('scenarios = ["paper-exp2"]\n[grid]\nhidden_sizes = [[32, 0]]\n', "grid key 'hidden_sizes': expected"),
        (
            'scenarios = ["paper-exp2"]\n[grid]\ndecoder = ["linear"]\nnormalization = ["minmax"]\n',
            "grid condition 'decoder=linear normalization=minmax': normalization must be one of",
        ),
        (
            'scenarios = ["paper-exp2"]\n[grid]\ndecoder = ["mlp"]\nkernel_size = [5]\n',
            "grid condition 'decoder=mlp kernel_size=5.0'",
        ),
    ],
)
def test_bad_specs_are_refused_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(SpecError) as caught:
        load_spec(write(tmp_path / "s.toml", text))
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)


def test_grid_key_for_scenarios_only_is_refused_with_recordings(tmp_path: Path) -> None:
    np.savez(tmp_path / "r.npz", states=np.ones((4, 3)), targets=np.array([0, 1, 0, 1]))
    with pytest.raises(SpecError, match="grid key 'trials' does not apply to recordings"):
        load_spec(write(tmp_path / "s.toml", 'recordings = ["r.npz"]\n[grid]\ntrials = [5]\n'))
    spec = load_spec(write(tmp_path / "ok.toml", 'recordings = ["r.npz"]\n[grid]\nwindow_secs = [1.0, 2.0]\n'))
    assert spec.recordings == (str((tmp_path / "r.npz").resolve()),)
    assert spec.tasks()[0].source_kind == RECORDING


def test_seed_ranges() -> None:
    assert parse_seeds("0-99") == tuple(range(100))
    assert parse_seeds("3, 5-6") == (3, 5, 6)
    assert parse_seeds(4) == (4,)
    with pytest.raises(SpecError, match="seeds: must be >= 0"):
        parse_seeds([-1])


@pytest.mark.slow
def test_cli_refuses_before_anything_runs(tmp_path: Path) -> None:
    out = tmp_path / "study"
    result = rlbmi("study", "run", "--scenario", "paper-exp2", "--grid", "kernel_size=1,0", "--out", str(out))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "rlbmi study: error: grid key 'kernel_size': must be a number > 0 or 'adaptive', got '0'"
    ]
    assert not out.exists()
    result = rlbmi("study", "run", "--scenario", "lapses", "--address", "127.0.0.1:1", "--out", str(out))
    assert result.returncode == 2 and result.stderr.startswith("rlbmi study: error: --address 127.0.0.1:1: no Ray")
    assert not out.exists()
    result = rlbmi("study", "show", str(tmp_path))
    assert result.returncode == 2 and "holds no study" in result.stderr


def test_run_does_not_import_ray(tmp_path: Path) -> None:
    code = (
        "import sys; from app.cli.main import main; "
        "rc = main(['run', '--scenario', 'paper-exp1', '--trials', '3', '--headless']); "
        "print('ray' in sys.modules, 'app.study' in sys.modules); sys.exit(rc)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "False False"


# ---------------------------------------------------------------- a run's row = rlbmi run
def _study_run_and_rlbmi_run(
    tmp_path: Path, scenario: str, seed: int, grid: list[str], flags: list[str]
) -> tuple[RunResult, subprocess.CompletedProcess[str], pd.DataFrame]:
    """The study worker's run of (``scenario``, ``grid``, ``seed``), and ``rlbmi run`` of the same with ``flags``
    (its process and its metrics table): both must have succeeded."""
    (task,) = spec_from_args(scenarios=[scenario], recordings=[], seeds=str(seed), grid=grid).tasks()
    result = StudyWorker().run(task)
    assert result.run["status"] == OK, result.run
    table = tmp_path / "m.csv"
    cli = rlbmi("run", "--scenario", scenario, "--seed", str(seed), *flags, "--headless", "--metrics", str(table))
    assert cli.returncode == 0, cli.stderr
    return result, cli, pd.read_csv(table)


def test_run_row_equals_rlbmi_run(tmp_path: Path) -> None:
    """The study's run of (lapses, kernel_size 5, 30 trials, seed 3) is what ``rlbmi run`` reports for it."""
    result, cli, csv = _study_run_and_rlbmi_run(
        tmp_path, "lapses", 3, ["kernel_size=5", "trials=30"], ["--trials", "30", "--kernel-size", "5"]
    )
    ours = pd.DataFrame(result.trials)
    assert list(ours.columns) == list(csv.columns)
    assert len(ours) == len(csv) == 30
    for column in csv.columns:
        expected, got = csv[column], ours[column]
        if column in ("success", "lapse"):
            got = got.astype(float)
        if expected.dtype.kind == "f" or got.dtype.kind == "f":
            np.testing.assert_array_equal(got.astype(float).to_numpy(), expected.astype(float).to_numpy(), column)
        else:
            assert got.fillna("").astype(str).tolist() == expected.fillna("").astype(str).tolist(), column
    # The summary line of rlbmi run: wins/n, failures, failures on lapses, lapses, centres, kernel size.
    line = cli.stdout.strip().splitlines()[-1]
    wins, n, failures, on_lapses, lapses, centres = map(int, re.findall(r"(\d+)/(\d+) successful.*?(\d+) failures, "
        r"(\d+) of them on lapsed trials; (\d+) lapses; .*?(\d+) centres", line)[0])  # fmt: skip
    run = result.run
    assert (run["successes"], run["n_trials"], run["failures"]) == (wins, n, failures)
    assert (run["lapse_failures"], run["lapses"], run["final_n_centers"]) == (on_lapses, lapses, centres)
    assert run["success_rate"] == wins / n == csv["success"].mean()
    assert run["final_kernel_size"] == 5.0


def test_the_decoder_and_its_flags_are_grid_keys(tmp_path: Path) -> None:
    spec = load_spec(
        write(
            tmp_path / "s.toml",
            'scenarios = ["paper-exp1"]\n[grid]\ndecoder = ["linear", "mlp"]\nepsilon = [0, 0.1]\n',
        )
    )
    assert spec.grid == (("decoder", ("linear", "mlp")), ("epsilon", (0.0, 0.1)))
    assert spec.tasks()[-1].scenario().decoder["decoder"] == "mlp"
    mlp = load_spec(write(tmp_path / "m.toml", 'scenarios = ["paper-exp1"]\n[grid]\ndecoder = "mlp"\n'
        "hidden_sizes = [16, [32, 16]]\n"))  # fmt: skip
    assert mlp.grid[1] == ("hidden_sizes", ((16,), (32, 16)))
    assert [c.label for c in mlp.conditions][-1] == "decoder=mlp hidden_sizes=32x16"
    # A key of one decoder crossed with another decoder is refused, naming the condition (a grid is a product).
    with pytest.raises(SpecError, match="grid condition 'decoder=qktd hidden_sizes=16': the qktd decoder has no"):
        load_spec(write(tmp_path / "x.toml", 'scenarios = ["paper-exp1"]\n[grid]\ndecoder = ["qktd", "mlp"]\n'
            "hidden_sizes = [16]\n"))  # fmt: skip
    assert load_spec(write(tmp_path / "again.toml", mlp.to_toml())).as_dict() == mlp.as_dict()


def test_an_mlp_run_row_equals_rlbmi_run_with_that_decoder(tmp_path: Path) -> None:
    result, _, csv = _study_run_and_rlbmi_run(
        tmp_path, "paper-exp1", 2, ["decoder=mlp", "epsilon=0.1"], ["--decoder", "mlp", "--epsilon", "0.1"]
    )
    assert result.run["final_n_centers"] is None  # a decoder without a dictionary
    ours = pd.DataFrame(result.trials)
    assert ours["action"].tolist() == csv["action"].tolist()
    np.testing.assert_array_equal(ours["td_error"].to_numpy(float), csv["td_error"].to_numpy(float))
    assert result.run["successes"] == int(csv["success"].sum())


def test_attribution_accuracy_is_the_validation_score() -> None:
    from app.analysis.attribution import attribute_session
    from app.experiment.loop import run_session
    from app.experiment.scoring import score_attributions

    spec = spec_from_args(scenarios=["lapses"], recordings=[], seeds="1", grid=["trials=40"])
    (task,) = spec.tasks()
    result = StudyWorker().run(task)
    session = run_session(task.scenario(), seed=1)
    score = score_attributions(
        attribute_session(session).hindsight.values(), {t.trial: t.lapse for t in session.trials}, form="hindsight"
    )
    assert result.run["attribution_accuracy"] == pytest.approx(score.balanced_accuracy, abs=0.0)


def test_a_run_that_raises_is_a_failed_row(tmp_path: Path) -> None:
    broken = tmp_path / "broken.npz"
    np.savez(broken, states=np.ones((4, 3)))  # no targets
    spec = load_spec(write(tmp_path / "s.toml", 'recordings = ["broken.npz"]\n'))
    result = StudyWorker().run(spec.tasks()[0])
    assert result.run["status"] == FAILED
    assert result.run["error"].startswith("RecordingError: ") and "\n" not in result.run["error"]
    assert result.trials == []


# ---------------------------------------------------------------- the folder
def _results(spec, keys, *, status=OK):
    out = []
    for key in keys:
        run = {"status": status, "error": None if status == OK else "boom", "n_trials": 2, "successes": 1}
        run.update(success_rate=0.5, failures=1, wall_secs=0.1)
        trials = [] if status != OK else [{"trial": k, "target": "left", "action": "left", "success": True,
                                           "q_left": 0.0, "q_right": 0.0} for k in (1, 2)]  # fmt: skip
        out.append(RunResult(key, run, trials))
    return out


def test_batches_merge_one_row_per_run_and_resume_skips_finished_runs(tmp_path: Path) -> None:
    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0-3", grid=[])
    keys = [t.key for t in spec.tasks()]
    folder = StudyDir(tmp_path / "s")
    folder.prepare(spec)
    folder.write_batch(spec, _results(spec, keys[2:]))
    folder.write_batch(spec, _results(spec, keys[:2], status=FAILED))
    assert folder.done() == set(keys[2:])
    # A batch cut off after its trials part (no runs part) counts for nothing.
    folder.write_batch(spec, _results(spec, keys[:1]))
    (orphan,) = sorted(folder.parts.glob("runs-*.parquet"))[-1:]
    orphan.unlink()
    assert folder.done() == set(keys[2:])
    # A failed run run again and finished replaces its failed row.
    folder.write_batch(spec, _results(spec, keys[1:2]))
    runs, trials = folder.consolidate(spec)
    assert not list(folder.parts.iterdir())
    assert runs.column("seed").to_pylist() == [0, 1, 2, 3]
    assert runs.column("status").to_pylist() == [FAILED, OK, OK, OK]
    assert trials.num_rows == 2 * 3 and sorted(set(trials.column("seed").to_pylist())) == [1, 2, 3]
    assert pq.read_table(folder.runs_path).equals(runs)
    assert folder.done() == set(keys[1:])
    # Another study into the same folder is refused.
    other = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0-4", grid=[])
    with pytest.raises(SpecError, match="holds another study"):
        folder.prepare(other)


def test_a_study_stopped_before_its_first_batch_can_be_read_and_resumed(tmp_path: Path) -> None:
    # Ctrl-C before any batch finished: the folder holds empty tables, which must read back and resume.
    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0-1", grid=[])
    folder = StudyDir(tmp_path / "s")
    folder.prepare(spec)
    runs, trials = folder.consolidate(spec)
    assert runs.num_rows == 0 and trials.num_rows == 0
    assert folder.done() == set() and folder.failed() == []
    again = StudyDir(tmp_path / "s")
    assert again.done() == set()
    keys = [t.key for t in spec.tasks()]
    again.write_batch(spec, _results(spec, keys))
    runs, _ = again.consolidate(spec)
    assert runs.column("seed").to_pylist() == [0, 1] and again.done() == set(keys)


def test_summary_and_curves(tmp_path: Path) -> None:
    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0-3", grid=[])
    folder = StudyDir(tmp_path / "s")
    folder.prepare(spec)
    folder.write_batch(spec, _results(spec, [t.key for t in spec.tasks()]))
    runs, trials = folder.consolidate(spec)
    (summary,) = summarize(spec, runs)
    assert summary.runs == 4 and summary.success_rate == 0.5
    assert summary.success_low == summary.success_high == 0.5
    (curve,) = learning_curves(spec, trials)
    np.testing.assert_array_equal(curve.mean, [1.0, 1.0])


def test_bootstrap_interval_brackets_the_mean() -> None:
    values = np.random.default_rng(1).random(50)
    low, high = bootstrap_interval(values)
    assert low < values.mean() < high
    # The normal approximation to the interval of a mean: within a fifth of its width.
    half = 1.96 * values.std(ddof=1) / math.sqrt(values.size)
    assert (high - low) == pytest.approx(2 * half, rel=0.2)
    assert bootstrap_interval(values) == (low, high)  # seeded: the same summary every time


def test_run_key_order_is_the_sort_key() -> None:
    keys = [RunKey("b", "x", 1), RunKey("a", "y", 0), RunKey("a", "x", 2)]
    assert sorted(keys, key=RunKey.sort_key)[0] == RunKey("a", "x", 2)
    assert SCENARIO != RECORDING
    assert failed_run("e")["status"] == FAILED


def test_duckdb_joins_the_trials_to_their_grid_values_as_the_readme_shows(tmp_path: Path, capsys) -> None:
    duckdb = pytest.importorskip("duckdb")
    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0-2", grid=["step_size=0.1,0.5"])
    folder = StudyDir(tmp_path / "s")
    folder.prepare(spec)
    results = _results(spec, [t.key for t in spec.tasks()])
    for result in results:  # the runs at step_size 0.5 succeed on their second trial, those at 0.1 never
        for row in result.trials:
            row["success"] = result.key.condition == "step_size=0.5" and row["trial"] == 2
    folder.write_batch(spec, results)
    runs, trials = folder.consolidate(spec)
    query = f"""
        SELECT r.step_size, count(*) AS trials, avg(t.success::INTEGER) AS success
        FROM '{folder.trials_path}' t JOIN '{folder.runs_path}' r USING (source, condition, seed)
        GROUP BY r.step_size ORDER BY r.step_size"""
    assert duckdb.sql(query).fetchall() == [(0.1, 6, 0.0), (0.5, 6, 0.5)]  # 3 seeds x 2 trials per condition
    # The README's form: rlbmi study query, with the tables as views.
    from app.cli.main import main

    assert main(["study", "query", str(tmp_path / "s"), query.replace(f"'{folder.trials_path}'", "trials")
                 .replace(f"'{folder.runs_path}'", "runs")]) == 0  # fmt: skip
    lines = capsys.readouterr().out.splitlines()
    assert [line.split() for line in lines[-2:]] == [["0.1", "6", "0"], ["0.5", "6", "0.5"]]
    # The same counts from the tables themselves.
    frame = trials.to_pandas().merge(runs.to_pandas(), on=["source", "condition", "seed"])
    assert frame.groupby("step_size").size().to_dict() == {0.1: 6, 0.5: 6}


# ---------------------------------------------------------------- issue 24's findings
def _finished_study(tmp_path: Path, *, status: str = OK) -> StudyDir:
    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0-3", grid=[])
    folder = StudyDir(tmp_path / "s")
    folder.prepare(spec)
    folder.write_batch(spec, _results(spec, [t.key for t in spec.tasks()], status=status))
    folder.consolidate(spec)
    return folder


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _main_error(capsys, *argv: str) -> tuple[int, str]:
    """``rlbmi ARGV`` in this process: its exit code and its stderr (which must be one line)."""
    from app.cli.main import main

    code = main(list(argv))
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return code, err.strip()


def test_finding_8_out_at_a_folder_that_is_not_a_study_is_refused(tmp_path: Path, capsys) -> None:
    other = tmp_path / "other"
    (other / "parts").mkdir(parents=True)
    (other / "trials.parquet").write_bytes(b"somebody's table")
    (other / "parts" / "x.parquet").write_bytes(b"somebody's part")
    before = _snapshot(other)
    code, err = _main_error(capsys, "study", "run", "--scenario", "paper-exp1", "--out", str(other), "--quiet")
    assert code == 2 and "holds no study (study.toml is missing) and is not empty" in err
    assert _snapshot(other) == before and not (other / "study.toml").exists()
    # An empty folder is a new study's folder.
    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0", grid=[])
    (tmp_path / "empty").mkdir()
    StudyDir(tmp_path / "empty").prepare(spec)
    assert StudyDir(tmp_path / "empty").read_spec().as_dict() == spec.as_dict()


QUERY_REFUSED = {
    "read_csv": ("select * from read_csv('/etc/passwd')", "file system operations are disabled"),
    "read_text": ("select * from read_text('{dir}/study.toml')", "file system operations are disabled"),
    "glob": ("select * from glob('{dir}/*')", "file system operations are disabled"),
    "a path as a table": ("select * from '{dir}/runs.parquet'", "file system operations are disabled"),
    "copy": ("COPY (select 1) TO '{dir}/runs.parquet'", "COPY statements are refused"),
    "copy from a select's result": ("COPY runs TO '{dir}/../x.csv'", "COPY statements are refused"),
    "export": ("EXPORT DATABASE '{dir}/../x'", "EXPORT statements are refused"),
    "attach": ("ATTACH '{dir}/../x.db' AS x", "ATTACH statements are refused"),
    "install": ("INSTALL httpfs", "LOAD statements are refused"),
    "load": ("LOAD httpfs", "LOAD statements are refused"),
    "set": ("SET enable_external_access = true", "SET statements are refused"),
    "create": ("CREATE TABLE x AS SELECT 1", "CREATE statements are refused"),
    "drop": ("select 1; DROP TABLE runs", "DROP statements are refused"),
}


@pytest.mark.parametrize("case", list(QUERY_REFUSED))
def test_finding_9_query_cannot_read_other_files_or_write_any(tmp_path: Path, capsys, case: str) -> None:
    folder = _finished_study(tmp_path)
    before = _snapshot(folder.path)
    sql, message = QUERY_REFUSED[case]
    code, err = _main_error(capsys, "study", "query", str(folder.path), sql.format(dir=folder.path))
    assert code == 2 and err.startswith("rlbmi study: error: query: ") and message in err, err
    assert _snapshot(folder.path) == before and sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    assert main_ok(["study", "show", str(folder.path)])


def main_ok(argv: list[str]) -> bool:
    from app.cli.main import main

    return main(argv) == 0


def test_finding_9_query_sandbox_is_locked_after_the_tables_are_loaded(tmp_path: Path) -> None:
    import duckdb

    from app.study.query import sandbox

    folder = _finished_study(tmp_path)
    runs, trials = folder.merged()
    con = sandbox({"runs": runs, "trials": trials})
    try:
        assert con.sql("select count(*) from runs").fetchall() == [(4,)]  # in memory: no file behind the tables
        settings = dict(con.sql("select name, value from duckdb_settings()").fetchall())
        assert settings["enable_external_access"] == "false" and settings["lock_configuration"] == "true"
        assert settings["python_enable_replacements"] == "false"
        with pytest.raises(duckdb.Error, match="configuration"):
            con.execute("SET enable_external_access = true")
        hidden = pa_table = runs  # noqa: F841 - a Python variable a replacement scan would find
        with pytest.raises(duckdb.Error):
            con.sql("select * from pa_table").fetchall()
    finally:
        con.close()


def test_finding_10_address_where_something_else_listens_is_refused_in_one_line() -> None:
    import http.server
    import socket
    import threading

    from app.cli.study import check_address

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with pytest.raises(SpecError, match="not a Ray head"):
            check_address(f"127.0.0.1:{server.server_address[1]}")
    finally:
        server.shutdown()
        server.server_close()
    with socket.socket() as silent:  # listens and never answers: a bounded wait
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        start = time.monotonic()
        with pytest.raises(SpecError, match=r"no answer within 0\.5 s"):
            check_address(f"127.0.0.1:{silent.getsockname()[1]}", timeout_secs=0.5)
        assert time.monotonic() - start < 3


def test_finding_10_ctrl_c_during_the_address_check_is_honoured_at_once() -> None:
    import signal
    import socket
    import threading

    from app.cli.study import check_address

    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
        start = time.monotonic()
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            check_address(f"127.0.0.1:{silent.getsockname()[1]}", timeout_secs=30)
        assert time.monotonic() - start < 1.3


def test_finding_13_seed_list_is_parsed_in_linear_time() -> None:
    start = time.monotonic()
    with pytest.raises(SpecError, match="seeds: 5 appears more than once"):
        parse_seeds("0-199999,5")  # quadratic: about 2 minutes
    assert len(parse_seeds("0-999999")) == 10**6
    assert time.monotonic() - start < 10


def test_finding_13_runs_per_study_are_capped_before_anything_is_written(tmp_path: Path, capsys) -> None:
    from app.study.spec import MAX_RUNS

    assert MAX_RUNS == 10**6
    with pytest.raises(SpecError, match="seeds: more than 1,000,000 seeds"):
        parse_seeds("0-9999999")
    with pytest.raises(SpecError, match="the study has 1,200,000 runs"):
        spec_from_args(scenarios=["paper-exp1", "lapses"], recordings=[], seeds="0-599999", grid=[])
    out = tmp_path / "s"
    code, err = _main_error(capsys, "study", "run", "--scenario", "paper-exp1", "--seeds", "0-10000000", "--out",
                            str(out))  # fmt: skip
    assert code == 2 and "more than 1,000,000 seeds" in err and not out.exists()


def test_finding_15_a_study_whose_every_run_fails_keeps_its_errors(tmp_path: Path, capsys) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a recording")
    spec = spec_from_args(scenarios=[], recordings=[str(junk)], seeds="0-2", grid=[])
    worker = StudyWorker()
    results = [worker.run(task) for task in spec.tasks()]
    assert {r.run["status"] for r in results} == {FAILED}
    folder = StudyDir(tmp_path / "s")
    folder.prepare(spec)
    folder.write_batch(spec, results)
    runs, trials = folder.consolidate(spec)
    assert runs.num_rows == 3 and trials.num_rows == 0
    stored = pq.read_table(folder.runs_path)
    assert set(stored.column("status").to_pylist()) == {FAILED} and all(stored.column("error").to_pylist())
    assert len(folder.failed()) == 3 and folder.done() == set()
    assert main_ok(["study", "show", str(folder.path)])
    assert "0 runs finished, 3 failed, of 3" in capsys.readouterr().out
    assert main_ok(["study", "query", str(folder.path), "select count(*) from runs where error is not null"])
    assert capsys.readouterr().out.split()[-1] == "3"
    assert [t.key for t in spec.tasks() if t.key not in folder.done()] == [t.key for t in spec.tasks()]  # resume


def test_finding_16_a_recording_path_beyond_the_bmp_reads_back(tmp_path: Path) -> None:
    import tomllib

    from app.study.spec import toml_string

    folder = tmp_path / "rec dir"
    folder.mkdir()
    recording = folder / '\U0001f600 m2 "q" \\ \x7f.npz'
    np.savez(recording, states=np.ones((4, 3)), targets=np.array([0, 1, 0, 1]))
    spec = spec_from_args(scenarios=[], recordings=[str(recording)], seeds="0", grid=[])
    study = StudyDir(tmp_path / "s")
    study.prepare(spec)
    assert study.read_spec().as_dict() == spec.as_dict()
    for text in ["\U0001f600", "a\tb\nc\r\x00\x1f\x7f", '"\\', "é ü \u2028"]:
        assert tomllib.loads(f"x = {toml_string(text)}")["x"] == text


def test_finding_17_seeds_of_2_63_or_more_are_refused() -> None:
    assert parse_seeds(str(2**63 - 1)) == (2**63 - 1,)
    for value in [2**63, [0, 2**64], f"0,{2**63}", f"{2**63}-{2**63 + 1}"]:
        with pytest.raises(SpecError, match=r"seeds: must be < 2\*\*63"):
            parse_seeds(value)


def test_finding_18_a_spec_that_is_not_utf8_is_one_line(tmp_path: Path, capsys) -> None:
    spec = tmp_path / "s.toml"
    spec.write_bytes(b'scenarios = ["paper-exp1\xff"]\n')
    code, err = _main_error(capsys, "study", "run", str(spec), "--out", str(tmp_path / "o"))
    assert code == 2 and "is not UTF-8 text" in err and not (tmp_path / "o").exists()


def test_finding_18_a_query_that_fails_as_it_runs_is_one_line(tmp_path: Path, capsys) -> None:
    folder = _finished_study(tmp_path)
    code, err = _main_error(capsys, "study", "query", str(folder.path), "select cast(source as int) from runs")
    assert code == 2 and "query: Conversion Error" in err


_STUCK_QUERY = """
import atexit, sys, time
import app.study.query as query
atexit.register(lambda: print("finalized", file=sys.stderr, flush=True))
if sys.argv[1] == "stuck":  # DuckDB busy in a load that an interrupt does not stop
    query._execute = lambda tables, sql, state: time.sleep(60)
sys.argv = ["rlbmi", "study", "query", sys.argv[2], "select count(*) from range(1000000000000)"]
from app.cli.main import console
sys.exit(console())
"""


@pytest.mark.slow
@pytest.mark.parametrize("case", ["stuck", "stops"])
def test_a_query_thread_a_signal_cannot_stop_does_not_see_the_interpreter_finalized(tmp_path: Path, case: str) -> None:
    """SIGTERM while the query's thread is in native work an interrupt does not end within ``INTERRUPT_SECS``: the
    command still says one line and exits 143 at once, without finalizing the interpreter under that thread (no
    atexit handler runs: DuckDB's destructors would abort the process, exit -6); a query that stops is finalized
    as usual."""
    folder = _finished_study(tmp_path)
    process = subprocess.Popen(
        [sys.executable, "-c", _STUCK_QUERY, case, str(folder.path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    time.sleep(6.0)  # past start-up: the query (or the stuck load) runs
    assert process.poll() is None
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=30)
    assert process.returncode == 143, err
    assert "SIGTERM: stopped" in err and "Traceback" not in err
    assert ("finalized" in err) == (case == "stops"), err


@pytest.mark.slow
@pytest.mark.parametrize("signum", ["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("delay_secs", [3.0, 8.0])  # at start-up or while the tables load; while the query runs
def test_finding_18_ctrl_c_during_a_query_is_one_line(tmp_path: Path, signum: str, delay_secs: float) -> None:
    import signal

    folder = _finished_study(tmp_path)
    process = subprocess.Popen(
        [sys.executable, "-m", "app", "study", "query", str(folder.path), "select count(*) from range(1000000000000)"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    time.sleep(delay_secs)  # the query takes hours
    assert process.poll() is None
    process.send_signal(getattr(signal, signum))
    start = time.monotonic()
    _, err = process.communicate(timeout=30)
    assert time.monotonic() - start < 3, err  # about 0.3 s; slack for a loaded 2-core machine
    assert process.returncode == 128 + getattr(signal, signum), err
    assert err.strip().splitlines() == [f"{signum}: stopped; no new output written (old files untouched)"]


def test_finding_21_studies_refuse_inert_settings_as_the_cli_does() -> None:
    from app.cli.decoder_args import check_inert_flags
    from app.cli.errors import UsageError

    with pytest.raises(SpecError, match="epsilon_decay decays epsilon, which is 0 here"):
        spec_from_args(scenarios=["paper-exp2"], recordings=[], seeds="0", grid=["epsilon_decay=0.9,0.99"])
    with pytest.raises(SpecError, match="kernel_size_factor scales the lab rule only"):
        spec_from_args(scenarios=["paper-exp2"], recordings=[], seeds="0", grid=["kernel_size_factor=1,2"])
    spec_from_args(scenarios=["paper-exp2"], recordings=[], seeds="0", grid=["epsilon=0.1", "epsilon_decay=0.9,0.99"])
    # The command line's messages, from the same rule.
    with pytest.raises(UsageError, match=r"^--kernel-size-factor scales the lab rule only: add --kernel-size-rule lab"):
        check_inert_flags({"kernel_size_factor": 2.0}, {})
    with pytest.raises(UsageError, match=r"^--epsilon-decay, --epsilon-decay-epochs decay epsilon, which is 0 here"):
        check_inert_flags({"epsilon_decay": 0.9}, {"epsilon": 0.0}, epsilon_decay_epochs=3)


def test_finding_26_ctrl_c_as_the_spec_is_written_leaves_no_partial_file(tmp_path: Path, monkeypatch) -> None:
    import signal
    import tempfile

    from app.runs.signals import install_startup_handlers

    real = tempfile.mkstemp

    def mkstemp_then_ctrl_c(*args, **kwargs):  # Ctrl-C the instant the temporary file exists
        made = real(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)
        return made

    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0", grid=[])
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    install_startup_handlers()
    try:
        monkeypatch.setattr(tempfile, "mkstemp", mkstemp_then_ctrl_c)
        with pytest.raises(KeyboardInterrupt):
            StudyDir(tmp_path / "s").prepare(spec)
            time.sleep(2)  # the held signal is raised once the spec is written
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["study.toml"]
    assert StudyDir(tmp_path / "s").read_spec().as_dict() == spec.as_dict()


def test_finding_27_progress_is_lines_per_tenth_off_a_terminal() -> None:
    import io

    from app.study.progress import Progress

    stream = io.StringIO()
    bar = Progress(1000, stream=stream)
    for done in range(1000):
        bar.update(1, failed=1 if done > 500 else 0)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10 and "\r" not in stream.getvalue()
    assert lines[0].startswith("runs: 10% (100/1000), ") and lines[-1].startswith("runs: 100% (1000/1000), 1 failed")
    quiet = io.StringIO()
    bar = Progress(1000, enabled=False, stream=quiet)
    bar.update(1000)
    bar.write("SIGINT: stopping")
    assert quiet.getvalue() == "SIGINT: stopping\n"


def test_finding_26_the_watchdog_ends_only_what_started_after_it() -> None:
    from app.study.watchdog import RayWatchdog

    before = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        watchdog = RayWatchdog()
        after = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])  # as Ray's processes
        try:
            watchdog.watch()
            watchdog.close()  # as when the driver ends, however it ends
            assert after.wait(timeout=20) != 0
            assert before.poll() is None
        finally:
            after.kill()
            after.wait()
    finally:
        before.kill()
        before.wait()


def test_the_study_recording_names_each_condition_in_the_colours_of_its_pngs(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from app.study.summary import LearningCurve
    from app.viz.study import condition_colors, curve_entity, write_recording

    spec = load_spec(write(tmp_path / "s.toml", 'scenarios = ["paper-exp2"]\n[grid]\nkernel_size = [1.0, 2.0]\n'))
    colors = condition_colors(spec)
    labels = [c.label for c in spec.conditions]
    assert len(set(colors.values())) == 2 and list(colors) == labels
    trials = np.arange(1, 4)
    curves = [LearningCurve("paper-exp2", label, trials, np.full(3, 0.5), np.full(3, 0.4), np.full(3, 0.6), 2)
              for label in reversed(labels)]  # fmt: skip
    path = write_recording(tmp_path / "study.rrd", curves, summary_markdown="# s", colors=colors)
    styles = {}
    for chunk in RrdReader(path).stream():
        if not chunk.timeline_names and chunk.entity_path.startswith("/curves/"):
            batch = chunk.to_record_batch()
            if "SeriesLines:names" in batch.schema.names:
                styles[chunk.entity_path] = (
                    batch.column("SeriesLines:names").to_pylist()[0],
                    batch.column("SeriesLines:colors").to_pylist()[0],
                )
    for label in labels:  # every series of a condition is named after it (one legend entry) in its PNG colour
        r, g, b = colors[label]
        assert styles["/" + curve_entity("paper-exp2", label)] == (
            [label] * 3,
            [(r << 24) | (g << 16) | (b << 8) | 255] * 3,
        )
