"""Long sessions, interruptions, determinism and bad input: nothing may cost data or confuse."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port, read_rows, rrd_compare, rrd_trials, rrd_verify

from app.cli.main import main
from app.experiment.loop import run_session
from app.experiment.metrics import metrics_columns
from app.experiment.scenarios import get_scenario
from app.runs.plan import AUTO_FRAMES
from app.viz.recorder import open_stream


def partial_files(folder: Path) -> list[Path]:
    return sorted(folder.glob(".*.partial"))


def wait_for_recorded_bytes(process: subprocess.Popen, folder: Path, size: int, *, timeout: float = 120) -> None:
    """Wait until the run's temporary recording holds ``size`` bytes (its trials are under way)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(p.stat().st_size >= size for p in partial_files(folder) if p.exists()):
            return
        if process.poll() is not None:
            pytest.fail(f"the run ended before it could be interrupted: {process.stderr.read()}")
        time.sleep(0.02)
    pytest.fail("the run recorded nothing in time")


def start_run(tmp_path: Path, *extra: str, wait_bytes: int = 200_000) -> tuple[subprocess.Popen, Path, Path]:
    rrd, metrics = tmp_path / "run.rrd", tmp_path / "run.csv"
    args = ["run", "--scenario", "reorganization", "--seed", "1", "--headless", "--save", str(rrd)]
    process = subprocess.Popen(
        [sys.executable, "-m", "app", *args, "--metrics", str(metrics), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for_recorded_bytes(process, tmp_path, wait_bytes)
    return process, rrd, metrics


@pytest.mark.slow
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_at_the_end_of_the_trial_and_closes_everything(tmp_path, signum, code) -> None:
    process, rrd, metrics = start_run(tmp_path)
    process.send_signal(signum)
    _, err = process.communicate(timeout=120)
    assert process.returncode == code, err
    assert "stopping at the end of this trial" in err and "Traceback" not in err
    rows = read_rows(metrics)
    n = len(rows) - 1
    assert 2 <= n < 120
    # Whole rows, identical to the same trials of an uninterrupted run.
    full = run_session(get_scenario("reorganization"), seed=1)
    assert rows[0] == metrics_columns(full.action_names)
    assert [int(r[0]) for r in rows[1:]] == list(range(1, n + 1))
    assert [r[2] for r in rows[1:]] == [full.action_names[t.action] for t in full.trials[:n]]
    assert rrd_verify(rrd).returncode == 0
    assert rrd_trials(rrd) == set(range(1, n + 1))


@pytest.mark.slow
def test_a_killed_run_keeps_the_old_outputs_and_leaves_no_partial_file(tmp_path) -> None:
    (tmp_path / "run.rrd").write_bytes(b"old recording")
    (tmp_path / "run.csv").write_text("old,table\n")
    process, rrd, metrics = start_run(tmp_path)
    recorder = _recorder_child(process.pid)
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=60)
    assert process.returncode == -signal.SIGKILL
    assert rrd.read_bytes() == b"old recording" and metrics.read_text() == "old,table\n"
    # The recorder child dies with its parent and removes its unfinished file.
    _wait_gone(recorder)
    assert partial_files(tmp_path) == []


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def _recorder_child(pid: int) -> int:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        for child in _children(pid):  # the run's only child: its recorder (a fork)
            return child
        time.sleep(0.05)
    pytest.fail("no recorder child")


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def _wait_gone(pid: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid), f"child {pid} outlived its parent"


@pytest.mark.slow
def test_same_seed_gives_equal_recordings_and_different_seeds_differ(tmp_path) -> None:
    paths = {}
    for name, seed in (("a", "4"), ("b", "4"), ("c", "5")):
        paths[name] = tmp_path / f"{name}.rrd"
        args = ["run", "--scenario", "paper-exp1", "--seed", seed, "--headless", "--grid-size", "32"]
        assert main([*args, "--save", str(paths[name])]) == 0

    assert rrd_compare(paths["a"], paths["b"], folder=tmp_path).returncode == 0
    assert rrd_compare(paths["a"], paths["c"], folder=tmp_path).returncode != 0


def test_a_long_session_keeps_its_dictionary_bounded() -> None:
    scenario = get_scenario("long-session")
    assert scenario.n_trials == 10_000 and scenario.decoder["quantization"] > 0
    session = run_session(scenario.with_overrides(n_trials=1500), seed=0)
    sizes = [t.n_centers for t in session.trials]
    assert sizes[-1] < 0.1 * len(sizes)  # far fewer centres than trials (QKLMS merges the rest)
    assert sizes[-1] - sizes[749] < sizes[749]  # the second half adds fewer centres than the first
    assert session.decoder.n_states_seen == 1500
    assert session.success_rate > 0.85


@pytest.mark.slow
def test_long_runs_log_heavy_frames_every_kth_trial_and_say_so(tmp_path, capsys) -> None:
    rrd = tmp_path / "long.rrd"
    n = AUTO_FRAMES * 2 + 10
    args = ["run", "--scenario", "long-session", "--trials", str(n), "--headless", "--grid-size", "16"]
    assert main([*args, "--save", str(rrd)]) == 0
    assert "every 3 trials" in capsys.readouterr().err
    frames = rrd_trials(rrd, "/projection/policy")
    assert frames == {k for k in range(3, n + 1) if k % 3 == 0} | {n}
    assert rrd_trials(rrd) == set(range(1, n + 1))  # the light series stay on every trial


@pytest.mark.slow
def test_no_display_falls_back_to_saving_and_says_so(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--scenario", "paper-exp1", "--grid-size", "16"]) == 0
    assert "no display" in capsys.readouterr().err
    saved = tmp_path / "recordings" / "paper-exp1-seed0.rrd"
    assert saved.exists() and rrd_verify(saved).returncode == 0


def _listening_addresses(port: int) -> set[str]:
    """Local addresses with a socket listening on ``port`` (from /proc/net/tcp and tcp6)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.rsplit(":", 1)
            if int(hex_port, 16) == port and state == "0A":  # LISTEN
                found.add(address)
    return found


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="reads the listening sockets from /proc")
def test_serve_binds_loopback_unless_told_otherwise() -> None:
    from app.viz.blueprint import build_blueprint

    grpc_port, web_port = free_port(), free_port()
    stream = open_stream(
        recording_id="serve-test",
        blueprint=build_blueprint(("left", "right")),
        serve="127.0.0.1",
        grpc_port=grpc_port,
        web_port=web_port,
    )
    try:
        assert stream.served_at is not None and "127.0.0.1" in stream.served_at
        deadline = time.monotonic() + 20
        while not _listening_addresses(grpc_port) and time.monotonic() < deadline:
            time.sleep(0.2)
        addresses = _listening_addresses(grpc_port) | _listening_addresses(web_port)
        assert addresses and addresses <= {"0100007F"}, addresses  # 127.0.0.1 only, nothing on 0.0.0.0
    finally:
        stream.close()
        stream.server.terminate()
        stream.server.wait(timeout=20)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--frame-every", "0"], "must be > 0"),
        (["--grid-size", "-4"], "must be in [2, 4096]"),
        (["--projection", "tsne"], "invalid choice"),
        (["--save", "/nonexistent-folder/x.rrd"], "does not exist"),
        (["--epsilon", "1.5"], "in [0, 1]"),
        (["--discount", "x"], "expected a number"),
    ],
)
def test_more_bad_values_exit_2_and_write_nothing(args, message, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    try:
        code = main(["run", "--scenario", "paper-exp1", "--metrics", "m.csv", *args])
    except SystemExit as exit_:
        code = exit_.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert list(tmp_path.iterdir()) == []


def test_an_unwritable_output_folder_is_a_usage_error(capsys) -> None:
    # /proc takes no new files, even from root (for whom permission bits do not count).
    assert main(["run", "--scenario", "paper-exp1", "--metrics", "/proc/m.csv"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not writable" in err
