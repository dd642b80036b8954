"""Studies on a real local Ray (2 CPUs): a small grid, determinism, a failing run, a worker killed, the driver
killed and resumed, Ctrl-C, and a cluster started with ``ray start --head`` joined through ``--address``.

Every study runs the real command line in a child process; its process tree is watched so that the test can
kill a Ray worker by pid and check that no Ray process outlives the study.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from app.cli.main import main
from app.recordings.examples import write_example_nwb
from app.study.results import StudyDir
from app.study.spec import load_spec
from app.study.worker import FAILED, OK, StudyWorker

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
ENV = {**{k: v for k, v in os.environ.items() if k != "RERUN"}, "PYTHONPATH": str(ROOT)}
RAY_BIN = Path(sys.executable).parent / "ray"


@dataclass
class Watched:
    """A study command in a child process, and every process seen in its tree while it ran."""

    process: subprocess.Popen[str]
    seen: dict[int, str] = field(default_factory=dict)
    stdout: str = ""
    stderr: str = ""

    def workers(self, name: str = "ray::_batch_task") -> list[psutil.Process]:
        """Ray worker processes of the tree running a batch now."""
        found = []
        for child in _tree(self.process.pid):
            try:
                if " ".join(child.cmdline()).startswith(name):
                    found.append(child)
            except psutil.Error:
                pass
        return found


def _tree(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.Error:
        return []


def start(*args: str) -> Watched:
    process = subprocess.Popen(
        [sys.executable, "-m", "app", "study", "run", *args, "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        cwd=ROOT,
        start_new_session=True,  # its own process group, as a shell gives a command (Ctrl-C goes to all of it)
    )
    watched = Watched(process)

    def watch() -> None:
        while process.poll() is None:
            for child in _tree(process.pid):
                try:
                    if not watched.seen.get(child.pid):  # a process just forked has no command line yet
                        watched.seen[child.pid] = " ".join(child.cmdline())  # whole: install paths vary in length
                except psutil.Error:
                    watched.seen.setdefault(child.pid, "")
            time.sleep(0.1)

    threading.Thread(target=watch, daemon=True).start()
    return watched


def finish(watched: Watched, *, timeout: float = 300) -> Watched:
    try:
        watched.stdout, watched.stderr = watched.process.communicate(timeout=timeout)
    finally:
        _kill_tree(watched)
    return watched


def _kill_tree(watched: Watched) -> None:
    """End whatever is left of the study's processes (only those this test started), by pid."""
    for pid in [watched.process.pid, *watched.seen]:
        with contextlib.suppress(psutil.Error):
            psutil.Process(pid).kill()


def assert_no_ray_left(watched: Watched, *, timeout: float = 20.0) -> None:
    """Every process of the study's tree (GCS, raylet, workers) has exited."""
    assert any("raylet" in c or "gcs_server" in c for c in watched.seen.values()), list(watched.seen.values())
    deadline = time.monotonic() + timeout
    alive = []
    while time.monotonic() < deadline:
        alive = [pid for pid in watched.seen if psutil.pid_exists(pid) and psutil.Process(pid).status() != "zombie"]
        if not alive:
            return
        time.sleep(0.5)
    raise AssertionError(f"Ray processes still running after the study: {[watched.seen[p][-120:] for p in alive]}")


def wait_for(predicate, *, timeout: float = 120.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def tables(folder: Path) -> tuple[pa.Table, pa.Table]:
    runs = pq.read_table(folder / "runs.parquet")
    return runs.drop_columns(["wall_secs"]), pq.read_table(folder / "trials.parquet")


# ---------------------------------------------------------------- one small study, run twice
@pytest.fixture(scope="module")
def small_study(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """paper-exp2, a replayed NWB file and a broken recording x 2 kernel sizes x 3 seeds, 2 workers."""
    base = tmp_path_factory.mktemp("study")
    write_example_nwb(base / "session.nwb", n_trials=16)
    np.savez(base / "broken.npz", states=np.ones((4, 3)))  # no targets: every replay of it raises
    spec = base / "study.toml"
    spec.write_text(
        'scenarios = ["paper-exp2"]\nrecordings = ["session.nwb", "broken.npz"]\nseeds = "0-2"\n'
        '[grid]\nkernel_size = [5.0, "adaptive"]\n',
        encoding="utf-8",
    )
    two = finish(start(str(spec), "--out", str(base / "two"), "--workers", "2"))
    return {"base": base, "spec": spec, "two": two}


def test_small_grid_writes_tables_figures_and_recording(small_study, verify_rrd) -> None:
    base: Path = small_study["base"]
    two: Watched = small_study["two"]
    assert two.process.returncode == 1, two.stderr  # the broken recording's runs failed
    assert "6 runs failed; first:" in two.stderr and "RecordingError" in two.stderr
    runs = pq.read_table(base / "two" / "runs.parquet").to_pandas()
    assert len(runs) == 3 * 2 * 3
    assert runs.groupby(["source", "condition", "seed"]).size().max() == 1
    failed = runs[runs.status == FAILED]
    assert len(failed) == 6 and set(failed.source) == {str((base / "broken.npz").resolve())}
    assert failed.error.str.startswith("RecordingError: ").all()
    ok = runs[runs.status == OK]
    assert set(ok.kernel_size) == {"5.0", "adaptive"}
    assert (ok.n_trials == ok.source.map({"paper-exp2": 53}).fillna(16)).all()
    assert ok[ok.source == "paper-exp2"].attribution_accuracy.notna().all()
    assert ok[ok.source != "paper-exp2"].attribution_accuracy.isna().all()  # no ground truth in a recording
    trials = pq.read_table(base / "two" / "trials.parquet").to_pandas()
    per_run = trials.groupby(["source", "condition", "seed"]).size()
    assert per_run.sum() == 6 * 53 + 6 * 16
    merged = ok.merge(trials.groupby(["source", "condition", "seed"]).success.mean().rename("from_trials"),
                      on=["source", "condition", "seed"])  # fmt: skip
    assert (merged.success_rate == merged.from_trials).all()
    for name in ("success.png", "learning_curves.png"):
        assert (base / "two" / "figures" / name).stat().st_size > 10_000
    assert not (base / "two" / "figures" / "heatmap.png").exists()  # one grid key
    assert verify_rrd(base / "two" / "study.rrd").returncode == 0
    assert_no_ray_left(two)


def test_tables_equal_the_runs_done_in_process(small_study, capsys) -> None:
    """Ray, its 2 workers and its batches change nothing: the tables are those of the same runs done here, in one
    process and one batch, without Ray (only wall_secs differs)."""
    base: Path = small_study["base"]
    spec = load_spec(small_study["spec"])
    here = StudyDir(base / "here")
    here.prepare(spec)
    worker = StudyWorker()
    here.write_batch(spec, [worker.run(task) for task in reversed(spec.tasks())])
    here.consolidate(spec)
    runs_ray, trials_ray = tables(base / "two")
    runs_here, trials_here = tables(base / "here")
    assert runs_ray.equals(runs_here)
    assert trials_ray.equals(trials_here)


def test_show_and_query(small_study, capsys) -> None:
    base: Path = small_study["base"]
    assert main(["study", "show", str(base / "two")]) == 0
    shown = capsys.readouterr().out
    assert re.search(r"^paper-exp2 +kernel_size=5.0 +3 +0 +\d+\.\d%", shown, re.MULTILINE), shown
    assert re.search(r"^broken.npz +kernel_size=adaptive +0 +3 ", shown, re.MULTILINE), shown
    assert "12 runs finished, 6 failed, of 18" in shown
    sql = "select count(*) as n, sum(success::int) as wins from trials join runs using (source, condition, seed) "
    sql += "where runs.source = 'paper-exp2'"
    assert main(["study", "query", str(base / "two"), sql]) == 0
    header, row = capsys.readouterr().out.strip().splitlines()
    trials = pq.read_table(base / "two" / "trials.parquet").to_pandas()
    exp2 = trials[trials.source == "paper-exp2"]
    assert header.split() == ["n", "wins"] and row.split() == [str(len(exp2)), str(int(exp2.success.sum()))]
    assert main(["study", "query", str(base / "two"), "select nope from runs"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("rlbmi study: error: query:") and len(error.strip().splitlines()) == 1
    # Show and query never start (nor import) Ray: asked of a process of their own (this one may have imported it).
    code = (
        "import sys; from app.cli.main import main; "
        f"main(['study', 'show', {str(base / 'two')!r}]); main(['study', 'query', {str(base / 'two')!r}, {sql!r}]); "
        "print('RAY', 'ray' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "RAY False" in done.stdout, done.stderr


# ---------------------------------------------------------------- faults
FAULT_STUDY = ["--scenario", "lapses", "--grid", "trials=60", "--grid", "kernel_size=5,adaptive", "--seeds", "0-3"]
"""8 runs of 60 trials, in batches of 2: long enough to catch a batch running."""
N_FAULT_RUNS = 8


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[pa.Table, pa.Table]:
    """The fault study's tables, from runs done in process (no Ray), to compare the faulted studies with."""
    from app.study.spec import spec_from_args

    folder = StudyDir(tmp_path_factory.mktemp("reference"))
    spec = spec_from_args(
        scenarios=["lapses"], recordings=[], seeds="0-3", grid=["trials=60", "kernel_size=5,adaptive"]
    )
    folder.prepare(spec)
    worker = StudyWorker()
    folder.write_batch(spec, [worker.run(task) for task in spec.tasks()])
    folder.consolidate(spec)
    return tables(folder.path)


def test_a_killed_worker_has_its_batch_retried(tmp_path: Path, reference) -> None:
    out = tmp_path / "s"
    watched = start(*FAULT_STUDY, "--out", str(out), "--workers", "2", "--batch-size", "2")
    try:
        wait_for(lambda: watched.workers(), what="a Ray worker running a batch")
        victim = watched.workers()[0]
        victim.kill()  # SIGKILL by pid, mid-batch
        finish(watched)
    finally:
        _kill_tree(watched)
    assert watched.process.returncode == 0, watched.stderr
    runs, trials = tables(out)
    assert runs.equals(reference[0]) and trials.equals(reference[1])  # every run exactly once, none failed
    assert_no_ray_left(watched)


def test_resume_after_the_driver_is_killed(tmp_path: Path, reference) -> None:
    out = tmp_path / "s"
    watched = start(*FAULT_STUDY, "--out", str(out), "--workers", "2", "--batch-size", "2")
    try:
        wait_for(lambda: len(list((out / "parts").glob("runs-*.parquet"))) >= 1, what="a finished batch")
        os.kill(watched.process.pid, signal.SIGKILL)  # the driver dies at once, mid-study
        finish(watched)
    finally:
        _kill_tree(watched)
    kept = StudyDir(out).done()
    assert 2 <= len(kept) < N_FAULT_RUNS
    resumed = finish(start(*FAULT_STUDY, "--out", str(out), "--workers", "2", "--batch-size", "2"))
    assert resumed.process.returncode == 0, resumed.stderr
    assert f"resumed: {len(kept)} runs were already done" in resumed.stdout
    runs, trials = tables(out)
    assert runs.equals(reference[0]) and trials.equals(reference[1])
    assert_no_ray_left(resumed)


def test_ctrl_c_stops_cleanly_keeping_finished_batches(tmp_path: Path) -> None:
    out = tmp_path / "s"
    watched = start(*FAULT_STUDY, "--out", str(out), "--workers", "2", "--batch-size", "2")
    try:
        wait_for(lambda: len(list((out / "parts").glob("runs-*.parquet"))) >= 1, what="a finished batch")
        os.killpg(watched.process.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        finish(watched, timeout=120)
    finally:
        _kill_tree(watched)
    assert watched.process.returncode == 130, watched.stderr
    assert "SIGINT: stopping; finished batches are kept" in watched.stderr
    assert "run the same command to finish" in watched.stderr
    runs, trials = tables(out)  # merged, whole files
    assert 2 <= runs.num_rows < N_FAULT_RUNS and set(runs.column("status").to_pylist()) == {OK}
    assert trials.num_rows == 60 * runs.num_rows
    assert not list((out / "parts").glob("*"))
    assert_no_ray_left(watched)


# ---------------------------------------------------------------- a cluster
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_cluster() -> Iterator[str]:
    """``ray start --head`` on 127.0.0.1 with its own temp folder; its processes are ended by pid afterwards."""
    temp = Path(tempfile.mkdtemp(prefix="rlbmi-ray-", dir="/tmp"))
    port = _free_port()
    command = [str(RAY_BIN), "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
               "--include-dashboard=false", f"--temp-dir={temp}", "--disable-usage-stats"]  # fmt: skip
    try:
        started = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=120)
        assert started.returncode == 0, started.stderr[-2000:]
        yield f"127.0.0.1:{port}"
    finally:
        ours = []
        for process in psutil.process_iter():
            try:
                if str(temp) in " ".join(process.cmdline()):
                    ours.append(process)
            except psutil.Error:
                pass
        everything = {p.pid: p for p in ours}
        for process in ours:
            for child in _tree(process.pid):
                everything[child.pid] = child
        for process in everything.values():
            with contextlib.suppress(psutil.Error):
                process.kill()
        psutil.wait_procs(list(everything.values()), timeout=10)
        shutil.rmtree(temp, ignore_errors=True)


def test_study_joins_a_cluster_through_address(tmp_path: Path, ray_cluster: str, reference) -> None:
    out = tmp_path / "s"
    watched = finish(start(*FAULT_STUDY, "--out", str(out), "--address", ray_cluster, "--batch-size", "3"))
    assert watched.process.returncode == 0, watched.stderr
    runs, trials = tables(out)
    assert runs.equals(reference[0]) and trials.equals(reference[1])  # local or cluster: the same tables
    # The cluster was joined, not started: the study's own tree held no raylet.
    assert not any("raylet" in c for c in watched.seen.values())


# ---------------------------------------------------------------- issue 24's findings
def test_finding_15_and_27_a_study_whose_every_run_fails_on_ray(tmp_path: Path) -> None:
    """Every run fails: runs.parquet holds the errors, show / query / a resume work; stderr is a pipe here, so
    the progress is whole lines per tenth of the runs (finding 27), no ``\\r``."""
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a recording")
    out = tmp_path / "s"
    command = [
        sys.executable,
        "-m",
        "app",
        "study",
        "run",
        "--recording",
        str(junk),
        "--seeds",
        "0-9",
        "--out",
        str(out),
    ]
    done = subprocess.run([*command, "--batch-size", "1"], capture_output=True, text=True, env=ENV, timeout=300)
    assert done.returncode == 1, done.stderr
    assert "\r" not in done.stderr and "Traceback" not in done.stderr
    progress = [line for line in done.stderr.splitlines() if line.startswith("runs: ")]
    assert len(progress) == 10 and progress[-1].startswith("runs: 100% (10/10), 10 failed")
    assert "10 runs failed; first: " in done.stderr
    runs = pq.read_table(out / "runs.parquet")
    assert runs.num_rows == 10 and set(runs.column("status").to_pylist()) == {FAILED}
    assert all(error.startswith("RecordingError") for error in runs.column("error").to_pylist())
    show = subprocess.run([sys.executable, "-m", "app", "study", "show", str(out)], capture_output=True, text=True,
                          env=ENV, timeout=120)  # fmt: skip
    assert show.returncode == 0 and "0 runs finished, 10 failed, of 10" in show.stdout, show.stderr
    query = subprocess.run([sys.executable, "-m", "app", "study", "query", str(out), "select count(error) from runs"],
                           capture_output=True, text=True, env=ENV, timeout=120)  # fmt: skip
    assert query.returncode == 0 and query.stdout.split()[-1] == "10", query.stderr
    quiet = subprocess.run([*command, "--quiet"], capture_output=True, text=True, env=ENV, timeout=300)  # a resume
    assert quiet.returncode == 1 and not [line for line in quiet.stderr.splitlines() if line.startswith("runs: ")]


def test_finding_26_a_killed_driver_leaves_no_ray_agents(tmp_path: Path) -> None:
    out = tmp_path / "s"
    watched = start(*FAULT_STUDY, "--out", str(out), "--workers", "2", "--batch-size", "2")
    try:
        wait_for(lambda: len(list((out / "parts").glob("runs-*.parquet"))) >= 1, what="a finished batch")
        time.sleep(0.5)
        agents = [pid for pid, command in watched.seen.items() if "agent" in command.lower()]  # Ray's two agents
        assert len(agents) >= 1, list(watched.seen.values())
        os.kill(watched.process.pid, signal.SIGKILL)
        watched.stdout, watched.stderr = watched.process.communicate(timeout=30)  # its pipes closed
        start_wait = time.monotonic()
        assert_no_ray_left(watched, timeout=20.0)  # without the watchdog the agents stay about 60 s
        assert time.monotonic() - start_wait < 20
    finally:
        _kill_tree(watched)
