"""Nothing lost, nothing hung (issue 13): outputs written whole or not at all, children that end with the run,
signals in every phase, absurd limits refused in one line, full disks."""

from __future__ import annotations

import csv
import dataclasses
import errno
import io
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import rrd_verify, verdict_cells
from rerun.chunk import RrdReader

from app.cli.main import main
from app.experiment import loop as loop_module
from app.experiment.live_attribution import LiveAttribution
from app.experiment.loop import run_session
from app.experiment.metrics import metrics_columns, write_metrics
from app.experiment.outputs import OutputError, atomic_file, atomic_path, atomic_text, check_outputs
from app.experiment.scenarios import get_scenario
from app.recordings import RecordingError, load_recording
from app.runs import plan as plan_module
from app.runs.observers import AttributionObserver, Ending, MetricsObserver, Step
from app.runs.options import RunOptions
from app.runs.signals import StopNow, hold_signals, install_startup_handlers
from app.viz.blueprint import build_blueprint
from app.viz.recorder import RecorderProcess, Stream
from decoder.qktd import QKTD, DivergenceError

PY = sys.executable
VERDICTS = ("user", "decoder", "undetermined")
"""The words of a failed trial's attribution cells."""
RUN = ["run", "--scenario", "paper-exp1", "--headless", "--grid-size", "16"]


def partials(folder: Path) -> list[Path]:
    return sorted(folder.glob(".*.partial"))


def rows_of(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


def recorded_trials(path: Path) -> set[int]:
    trials: set[int] = set()
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/metrics/success" and "trial" in chunk.timeline_names:
            trials.update(chunk.to_record_batch().column("trial").to_pylist())
    return trials


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def cli(*args: str, cwd: Path | None = None, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    return subprocess.run([PY, "-m", "app", *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)


def popen(*args: str, **kwargs) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    return subprocess.Popen(
        [PY, "-m", "app", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, **kwargs
    )


def children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    try:
        return [int(p) for p in path.read_text().split()]
    except FileNotFoundError:
        return []


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def wait_gone(pid: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(pid), f"child {pid} outlived the run"


def wait_for_child(pid: int, timeout: float = 60) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = children(pid)
        if found:
            return found[0]
        time.sleep(0.05)
    pytest.fail("the run started no child")


def wait_for_bytes(folder: Path, size: int, process: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(p.exists() and p.stat().st_size >= size for p in partials(folder)):
            return
        assert process.poll() is None, process.stderr.read()
        time.sleep(0.02)
    pytest.fail("nothing recorded in time")


# ------------------------------------------------------------------ item 1: outputs
def test_replay_refuses_to_overwrite_its_own_input(tmp_path, capsys) -> None:
    table = tmp_path / "x.csv"
    table.write_text("target,unit_0,unit_1\nA,1.0,2.0\nB,2.0,1.0\nA,1.5,2.5\n")
    before = table.read_bytes()
    assert main(["replay", str(table), "--headless", "--metrics", str(table)]) == 2
    assert "is the input file" in one_line_error(capsys)
    assert main(["replay", str(table), "--headless", "--save", str(table)]) == 2
    assert "is the input file" in one_line_error(capsys)
    link = tmp_path / "link.csv"
    link.symlink_to(table)
    assert main(["replay", str(table), "--headless", "--metrics", str(link)]) == 2  # links resolved first
    assert "is the input file" in one_line_error(capsys)
    assert table.read_bytes() == before and partials(tmp_path) == []


def test_outputs_on_one_path_devices_and_hard_links_are_refused(tmp_path, capsys) -> None:
    path = tmp_path / "p"
    assert main([*RUN, "--save", str(path), "--metrics", str(path)]) == 2
    assert "also the" in one_line_error(capsys)
    assert main([*RUN, "--metrics", "/dev/null"]) == 2
    assert "not a regular file" in one_line_error(capsys)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert main([*RUN, "--metrics", str(fifo)]) == 2
    assert "not a regular file" in one_line_error(capsys)
    (tmp_path / "a.csv").write_text("old\n")
    os.link(tmp_path / "a.csv", tmp_path / "b.csv")
    assert main([*RUN, "--metrics", str(tmp_path / "b.csv")]) == 2
    assert "hard links" in one_line_error(capsys)
    assert (tmp_path / "a.csv").read_text() == "old\n"
    assert main([*RUN, "--metrics", str(tmp_path / ("n" * 256))]) == 2
    assert "longer than" in one_line_error(capsys)


def test_a_symlinked_output_replaces_its_target_and_keeps_the_link(tmp_path) -> None:
    target, link = tmp_path / "real.csv", tmp_path / "link.csv"
    target.write_text("old\n")
    link.symlink_to(target)
    assert main([*RUN, "--trials", "3", "--metrics", str(link)]) == 0
    assert link.is_symlink() and rows_of(target)[0][0] == "trial" and len(rows_of(target)) == 4


def test_a_name_of_255_bytes_is_written_whole(tmp_path) -> None:
    path = tmp_path / ("m" * 251 + ".csv")
    assert main([*RUN, "--trials", "3", "--metrics", str(path)]) == 0
    assert len(rows_of(path)) == 4 and partials(tmp_path) == []


def test_a_failed_write_keeps_the_old_file_and_leaves_no_partial(tmp_path) -> None:
    path = tmp_path / "t.csv"
    path.write_text("old\n")
    with pytest.raises(RuntimeError), atomic_text(path, what="the table") as handle:
        handle.write("half a ")
        raise RuntimeError("crash mid-write")
    assert path.read_text() == "old\n" and partials(tmp_path) == []
    with pytest.raises(ValueError, match="is the input file"):
        check_outputs({"--metrics": path}, inputs=[path])


def test_a_run_that_crashes_at_trial_2_keeps_the_old_outputs(tmp_path, monkeypatch) -> None:
    metrics, rrd = tmp_path / "m.csv", tmp_path / "r.rrd"
    metrics.write_text("old table\n")
    rrd.write_bytes(b"old recording")

    real_trials = loop_module.trials

    def crashing(scenario, seed, **kwargs):
        for number, item in enumerate(real_trials(scenario, seed, **kwargs), start=1):
            if number == 2:
                raise RuntimeError("the loop crashed")
            yield item

    monkeypatch.setattr(loop_module, "trials", crashing)
    with pytest.raises(RuntimeError, match="crashed"):
        main([*RUN, "--metrics", str(metrics), "--save", str(rrd)])
    assert metrics.read_text() == "old table\n" and rrd.read_bytes() == b"old recording"
    assert partials(tmp_path) == []


@pytest.mark.slow
def test_two_runs_on_one_path_each_write_a_whole_file(tmp_path) -> None:
    args = ["--save", str(tmp_path / "r.rrd"), "--metrics", str(tmp_path / "m.csv")]
    runs = [popen(*RUN, "--trials", "12", "--seed", str(seed), *args) for seed in (1, 2)]
    for run in runs:
        _, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
    assert rrd_verify(tmp_path / "r.rrd").returncode == 0
    assert recorded_trials(tmp_path / "r.rrd") == set(range(1, 13))  # one run's trials, not a mix
    rows = rows_of(tmp_path / "m.csv")
    assert [int(r[0]) for r in rows[1:]] == list(range(1, 13))
    tables = []
    for seed in (1, 2):
        session = run_session(get_scenario("paper-exp1").with_overrides(n_trials=12), seed=seed)
        write_metrics(session, tmp_path / f"expected{seed}.csv")
        tables.append(rows_of(tmp_path / f"expected{seed}.csv"))
    assert rows in tables
    assert partials(tmp_path) == []


# ------------------------------------------------------------------ item 7: full disk
@pytest.fixture
def tiny_disk(tmp_path):
    """A 2 MB tmpfs (root only); skipped with the reason where it cannot be mounted."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip() or 'not root'}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)


def _fill(folder: Path) -> None:
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError:
        pass
    finally:
        os.close(fd)


def test_a_full_disk_under_metrics_is_one_line_exit_1_old_file_intact(tiny_disk, capsys) -> None:
    table = tiny_disk / "m.csv"
    table.write_text("old\n")
    _fill(tiny_disk)
    assert main([*RUN, "--metrics", str(table)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(table) in err[0] and "No space left on device" in err[0]
    assert table.read_text() == "old\n" and partials(tiny_disk) == []


def test_a_full_disk_under_save_is_one_line_exit_1_old_file_intact(tiny_disk, capsys) -> None:
    rrd = tiny_disk / "r.rrd"
    rrd.write_bytes(b"old recording")
    assert main(["run", "--scenario", "paper-exp1", "--headless", "--grid-size", "64", "--save", str(rrd)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(rrd) in err[0] and "No space left on device" in err[0], err
    assert rrd.read_bytes() == b"old recording" and partials(tiny_disk) == []


# ------------------------------------------------------------------ item 2: children
@pytest.mark.slow
def test_connect_without_a_viewer_gives_up_in_bounded_time(capsys) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    started = time.monotonic()
    assert main([*RUN, "--trials", "3", "--connect", f"rerun+http://127.0.0.1:{port}/proxy"]) == 1
    assert time.monotonic() - started < 30
    err = one_line_error(capsys)
    assert "no viewer answers" in err and "10 s" in err


@pytest.mark.parametrize("url", ["http//x:y", "rerun+http://127.0.0.1:99999/proxy", "ftp://h:1/", "rerun+http://h"])
def test_a_malformed_connect_url_is_one_line_exit_2(url, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main([*RUN, "--connect", url])
    assert exit_.value.code == 2
    assert "--connect" in one_line_error(capsys)


@pytest.mark.slow
def test_a_stalled_recorder_is_given_up_in_bounded_time(tmp_path) -> None:
    session = run_session(get_scenario("paper-exp1").with_overrides(n_trials=6), seed=0)
    stream = Stream("stall", [("file", str(tmp_path / "s.rrd"))])
    recorder = RecorderProcess(
        stream,
        queue_trials=1,
        stall_secs=1.0,
        action_names=session.action_names,
        target_labels=session.target_labels,
        arm=session.arm_scene,
        description="",
    )
    os.kill(recorder.pid, signal.SIGSTOP)
    started = time.monotonic()
    big = np.zeros(1 << 17)  # each message larger than the pipe's buffer
    for record in session.trials * 4:
        recorder.log_trial(record, None, attribution={"padding": big})
    failure = recorder.close()
    assert time.monotonic() - started < 30
    assert failure is not None and "stalled" in failure and "\n" not in failure
    wait_gone(recorder.pid)


@pytest.mark.slow
def test_a_killed_recorder_is_one_line_and_the_table_is_still_whole(tmp_path) -> None:
    rrd, table = tmp_path / "r.rrd", tmp_path / "m.csv"
    rrd.write_bytes(b"old recording")
    run = popen("run", "--scenario", "reorganization", "--seed", "1", "--headless", "--grid-size", "16",
                "--save", str(rrd), "--metrics", str(table))  # fmt: skip
    wait_for_bytes(tmp_path, 100_000, run)
    os.kill(children(run.pid)[0], signal.SIGKILL)
    _, err = run.communicate(timeout=300)
    assert run.returncode == 1, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "could not write the recording" in lines[0] and "Traceback" not in err
    rows = rows_of(table)
    assert [int(r[0]) for r in rows[1:]] == list(range(1, 121))  # every trial: the run went on without it
    full = run_session(get_scenario("reorganization"), seed=1)
    failed = [r for r, t in zip(rows[1:], full.trials, strict=True) if not t.success]
    hindsight = rows[0].index("attribution")
    assert failed and all(r[hindsight] in VERDICTS for r in failed)  # hindsight column complete
    assert rrd.read_bytes() == b"old recording" and partials(tmp_path) == []


@pytest.mark.slow
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_ends_the_recorder_child_with_the_run(tmp_path, signum, code) -> None:
    run = popen("run", "--scenario", "reorganization", "--headless", "--grid-size", "16",
                "--save", str(tmp_path / "r.rrd"))  # fmt: skip
    wait_for_bytes(tmp_path, 100_000, run)
    child = children(run.pid)[0]
    run.send_signal(signum)
    _, err = run.communicate(timeout=120)
    assert run.returncode == code and "Traceback" not in err
    wait_gone(child)
    assert rrd_verify(tmp_path / "r.rrd").returncode == 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_serve_prints_its_url_first_and_sigint_ends_the_server(tmp_path, monkeypatch) -> None:
    # Long enough that the signal lands during the trials (after the last one, Ctrl-C ends the serving: exit 0).
    run = popen("run", "--scenario", "paper-exp2", "--trials", "3000", "--grid-size", "16", "--serve")
    first = run.stdout.readline()
    assert first.startswith("web viewer: http://127.0.0.1:")
    assert run.poll() is None  # printed before the trials, while the run goes on
    server = wait_for_child(run.pid)
    time.sleep(1.0)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=120)
    assert run.returncode == 130 and "Traceback" not in err
    for pid in [server, *children(server)]:
        wait_gone(pid)


@pytest.mark.slow
def test_an_epoch_replay_prints_its_web_viewer_before_the_epochs(tmp_path) -> None:
    from app.recordings.examples import synthetic_recording

    recording = synthetic_recording(n_trials=48, n_units=12, n_targets=4, seed=0, depth_hz=6.0)
    data = tmp_path / "d.npz"
    np.savez(data, states=recording.states, targets=np.array(recording.target_labels)[recording.targets])
    run = popen("replay", str(data), "--epochs", "400", "--serve")
    first = run.stdout.readline()
    assert first.startswith("web viewer: http://127.0.0.1:")
    assert run.poll() is None  # said while the epochs run, so the viewer can follow them
    server = wait_for_child(run.pid)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=120)
    assert run.returncode == 130 and "Traceback" not in err, err
    for pid in [server, *children(server)]:
        wait_gone(pid)


@pytest.mark.slow
def test_a_killed_parent_takes_the_web_server_down(tmp_path) -> None:
    run = popen("run", "--scenario", "paper-exp2", "--grid-size", "16", "--serve")
    assert run.stdout.readline().startswith("web viewer:")
    server = next(pid for pid in children(run.pid) if "rerun" in Path(f"/proc/{pid}/cmdline").read_text())
    run.kill()
    run.communicate(timeout=60)
    wait_gone(server)


# ------------------------------------------------------------------ item 3: signals in every phase
def _wait_for_mapped(pid: int, library: str, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if library in Path(f"/proc/{pid}/maps").read_text():
                return
        except FileNotFoundError:
            break
        time.sleep(0.005)
    pytest.fail(f"{library} never loaded")


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.3, 0.8, 1.5, 2.5])
def test_ctrl_c_during_start_up_exits_130_without_a_traceback(tmp_path, delay) -> None:
    # As a terminal does it: SIGINT to the whole process group. The clock starts once the app's own imports run
    # (numpy mapped): before that the interpreter is still reading its own site module, which no program can
    # guard (Python itself prints "Fatal Python error: init_import_site" then).
    run = popen(*RUN, "--save", str(tmp_path / "r.rrd"), start_new_session=True)
    _wait_for_mapped(run.pid, "numpy")
    time.sleep(delay)
    os.killpg(run.pid, signal.SIGINT)
    _, err = run.communicate(timeout=120)
    assert run.returncode in (130, 0), err
    assert "Traceback" not in err, err
    assert partials(tmp_path) == []


def test_a_start_up_signal_during_an_import_is_held_until_the_import_is_done(tmp_path, monkeypatch) -> None:
    # Raised inside an import, KeyboardInterrupt can abort the interpreter (torch's C++ calls back into Python) or
    # make it die of the signal instead of exiting 130: the start-up handler holds it until the import returns.
    (tmp_path / "signalled_module.py").write_text(
        "import os, signal, time\nos.kill(os.getpid(), signal.SIGINT)\ntime.sleep(0.3)\nWHOLE = True\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    previous = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    install_startup_handlers()
    try:
        with pytest.raises(KeyboardInterrupt):
            import signalled_module  # noqa: F401

            time.sleep(10)  # the held signal lands here, once the import is done
        assert sys.modules["signalled_module"].WHOLE
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        sys.modules.pop("signalled_module", None)


def test_a_start_up_signal_inside_hold_signals_lands_once_the_block_is_left(tmp_path) -> None:
    previous = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    install_startup_handlers()
    steps = []
    try:
        with pytest.raises(StopNow) as stopped:
            with hold_signals():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.2)
                steps.append("made")
            steps.append("named")  # the held signal lands at the first check after the block
            time.sleep(10)
        assert stopped.value.signum == signal.SIGTERM
        assert steps[0] == "made"
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def test_a_signal_during_the_hindsight_attribution_skips_it_and_writes_a_whole_table(
    tmp_path, monkeypatch, capsys
) -> None:
    original = LiveAttribution.session_attribution

    def interrupted(self, session):
        os.kill(os.getpid(), signal.SIGINT)  # arrives while the hindsight form is computed
        return original(self, session)

    monkeypatch.setattr(LiveAttribution, "session_attribution", interrupted)
    table = tmp_path / "m.csv"
    assert main(["run", "--scenario", "reorganization", "--trials", "30", "--headless", "--metrics", str(table)]) == 130
    assert "hindsight attribution is skipped" in capsys.readouterr().err
    rows = rows_of(table)
    assert len(rows) == 31 and rows[0] == metrics_columns(("left", "right"))
    hindsight, causal = rows[0].index("attribution"), rows[0].index("attribution_causal")
    assert all(r[hindsight] == "" == r[hindsight + 2] for r in rows[1:])  # hindsight skipped, its p_user too
    assert any(r[causal] in VERDICTS for r in rows[1:])  # causal complete


def test_a_signal_during_the_trials_keeps_the_hindsight_column(tmp_path, monkeypatch) -> None:
    full = run_session(get_scenario("reorganization"), seed=0)  # before the loop is patched
    real_trials = loop_module.trials

    def stop_at_trial_10(scenario, seed, **kwargs):
        for item in real_trials(scenario, seed, **kwargs):
            if item[0].trial == 10:
                os.kill(os.getpid(), signal.SIGTERM)
            yield item

    monkeypatch.setattr(loop_module, "trials", stop_at_trial_10)
    table = tmp_path / "m.csv"
    assert main(["run", "--scenario", "reorganization", "--headless", "--metrics", str(table)]) == 143
    rows = rows_of(table)
    assert len(rows) - 1 in (10, 11)
    failed = [r for r, t in zip(rows[1:], full.trials, strict=False) if not t.success]
    assert all(r[rows[0].index("attribution")] in VERDICTS for r in failed)


# ------------------------------------------------------------------ item 4: limits
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--trials", "99999999999999999999"], "<= 10,000,000"),
        (["--trials", "10000000000"], "<= 10,000,000"),
        (["--grid-size", "1"], "[2, 4096]"),
        (["--grid-size", "20000"], "[2, 4096]"),
        (["--kernel-size", "1e-160"], "square underflows"),
        (["--step-size", "1e308"], "(0, 2)"),
    ],
)
def test_absurd_limits_are_refused_in_one_line(args, message, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main([*RUN, *args])
    assert exit_.value.code == 2
    assert message in one_line_error(capsys)


def test_the_smallest_grid_really_works(tmp_path) -> None:
    rrd = tmp_path / "g.rrd"
    assert main([*RUN, "--trials", "4", "--grid-size", "2", "--save", str(rrd)]) == 0
    assert rrd_verify(rrd).returncode == 0


def test_a_grid_too_large_for_the_free_memory_is_refused(tmp_path, monkeypatch, capsys) -> None:
    class Little:
        available = 1 << 30

    monkeypatch.setattr(plan_module.psutil, "virtual_memory", lambda: Little())
    assert main([*RUN, "--grid-size", "4096", "--save", str(tmp_path / "g.rrd")]) == 2
    err = one_line_error(capsys)
    assert "free memory" in err and "at most" in err
    assert list(tmp_path.iterdir()) == []


def test_the_decoder_refuses_a_kernel_size_whose_square_underflows_and_a_diverging_q() -> None:
    with pytest.raises(ValueError, match="kernel_size"):
        QKTD(n_actions=2, kernel_size=1e-160)
    decoder = QKTD(n_actions=2, kernel_size=1.0, step_size=1e308)
    decoder.update(np.ones(3), 0, 1.0)  # the first TD error is 0 by the paper's convention
    with pytest.raises(DivergenceError, match="step_size"):
        for _ in range(4):
            decoder.update(np.ones(3), 0, -1e308)
    assert np.isfinite(decoder.q_of(np.ones(3))).all()


def _npz_with_states_member(path: Path, member: bytes) -> None:
    targets = io.BytesIO()
    np.save(targets, np.array(["A", "B", "A"]))
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("states.npy", member)
        archive.writestr("targets.npy", targets.getvalue())


def test_npz_members_without_npy_magic_or_with_a_lying_header_are_refused(tmp_path) -> None:
    _npz_with_states_member(tmp_path / "a.npz", b"not an array at all")
    with pytest.raises(RecordingError, match=r"no valid \.npy header"):
        load_recording(tmp_path / "a.npz")
    raw = io.BytesIO()
    np.save(raw, np.ones((3, 2)))
    data = raw.getvalue()
    length = struct.unpack("<H", data[8:10])[0]
    header = data[10 : 10 + length].replace(b"(3, 2)", b"(100000000000, 2)").rstrip(b" \n")
    header += b" " * (length - len(header) - 1) + b"\n"
    _npz_with_states_member(tmp_path / "b.npz", data[:10] + header + data[10 + length :])
    with pytest.raises(RecordingError, match=r"claims shape \(100000000000, 2\)"):
        load_recording(tmp_path / "b.npz")


@pytest.mark.parametrize(("rate", "message"), [(1e302, "above 10000 Hz"), (1e-310, "below 1e-06 Hz")])
def test_rates_outside_a_physiological_range_are_refused(tmp_path, rate, message) -> None:
    states = np.array([[rate, 1.0], [2.0, 3.0], [1.0, 2.0]])
    np.savez(tmp_path / "r.npz", states=states, targets=np.array(["A", "B", "A"]))
    with pytest.raises(RecordingError, match=message):
        load_recording(tmp_path / "r.npz")


# ------------------------------------------------------------------ item 5
@pytest.mark.slow
def test_the_recording_holds_every_trial_of_the_table_after_a_stop(tmp_path) -> None:
    rrd, table = tmp_path / "r.rrd", tmp_path / "m.csv"
    run = popen("run", "--scenario", "reorganization", "--headless", "--grid-size", "16",
                "--save", str(rrd), "--metrics", str(table))  # fmt: skip
    wait_for_bytes(tmp_path, 150_000, run)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=120)
    assert run.returncode == 130, err
    n = len(rows_of(table)) - 1
    assert n >= 1 and recorded_trials(rrd) == set(range(1, n + 1))


def test_serve_on_a_port_in_use_is_one_line_exit_1(tmp_path, capsys) -> None:
    holder = socket.socket()
    try:
        holder.bind(("127.0.0.1", 9876))
        holder.listen()
    except OSError:
        pass  # something listens there already: the same case
    try:
        assert main([*RUN, "--trials", "2", "--serve", "--save", str(tmp_path / "r.rrd")]) == 1
    finally:
        holder.close()
    err = one_line_error(capsys)
    assert "port is in use" in err
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ the plan and the observers, each alone
def test_the_metrics_observer_writes_the_trials_it_saw_once(tmp_path) -> None:
    session = run_session(get_scenario("lapses").with_overrides(n_trials=25), seed=3)
    who = AttributionObserver()
    observer = MetricsObserver(tmp_path / "m.csv", session.action_names)
    for record in session.trials[:20]:
        step = Step(record, session.decoder, session)
        who.observe(step)
        observer.observe(step)
    assert not (tmp_path / "m.csv").exists()  # nothing is written before the end
    cut = dataclasses.replace(session, trials=session.trials[:20])
    attribution = who.final(cut)
    assert observer.finish(Ending(cut, attribution)) is None
    rows = rows_of(tmp_path / "m.csv")
    assert [int(r[0]) for r in rows[1:]] == list(range(1, 21))
    assert [tuple(r[-4:]) for r in rows[1:]] == [verdict_cells(attribution, t) for t in range(1, 21)]
    skipped = who.causal_only(cut)
    assert observer.finish(Ending(cut, skipped)) is None
    rows = rows_of(tmp_path / "m.csv")[1:]
    assert [(r[-4], r[-2]) for r in rows] == [("", "")] * 20  # the hindsight form skipped: its cells empty
    assert [tuple(r[-4:]) for r in rows] == [verdict_cells(skipped, t) for t in range(1, 21)]
    assert partials(tmp_path) == []


def test_the_plan_makes_its_temporary_file_beside_the_destination(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("RERUN", raising=False)
    scenario = get_scenario("long-session").with_overrides(n_trials=1200)
    options = RunOptions(save=tmp_path / "r.rrd", headless=True, grid_size=16)
    plan = _plan(scenario, options)
    try:
        assert plan.save == tmp_path / "r.rrd" and plan.save_temp.parent == tmp_path
        assert plan.save_temp.name.startswith(".r.rrd.") and plan.save_temp.name.endswith(".partial")
        assert plan.stream.sinks == [("file", str(plan.save_temp))]
        assert plan.frame_every == 3 and any("every 3 trials" in n for n in plan.notices)
    finally:
        plan.discard()
    assert list(tmp_path.iterdir()) == []
    bare = _plan(scenario, RunOptions(headless=True))
    assert bare.stream is None and not bare.recording and bare.save_temp is None


def _plan(scenario, options: RunOptions) -> plan_module.OutputPlan:
    return plan_module.plan_outputs(
        name=scenario.name,
        seed=0,
        options=options,
        n_trials=scenario.n_trials,
        n_actions=2,
        blueprint=lambda: build_blueprint(("left", "right")),
    )


# ------------------------------------------------------------------ one atomic writer for every file
def _no_space() -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_atomic_path_names_its_temporary_file_by_the_one_scheme_and_keeps_the_old_file(tmp_path) -> None:
    path = tmp_path / "t.bin"
    path.write_bytes(b"old")
    with atomic_path(path, what="the file") as temp:
        assert temp.parent == tmp_path and re.fullmatch(r"\.t\.bin\.[^.]+\.partial", temp.name), temp.name
        temp.write_bytes(b"new")
        assert path.read_bytes() == b"old"  # not replaced before the block completes
    assert path.read_bytes() == b"new" and partials(tmp_path) == []
    with pytest.raises(RuntimeError, match="crash"), atomic_path(path, what="the file") as temp:
        temp.write_bytes(b"half")
        raise RuntimeError("crash mid-write")
    assert path.read_bytes() == b"new" and partials(tmp_path) == []
    with (
        pytest.raises(OutputError, match=r"^could not write the file .*t\.bin: No space left on device$"),
        atomic_file(path, what="the file") as handle,
    ):
        handle.write(b"half")
        raise _no_space()
    assert path.read_bytes() == b"new" and partials(tmp_path) == []
    with atomic_file(path, what="the file", mode="w") as handle:
        handle.write("é\r\n")  # text: UTF-8, the line's end as written
    assert path.read_bytes() == "é\r\n".encode()


def _comparison(tmp_path: Path):
    from app.runs.compare import run_comparison

    rng = np.random.default_rng(0)
    data = tmp_path / "c.npz"
    np.savez(data, states=rng.normal(10.0, 2.0, (8, 4)), targets=np.array(["A", "B"] * 4))
    return run_comparison(["qktd"], recording=load_recording(data), frames=False)


def _curve():
    from app.study.summary import LearningCurve

    trials = np.arange(1, 6)
    return LearningCurve("paper-exp1", "default", trials, np.full(5, 0.5), np.full(5, 0.2), np.full(5, 0.8), runs=3)


def test_every_writer_keeps_the_old_file_when_it_fails_mid_write(tmp_path, monkeypatch) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq
    from matplotlib.figure import Figure

    from app.study import results
    from app.study.spec import spec_from_args
    from app.viz import compare, report
    from app.viz import study as study_figures

    def half_then_fail(where) -> None:
        Path(where).write_bytes(b"half a file")
        raise _no_space()

    comparison = _comparison(tmp_path)
    spec = spec_from_args(scenarios=["paper-exp1"], recordings=[], seeds="0-1", grid=[])
    figures = tmp_path / study_figures.FIGURES_DIR
    figures.mkdir()
    cases = {  # the file, the write, what fails in it
        tmp_path / "fig.png": (lambda p: report.save_figure(Figure(), p), (Figure, "savefig")),
        figures / "learning_curves.png": (
            lambda p: study_figures.write_figures(spec, tmp_path, [], [_curve()]),
            (Figure, "savefig"),
        ),
        tmp_path / "runs.parquet": (lambda p: results.write_table(p, pa.table({"a": [1]})), (pq, "write_table")),
        tmp_path / "study.rrd": (
            lambda p: study_figures.write_recording(p, [_curve()], summary_markdown="# s"),
            (study_figures, "_log_curves"),
        ),
        tmp_path / "compare-c_npz-seed0-summary.csv": (
            lambda p: compare.write_figures(comparison, tmp_path),
            (type(comparison), "rows"),
        ),
    }
    for path, (write, (owner, name)) in cases.items():
        path.write_bytes(b"old")
        with monkeypatch.context() as patch:
            patch.setattr(owner, name, lambda *args, _path=path, **kwargs: half_then_fail(temp_of(args, kwargs, _path)))
            with pytest.raises(OutputError, match="No space left on device") as error:
                write(path)
        assert str(path) in str(error.value) and "\n" not in str(error.value), path
        assert path.read_bytes() == b"old" and partials(path.parent) == [], path
        write(path)  # unpatched: the new file replaces the old one, nothing left beside it
        assert path.read_bytes() != b"old" and partials(path.parent) == [], path


def temp_of(args: tuple, kwargs: dict, path: Path) -> Path:
    """The temporary file a patched writer was handed (a path argument beside ``path``), else a new one there."""
    for value in (*args, *kwargs.values()):
        if isinstance(value, str | Path) and Path(value).name.endswith(".partial"):
            return Path(value)
    return sorted(path.parent.glob(f".{path.name}.*.partial"))[-1]


def test_a_full_disk_under_the_study_tables_and_figures_is_one_line_old_files_intact(tiny_disk) -> None:
    import pyarrow as pa
    from matplotlib.figure import Figure

    from app.study.results import write_table
    from app.viz.report import save_figure

    table, figure = tiny_disk / "runs.parquet", tiny_disk / "fig.png"
    table.write_bytes(b"old table")
    figure.write_bytes(b"old figure")
    _fill(tiny_disk)
    big = pa.table({"x": np.random.default_rng(0).random(500_000)})
    with pytest.raises(OutputError, match=r"the study table .*runs\.parquet: .*No space left on device"):
        write_table(table, big)
    fig = Figure(figsize=(20, 20), dpi=100)
    fig.add_subplot().imshow(np.random.default_rng(0).random((400, 400)))
    with pytest.raises(OutputError, match=r"the figure .*fig\.png: No space left on device"):
        save_figure(fig, figure)
    assert table.read_bytes() == b"old table" and figure.read_bytes() == b"old figure" and partials(tiny_disk) == []
