"""Every output flag of every command through the one output check (issue 24, deliverable 2).

``app.cli.commands.COMMAND_OUTPUTS`` lists each command's output flags; every one is fed the same bad targets (the
input, another output, the wrong kind, a device node, a FIFO, a hard link, a symlink to another output, a missing
parent, a name too long) and must be refused before any work: exit 2, one line on stderr naming the flag, every
file as it was. A full disk (``os.fsync`` patched to fail as a full disk does) is exit 1, one line, the old file
kept, no temporary file left.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from app.cli.commands import COMMAND_OUTPUTS, FOLDER, OUTPUT_FLAGS
from app.cli.main import main

GRID = ["--grid-size", "16"]
OTHER_NAMES = {"--save": "other.rrd", "--metrics": "other.csv", "--summary": "other-s.csv", "--nwb": "other.nwb"}


@dataclass(frozen=True)
class Command:
    name: str
    argv: Callable[[Path], list[str]]
    """(the recording) -> the arguments without output flags."""
    reads: bool
    """Whether the command reads the recording (an input an output may not be)."""


COMMANDS = (
    Command("run", lambda rec: ["run", "--scenario", "paper-exp1", "--trials", "4", "--headless", *GRID], False),
    Command("replay", lambda rec: ["replay", str(rec), "--headless", *GRID], True),
    Command("replay-epochs", lambda rec: ["replay", str(rec), "--epochs", "2", "--headless", *GRID], True),
    Command(
        "compare", lambda rec: ["compare", "--decoders", "qktd", "--recording", str(rec), "--headless", *GRID], True
    ),
    Command("report", lambda rec: ["report", "--replay", str(rec), *GRID], True),
    Command(
        "report-decoders",
        lambda rec: ["report", "--decoders", "qktd", "--scenario", "paper-exp1", "--trials", "4", *GRID],
        False,
    ),
    Command(
        "live", lambda rec: ["live", "--neural", "n", "--markers", "m", "--connect-secs", "1", "--headless"], False
    ),
)


def flags_of(command: Command) -> tuple[str, ...]:
    return COMMAND_OUTPUTS[command.name.split("-")[0]]


def recording(folder: Path) -> Path:
    rng = np.random.default_rng(0)
    path = folder / "rec.npz"
    np.savez(path, states=rng.random((8, 4)) * 20, targets=np.array(["A", "B"] * 4))
    return path


def snapshot(folder: Path) -> dict[str, bytes | str]:
    """Every entry under ``folder``: a regular file's bytes, else its kind."""
    seen: dict[str, bytes | str] = {}
    for path in sorted(folder.rglob("*")):
        mode = os.lstat(path).st_mode
        seen[str(path)] = path.read_bytes() if stat.S_ISREG(mode) else stat.filemode(mode)[0]
    return seen


def invoke(argv: list[str], capfd) -> tuple[int, list[str]]:
    capfd.readouterr()
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code
    return code, capfd.readouterr().err.strip().splitlines()


def bad_targets(flag: str, command: Command, rec: Path, tmp: Path) -> dict[str, tuple[Path, list[str]]]:
    """Name -> (the flag's target, other arguments): each must be refused."""
    kind = OUTPUT_FLAGS[flag]
    others = [f for f in flags_of(command) if f != flag]
    cases: dict[str, tuple[Path, list[str]]] = {}
    if command.reads:
        cases["the input"] = (rec, [])
    if others:
        other = tmp / OTHER_NAMES.get(others[0], "other-folder")
        cases["another output"] = (other, [others[0], str(other)])
        link = tmp / "link-to-other"
        link.symlink_to(other)
        cases["a symlink to another output"] = (link, [others[0], str(other)])
    wrong = tmp / "wrong-kind"
    if kind == FOLDER:
        wrong.write_bytes(b"old file")
    else:
        wrong.mkdir()
    cases["a file" if kind == FOLDER else "a folder"] = (wrong, [])
    with_device = tmp / "device"
    try:
        os.mknod(with_device, stat.S_IFCHR | 0o600, os.makedev(1, 3))
        cases["a device node"] = (with_device, [])
    except PermissionError:
        pass
    os.mkfifo(tmp / "fifo")
    cases["a FIFO"] = (tmp / "fifo", [])
    (tmp / "linked").write_bytes(b"old linked")
    os.link(tmp / "linked", tmp / "hard-link")
    cases["a hard link"] = (tmp / "hard-link", [])
    cases["a missing parent"] = (tmp / "missing" / "out", [])
    cases["a name too long"] = (tmp / ("n" * 300), [])
    return cases


def _params() -> list:
    return [
        pytest.param(command, flag, id=f"{command.name}-{flag.removeprefix('--')}")
        for command in COMMANDS
        for flag in flags_of(command)
    ]


def test_the_table_names_every_output_flag_of_every_command() -> None:
    from app.cli.parser import build_parser

    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    for name, sub in commands.items():
        if name == "study":
            continue  # the study's folder is the study's own (app.study)
        flags = {option for action in sub._actions for option in action.option_strings}
        given = {flag for flag in OUTPUT_FLAGS if flag in flags and not (name == "report" and flag == "--metrics")}
        assert given == set(COMMAND_OUTPUTS.get(name, ())), name


@pytest.mark.parametrize(("command", "flag"), _params())
def test_finding_1_2_7_11_every_output_flag_refuses_every_bad_target(command, flag, tmp_path, capfd) -> None:
    for case, (target, extra) in bad_targets(flag, command, recording(tmp_path), tmp_path).items():
        before = snapshot(tmp_path)
        code, err = invoke([*command.argv(tmp_path / "rec.npz"), flag, str(target), *extra], capfd)
        assert code == 2, (case, err)
        assert len(err) == 1 and (flag in err[0] or (extra and extra[0] in err[0])), (case, err)
        assert snapshot(tmp_path) == before, case


def test_finding_2_summary_and_metrics_on_one_path_are_refused(tmp_path, capfd) -> None:
    rec, table = recording(tmp_path), tmp_path / "x.csv"
    table.write_text("old\n")
    code, err = invoke(
        ["replay", str(rec), "--epochs", "2", "--headless", "--summary", str(table), "--metrics", str(table)], capfd
    )
    assert code == 2 and len(err) == 1 and "also the" in err[0], err
    assert table.read_text() == "old\n"


@pytest.fixture
def full_disk(monkeypatch):
    """Every commit of an output fails as a full disk's write does."""

    def no_space(fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", no_space)


def _full_disk_params() -> list:
    return [p for p in _params() if not p.id.startswith("live")]  # live's session needs a rig (app.live's tests)


@pytest.mark.parametrize(("command", "flag"), _full_disk_params())
def test_finding_6_18_a_full_disk_under_every_output_flag_is_exit_1_one_line(
    command, flag, tmp_path, capfd, full_disk
) -> None:
    rec = recording(tmp_path)
    target = tmp_path / ("out" if OUTPUT_FLAGS[flag] == FOLDER else "old-output")
    if OUTPUT_FLAGS[flag] == FOLDER:
        target.mkdir()
        (target / "old.txt").write_bytes(b"old")
    else:
        target.write_bytes(b"old")
    before = snapshot(tmp_path)
    code, err = invoke([*command.argv(rec), flag, str(target)], capfd)
    assert code == 1 and len(err) == 1 and "No space left on device" in err[0], err
    assert snapshot(tmp_path) == before


# ------------------------------------------------------------------ the other findings of these flags
def test_finding_22_epochs_metrics_and_summary_write_a_symlinks_target(tmp_path, capfd) -> None:
    rec = recording(tmp_path)
    links = {}
    for flag, name in (("--metrics", "m.csv"), ("--summary", "s.csv"), ("--save", "r.rrd")):
        (tmp_path / name).write_bytes(b"old")
        links[flag] = tmp_path / f"link-{name}"
        links[flag].symlink_to(tmp_path / name)
    argv = ["replay", str(rec), "--epochs", "2", "--headless", *GRID]
    code, err = invoke([*argv, *(part for flag, link in links.items() for part in (flag, str(link)))], capfd)
    assert code == 0, err
    for flag, link in links.items():
        assert link.is_symlink() and link.resolve().read_bytes() != b"old", flag
    assert (tmp_path / "s.csv").read_text().startswith("run,epoch,split,success,n")
    assert not list(tmp_path.glob(".*.partial"))


def test_finding_18_compare_and_report_out_at_a_read_only_folder_are_refused_before_the_run(
    tmp_path, capfd, monkeypatch
) -> None:
    import tempfile

    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    if os.geteuid() == 0:  # root writes anywhere: the folder refuses as a read-only file system would

        def refused(*args, **kwargs):
            raise PermissionError(errno.EROFS, os.strerror(errno.EROFS))

        monkeypatch.setattr(tempfile, "TemporaryFile", refused)
    rec = recording(tmp_path)
    for argv in (COMMANDS[3].argv(rec), COMMANDS[5].argv(rec)):
        code, err = invoke([*argv, "--out", str(folder)], capfd)
        assert code == 2 and len(err) == 1 and "--out" in err[0] and "not writable" in err[0], err
    assert list(folder.iterdir()) == []


def test_finding_25_epochs_times_runs_is_capped_like_trials_before_any_work(tmp_path, capfd) -> None:
    rec = recording(tmp_path)
    argv = ["replay", str(rec), "--epochs", "100000", "--runs", "100", "--headless", "--metrics", str(tmp_path / "m")]
    code, err = invoke(argv, capfd)
    assert code == 2 and len(err) == 1 and "80,000,000 trials" in err[0] and "10,000,000" in err[0], err
    assert not (tmp_path / "m").exists()


def test_finding_23_a_stopped_epochs_run_says_where_its_decoder_stopped(tmp_path, capfd, monkeypatch) -> None:
    import signal

    from app.runs import epochs

    class StopAtOnce:  # as if Ctrl-C came during the first trial
        signum = signal.SIGINT

        def __enter__(self):
            return self

        def __exit__(self, *exc) -> bool:
            return False

    rec = recording(tmp_path)
    argv = ["replay", str(rec), "--epochs", "3", "--runs", "2", "--headless", *GRID]
    capfd.readouterr()
    assert main(argv) == 0
    assert "; last decoder 24 centres" in capfd.readouterr().out  # 3 epochs of 8 trials, every one a centre
    monkeypatch.setattr(epochs, "StopOnSignal", StopAtOnce)
    assert main(argv) == 128 + signal.SIGINT
    out = capfd.readouterr().out
    assert "1 trials learned; stopped in run 1 of 2, its decoder at 1 centres" in out and "last decoder" not in out


def test_finding_23_a_truncated_v5_mat_is_called_truncated(tmp_path, capfd) -> None:
    import scipy.io

    whole = tmp_path / "whole.mat"
    scipy.io.savemat(whole, {"states": np.ones((24, 12)), "targets": np.arange(24.0)[:, None] % 2 + 1})
    for cut in (200, 2000, len(whole.read_bytes()) - 50):
        cut_file = tmp_path / f"cut{cut}.mat"
        cut_file.write_bytes(whole.read_bytes()[:cut])
        code, err = invoke(["replay", str(cut_file), "--headless"], capfd)
        assert code == 2 and len(err) == 1, err
        assert "truncated or damaged" in err[0] or "cannot be read as a MAT file" in err[0], err
        assert "no target variable" not in err[0], err


@pytest.mark.parametrize("window", ["٠:٣٠٠", "0:３００", "0:30O", "+0:300", "0:3_00"])
def test_finding_23_window_ms_takes_ascii_digits_only(window, tmp_path, capfd) -> None:
    code, err = invoke(["replay", str(tmp_path / "x.mat"), "--headless", "--window-ms", window], capfd)
    assert code == 2 and len(err) == 1 and "--window-ms" in err[0] and "digits 0-9" in err[0], err


@pytest.mark.parametrize(
    ("flags", "file"),
    [
        (["--window-ms", "0:300"], "rec.npz"),
        (["--states-variable", "rates"], "rec.npz"),
        (["--go-cue-column", "cue"], "rec.npz"),
        (["--window-secs", "0.5"], "rec.npz"),
        (["--target-column", "side"], "rec.npz"),
        (["--window-ms", "0:300"], "rec.csv"),
        (["--go-cue-column", "cue"], "rec.mat"),
    ],
)
def test_finding_23_a_format_flag_that_does_not_apply_is_refused(flags, file, tmp_path, capfd) -> None:
    recording(tmp_path)
    (tmp_path / "rec.csv").write_text("target,u0\nA,1\nB,2\n")
    (tmp_path / "rec.mat").write_bytes(b"not read")
    for argv in (
        ["replay", str(tmp_path / file), "--headless"],
        ["compare", "--decoders", "qktd", "--recording", str(tmp_path / file), "--headless"],
        ["report", "--replay", str(tmp_path / file)],
        ["stream", "--recording", str(tmp_path / file)],
    ):
        code, err = invoke([*argv, *flags], capfd)
        assert code == 2 and len(err) == 1 and flags[0] in err[0] and "applies to" in err[0], (argv, err)
    code, err = invoke(["report", "--scenario", "paper-exp1", *flags], capfd)
    assert code == 2 and len(err) == 1 and flags[0] in err[0] and "none is given" in err[0], err


# ------------------------------------------------------------------ finding 27: progress where it goes
class _Terminal:
    def __init__(self, tty: bool) -> None:
        self.tty, self.text = tty, []

    def isatty(self) -> bool:
        return self.tty

    def write(self, text: str) -> int:
        self.text.append(text)
        return len(text)

    def flush(self) -> None:
        pass


@pytest.mark.parametrize("tty", [False, True])
def test_finding_27_progress_is_a_bar_on_a_terminal_and_ten_lines_elsewhere(tty, monkeypatch) -> None:
    from app.runs import observers

    clock = iter(range(0, 10**6, 10))  # ten seconds a call: every line is due
    monkeypatch.setattr(observers.time, "monotonic", lambda: next(clock))
    stream = _Terminal(tty)
    progress = observers.ProgressObserver(1000, enabled=True, stream=stream)
    for _ in range(1000):
        progress.observe()
    shown = not progress.bar.disable
    progress.close()
    written = "".join(stream.text)
    if tty:
        assert shown and not progress.lines
    else:
        assert "\r" not in written and progress.bar.disable
        lines = written.splitlines()
        assert len(lines) == 10 and lines[0].startswith("progress: 100 of 1000 trials (10%") and "(100%" in lines[-1]
    quiet = observers.ProgressObserver(1000, enabled=False, stream=_Terminal(tty))
    for _ in range(1000):
        quiet.observe()
    quiet.close()
    assert quiet.stream.text == []


def test_finding_27_a_short_run_writes_no_progress_lines_and_quiet_none(tmp_path, capfd) -> None:
    rec = recording(tmp_path)
    for argv in (["run", "--scenario", "paper-exp1", "--trials", "4"], ["replay", str(rec), "--epochs", "2"]):
        for quiet in ([], ["--quiet"]):
            code, err = invoke([*argv, "--headless", *GRID, *quiet], capfd)
            assert code == 0 and err == [], err


def test_finding_2_summary_on_the_default_recording_path_is_refused(tmp_path, capfd, monkeypatch) -> None:
    for name in ("RERUN", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.chdir(tmp_path)
    rec = recording(tmp_path)
    summary = tmp_path / "recordings" / "replay-rec-seed0.rrd"  # where the recording goes without a viewer
    summary.parent.mkdir()
    code, err = invoke(["replay", str(rec), "--epochs", "2", *GRID, "--summary", str(summary)], capfd)
    assert code == 2 and len(err) == 1 and "also the" in err[0], err
    assert not summary.exists() and not list((tmp_path / "recordings").iterdir())


def test_finding_7_an_nwb_through_a_symlink_writes_its_target_and_a_254_byte_name_is_written(tmp_path) -> None:
    from app.recordings import load_recording
    from app.recordings.examples import write_example_nwb  # through write_nwb, as the live session's NWB

    target, link = tmp_path / "real.nwb", tmp_path / "link.nwb"
    target.write_bytes(b"old")
    link.symlink_to(target)
    write_example_nwb(link, n_trials=4)
    assert link.is_symlink() and load_recording(target).n_trials == 4
    long_name = tmp_path / ("s" * 250 + ".nwb")
    write_example_nwb(long_name, n_trials=4)
    assert load_recording(long_name).n_trials == 4 and not list(tmp_path.glob(".*.partial*"))


@pytest.mark.slow
def test_finding_6_a_killed_epochs_replay_keeps_the_old_table_and_leaves_no_temporary_file(tmp_path) -> None:
    """SIGKILL of ``replay --epochs`` while its table streams: the old table and recording stay, and no temporary
    file is left (the rows go to an unnamed file until the table is committed)."""
    import signal
    import subprocess
    import sys
    import time

    rng = np.random.default_rng(1)
    data = tmp_path / "big.npz"
    np.savez(data, states=rng.poisson(10.0, (200, 14)).astype(np.float64), targets=np.array(["A", "B"] * 100))
    table, rrd = tmp_path / "m.csv", tmp_path / "r.rrd"
    table.write_text("old table\n")
    rrd.write_bytes(b"old recording")
    argv = ["-m", "app", "replay", str(data), "--epochs", "1000", "--metrics", str(table), "--save", str(rrd)]
    child = subprocess.Popen([sys.executable, *argv, "--headless", *GRID], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and child.poll() is None:  # until its rows are streaming
        if any(name.startswith(".r.rrd.") for name in os.listdir(tmp_path)):
            time.sleep(2.0)
            break
        time.sleep(0.1)
    assert child.poll() is None, child.stderr.read()
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=30)
    child.stderr.close()
    time.sleep(1.0)  # the recorder's own exit removes its unfinished file
    assert table.read_text() == "old table\n" and rrd.read_bytes() == b"old recording"
    assert sorted(os.listdir(tmp_path)) == ["big.npz", "m.csv", "r.rrd"]  # no temporary file of either
