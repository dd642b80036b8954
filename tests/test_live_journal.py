"""A live session is irreplaceable data (issue 24, finding 3): its journal keeps every whole trial whatever kills
the process, ``rlbmi recover`` turns it into the NWB that ``rlbmi replay`` decides on exactly as the live run did;
and a session that never finds its streams, or cannot write its NWB, loses nothing (findings 5 and 18)."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from live_rig import Rig  # first: it names LSLAPICFG before pylsl loads

from app.experiment.replay import replay_session
from app.experiment.scenarios import get_scenario
from app.live.journal import journal_path, read_journal
from app.live.stream import ScenarioSubject, StreamConfig, run_stream
from app.recordings import RecordingError, load_recording

ROOT = Path(__file__).resolve().parent.parent

# Forks one `rlbmi live` per request line after the heavy imports (a fresh interpreter per kill would take ~10 s
# on a loaded machine); each child is its own process group, its output in its own log.
ZYGOTE = """
import json, os, sys
import app.experiment.loop, app.live.session  # before any fork; no LSL object made here
from app.cli.main import main
previous = None
for line in sys.stdin:
    if previous is not None:
        os.waitpid(previous, 0)
    request = json.loads(line)
    pid = os.fork()
    if pid == 0:
        os.setsid()
        fd = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os._exit(main(request["argv"]))
    previous = pid
    print(pid, flush=True)
"""


def _names(tag: str) -> StreamConfig:
    return StreamConfig(
        neural=f"neural-{tag}",
        markers=f"markers-{tag}",
        actions=f"actions-{tag}",
        speed=100.0,
        hold_secs=0.1,
        iti_secs=0.1,
        action_timeout_secs=1.0,
        wait_secs=60,
    )


def _live_argv(stream: StreamConfig, nwb: Path) -> list[str]:
    names = ["--neural", stream.neural, "--markers", stream.markers, "--actions-out", stream.actions]
    return ["live", *names, "--headless", "--nwb", str(nwb)]


def _kill_once(zygote: subprocess.Popen, folder: Path, k: int, delay: float) -> tuple[int, int]:
    """One live session killed ``delay`` s after its rig starts streaming (negative: that long after it starts,
    whether or not its streams were found yet); (trials recovered, trials decided: actions the rig heard)."""
    from app.cli.main import main

    stream, nwb = _names(uuid.uuid4().hex[:8]), folder / f"s{k}.nwb"
    assert zygote.stdin is not None and zygote.stdout is not None
    zygote.stdin.write(json.dumps({"argv": _live_argv(stream, nwb), "log": str(folder / f"s{k}.log")}) + "\n")
    zygote.stdin.flush()
    pid = int(zygote.stdout.readline())
    lines: list[str] = []
    published = {}
    stop = threading.Event()
    scenario = get_scenario("paper-exp2").with_overrides(n_trials=80)

    def rig() -> None:
        published["result"] = run_stream(ScenarioSubject(scenario, k), stream, stop=stop, log=lines.append)

    thread = threading.Thread(target=rig, daemon=True)
    thread.start()
    if delay < 0:
        time.sleep(-delay)
    else:
        # From the session's first decided trial on (its journal says so), however long a loaded machine took to
        # find the streams: the kill lands while trials are being decided.
        deadline, journal = time.monotonic() + 60, journal_path(nwb)
        while time.monotonic() < deadline and not (journal.exists() and '"decided"' in journal.read_text()):
            time.sleep(0.01)
        assert any(line.startswith("streaming") for line in lines), (folder / f"s{k}.log").read_text()
        time.sleep(delay)
    (os.killpg if k % 2 else os.kill)(pid, signal.SIGKILL)  # the process, or its whole group (a power cut)
    stop.set()
    thread.join(30)
    heard = []
    for action in published.get("result").actions if "result" in published else []:
        if action is None:
            break
        heard.append(action)
    journal = journal_path(nwb)
    if not journal.exists():  # killed before its streams were found: nothing was decided
        assert heard == []
        return 0, 0
    with pytest.raises(RecordingError, match=f"rlbmi recover {journal}"):
        load_recording(nwb)  # the replay's error names the way back
    session = read_journal(journal)
    assert main(["recover", str(journal)]) == 0
    assert nwb.exists() and not journal.exists()
    n = len(session.trials)
    assert len(heard) <= n <= len(heard) + 1  # a decision is journaled just before its action is pushed
    assert [t.action for t in session.trials[: len(heard)]] == heard
    if len({t.target for t in session.trials}) >= 2:  # a replay needs two targets (the recording reader's rule)
        replayed = replay_session(load_recording(nwb)).trials
        assert [t.action for t in replayed] == [t.action for t in session.trials]
        assert [t.action for t in replayed[: len(heard)]] == heard  # as the live run decided
        assert [t.recorded_success for t in replayed] == [t.success for t in session.trials]
    return n, len(heard)


@pytest.mark.slow
def test_finding_3_a_live_session_killed_at_20_random_moments_keeps_every_whole_trial(tmp_path, capsys) -> None:
    rng = np.random.default_rng(24)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    zygote = subprocess.Popen(
        [sys.executable, "-c", ZYGOTE], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )
    counts = []
    try:
        for k in range(20):
            # Mostly while trials are decided; a few before the streams may even be found.
            delay = float(rng.uniform(0.0, 1.0) if rng.random() > 0.15 else -rng.uniform(0.2, 1.5))
            counts.append(_kill_once(zygote, tmp_path, k, delay))
    finally:
        assert zygote.stdin is not None and zygote.stdout is not None
        zygote.stdin.close()
        zygote.wait(30)
        zygote.stdout.close()
    recovered, decided = sum(n for n, _ in counts), sum(d for _, d in counts)
    with capsys.disabled():
        print(f"\nkilled 20 times: {recovered} trials recovered of {decided} decided (per kill: {counts})")
    assert decided > 0 and sum(1 for _, d in counts if d > 0) >= 10


def test_finding_5_a_live_run_that_never_finds_its_streams_leaves_old_outputs_untouched(tmp_path, capsys) -> None:
    from app.cli.main import main

    rrd, metrics, nwb = tmp_path / "old.rrd", tmp_path / "old.csv", tmp_path / "old.nwb"
    for path in (rrd, metrics, nwb):
        path.write_bytes(b"the old session's " + path.suffix.encode())
    name = f"absent-{uuid.uuid4().hex[:8]}"
    names = ["--neural", name, "--markers", f"{name}-markers", "--connect-secs", "1"]
    outputs = ["--save", str(rrd), "--metrics", str(metrics), "--nwb", str(nwb)]
    assert main(["live", *names, "--headless", *outputs]) == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == "rlbmi live: error: no neural and no markers stream after 1 s", err
    for path in (rrd, metrics, nwb):
        assert path.read_bytes() == b"the old session's " + path.suffix.encode()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.csv", "old.nwb", "old.rrd"]


def test_finding_3_live_refuses_to_start_over_a_journal_not_recovered(tmp_path, capsys) -> None:
    from app.cli.main import main

    nwb = tmp_path / "s.nwb"
    journal_path(nwb).write_text("a killed session\n")
    assert main(["live", "--neural", "x", "--markers", "y", "--headless", "--nwb", str(nwb)]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"rlbmi recover {journal_path(nwb)}" in line
    assert journal_path(nwb).read_text() == "a killed session\n"


@pytest.mark.slow
def test_finding_18_live_nwb_on_a_full_disk_is_one_line_exit_1_and_keeps_the_journal(
    tmp_path, capsys, monkeypatch
) -> None:
    import app.live.session
    from app.cli.main import main

    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(app.live.session, "write_live_nwb", full)
    rig = Rig(uuid.uuid4().hex[:8], n_units=2, bin_secs=0.05)
    nwb = tmp_path / "s.nwb"
    heard = []

    def task() -> None:
        rig.connect()
        for label in "ABAB":
            heard.append(rig.trial(label, np.ones((10, 2))))
        rig.marker("end")

    thread = threading.Thread(target=task, daemon=True)
    thread.start()
    names = ["--neural", rig.neural_name, "--markers", rig.markers_name, "--actions-out", rig.actions_name]
    code = main(["live", *names, "--headless", "--window-secs", "0.5", "--nwb", str(nwb)])
    thread.join(30)
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err, err
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and errors[0] == err.strip().splitlines()[-1], err
    journal = journal_path(nwb)
    assert "No space left on device" in errors[0] and f"rlbmi recover {journal}" in errors[0]
    assert not nwb.exists() and journal.exists()
    monkeypatch.undo()
    assert main(["recover", str(nwb)]) == 0
    replayed = replay_session(load_recording(nwb)).trials
    assert [f"action {'AB'[t.action]}" for t in replayed] == heard
