"""Every command x every registered decoder x every source format x every output flag (issue 21).

A combination either exits 0 with no traceback and writes every output it promises, and nothing else, or, for an
output flag the command does not take, is refused before any work: exit 2, one line on stderr naming the flag,
nothing written. Each invocation runs in its own folder (the working directory too), so a stray file is seen.

The decoders are read from the registry (``decoder.names.decoder_names()``): a new decoder joins the matrix.
The recordings (NWB, NPZ, CSV, MAT; 24 trials, 2 targets, the same content) are written once per module. Test ids
read ``COMMAND-SOURCE-DECODER-FLAG``, so ``pytest -k "replay and mat and linear"`` picks a row of the matrix.
``rlbmi live`` (against ``rlbmi stream`` over LSL on loopback) and ``rlbmi study run`` (on a local Ray) are slow:
a live pair runs once per source x decoder with its three outputs together, a study once for all decoders.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import uuid
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from conftest import read_table, rrd_verify

from app.cli.main import main
from app.recordings import load_recording
from app.recordings.examples import write_example_nwb
from decoder.names import DEFAULT_DECODER, decoder_names

ROOT = Path(__file__).resolve().parents[1]
DECODERS = decoder_names()
"""Every registered decoder, as the registry lists it when the tests are collected."""
SCENARIO = "paper-exp1"  # 20 trials, 2 targets
SCENARIO_TRIALS = 20
RECORDING_TRIALS = 24
TEST_FRACTION = 0.25  # of 24 trials: 6 held out (stratified), 18 learned from
FORMATS = ("npz", "nwb", "csv", "mat")
OUTPUT_FLAGS = ("--save", "--metrics", "--summary", "--out", "--nwb")
OUTPUT_NAMES = {
    "--save": "session.rrd",
    "--metrics": "metrics.csv",
    "--summary": "summary.csv",
    "--out": "figures",
    "--nwb": "session.nwb",
}
GRID = ["--grid-size", "16"]  # small Q images: the outputs are checked, not the pictures
METRICS_COLUMNS = ["trial", "target", "action", "reward", "success", "td_error"]  # then q_<action>...
METRICS_TAIL = [
    *("kernel_size", "n_centers", "lapse", "lapse_kind", "steps"),
    *("attribution", "attribution_causal", "p_user", "p_user_causal"),
]
ATTRIBUTION_CELLS = ("attribution", "attribution_causal", "p_user", "p_user_causal")
VERDICTS = ("user", "decoder", "undetermined")
EPOCH_COLUMNS = ["run", "epoch", "split", "file_trial"]
SUMMARY_COLUMNS = ["run", "epoch", "split", "success", "n"]


# ------------------------------------------------------------------ the sources
@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One session in the four formats: NWB (spike times), and its firing rates as NPZ, CSV and MAT (v5)."""
    folder = tmp_path_factory.mktemp("recordings")
    nwb = write_example_nwb(folder / "session.nwb", n_trials=RECORDING_TRIALS, seed=4)
    rec = load_recording(nwb)
    labels = np.array([rec.target_labels[k] for k in rec.targets])
    np.savez(folder / "session.npz", states=rec.states, targets=labels, outcomes=rec.outcomes)
    with open(folder / "session.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(["trial", "target", "success", *rec.unit_names])
        for k in range(rec.n_trials):
            writer.writerow([k + 1, labels[k], int(rec.outcomes[k]), *(repr(float(v)) for v in rec.states[k])])
    scipy.io.savemat(  # MATLAB's n x 1 vectors, targets coded 1 and 2
        folder / "session.mat",
        {"states": rec.states, "targets": rec.targets[:, None] + 1.0, "outcomes": rec.outcomes[:, None] * 1.0},
    )
    return {"nwb": nwb, **{name: folder / f"session.{name}" for name in ("npz", "csv", "mat")}}


def target_labels(source: str) -> str:
    """The labels of a source's targets, as ``rlbmi live --targets`` takes them."""
    return "1,2" if source == "mat" else "A,B"


def expected_trials(source: str) -> int:
    return SCENARIO_TRIALS if source == "scenario" else RECORDING_TRIALS


def compared(decoder: str) -> str:
    """``--decoders`` of a comparison: the decoder and the paper's Q-KTD (once when it is Q-KTD)."""
    return DEFAULT_DECODER if decoder == DEFAULT_DECODER else f"{decoder},{DEFAULT_DECODER}"


# ------------------------------------------------------------------ the commands
@dataclass(frozen=True)
class Command:
    """One command line of the matrix: its sources, the output flags it takes, its arguments."""

    name: str
    sources: tuple[str, ...]
    takes: frozenset[str]
    argv: Callable[[str, Path | None, str], list[str]]
    """(source, the recording's path or None for the scenario, decoder) -> the arguments (no output flag)."""
    attribution: str = "every-trial"
    """Which rows of its table are attributed: "every-trial" (every failure), or a replay over epochs'
    ``--attribution``: "last-epoch" (the default), "every-epoch" or "none"."""


def _replay(source: str, path: Path | None, decoder: str) -> list[str]:
    return ["replay", str(path), "--decoder", decoder, "--headless", *GRID]


def _epochs(source: str, path: Path | None, decoder: str) -> list[str]:
    return [*_replay(source, path, decoder), "--epochs", "2", "--test-fraction", str(TEST_FRACTION)]


def _compare(source: str, path: Path | None, decoder: str) -> list[str]:
    given = ["--scenario", SCENARIO] if path is None else ["--recording", str(path)]
    return ["compare", "--decoders", compared(decoder), *given, "--headless", *GRID]


def _report(source: str, path: Path | None, decoder: str) -> list[str]:
    given = ["--scenario", SCENARIO] if path is None else ["--replay", str(path)]
    return ["report", *given, "--decoder", decoder, *GRID]


COMMANDS = (
    Command(
        "run",
        ("scenario",),
        frozenset({"--save", "--metrics"}),
        lambda s, p, d: ["run", "--scenario", SCENARIO, "--decoder", d, "--headless", *GRID],
    ),
    Command("replay", FORMATS, frozenset({"--save", "--metrics", "--summary"}), _replay),
    Command(
        "replay-epochs",
        FORMATS,
        frozenset({"--save", "--metrics", "--summary"}),
        _epochs,
        attribution="last-epoch",
    ),
    # --attribution's other choices: one source is enough (the formats are the row above's)
    *(
        Command(
            f"replay-epochs-{choice}",
            ("npz",),
            frozenset({"--save", "--metrics", "--summary"}),
            lambda s, p, d, choice=choice: [*_epochs(s, p, d), "--attribution", choice],
            attribution=choice,
        )
        for choice in ("every-epoch", "none")
    ),
    Command("compare", ("scenario", *FORMATS), frozenset({"--save", "--out"}), _compare),
    Command("report", ("scenario", *FORMATS), frozenset({"--out"}), _report),
    Command(
        "report-decoders",
        ("scenario",),
        frozenset({"--out"}),
        lambda s, p, d: ["report", "--scenario", SCENARIO, "--decoders", compared(d), *GRID],
    ),
)
LIVE_TAKES = frozenset({"--save", "--metrics", "--nwb"})
STUDY_TAKES = frozenset({"--out"})


def _cases(accepted: bool) -> list:
    cases = []
    for command in COMMANDS:
        for source in command.sources:
            for decoder in DECODERS:
                for flag in OUTPUT_FLAGS:
                    if (flag in command.takes) != accepted:
                        continue
                    case_id = f"{command.name}-{source}-{decoder}-{flag.removeprefix('--')}"
                    cases.append(pytest.param(command, source, decoder, flag, id=case_id))
    return cases


# ------------------------------------------------------------------ running and checking
def invoke(argv: list[str], capfd: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``rlbmi ARGV`` in this process: the exit code (argparse's too), stdout and stderr (child processes' too)."""
    capfd.readouterr()
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code
    out, err = capfd.readouterr()
    return code, out, err


def assert_refused(code: int, err: str, flag: str, folder: Path) -> None:
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and flag in lines[0], err
    assert sorted(folder.iterdir()) == [], "a refused command wrote something"


def assert_only(folder: Path, *names: str) -> None:
    """The folder holds the promised outputs and nothing else (no stray recording, figure or partial file)."""
    assert sorted(p.name for p in folder.iterdir()) == sorted(names)


def assert_rrd(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 0
    verified = rrd_verify(path)
    assert verified.returncode == 0, verified.stderr


def action_names(header: list[str]) -> list[str]:
    return [name.removeprefix("q_") for name in header if name.startswith("q_")]


def assert_metrics(
    path: Path,
    *,
    n_trials: int,
    epochs: int | None = None,
    recorded: bool = False,
    attribution: str = "every-trial",
) -> None:
    """The documented per-trial table: its columns, one row per trial (per epoch over epochs), and values in range.

    ``epochs``: a replay over epochs with a held-out test set (each epoch holds every file trial once).
    ``attribution``: which rows are attributed (``Command.attribution``)."""
    assert path.is_file() and path.stat().st_size > 0
    with open(path, newline="", encoding="utf-8") as handle:
        header = next(csv.reader(handle))
    actions = action_names(header)
    assert len(actions) == 2, header  # two targets, one q_<action> each
    expected = [*METRICS_COLUMNS, *(f"q_{a}" for a in actions), *METRICS_TAIL, *(["recorded_success"] * recorded)]
    rows = read_table(path)
    if epochs is None:
        assert header == expected
        assert [int(r["trial"]) for r in rows] == list(range(1, n_trials + 1))
    else:
        assert header == [*EPOCH_COLUMNS, *expected]
        assert len(rows) == epochs * n_trials
        n_test = round(n_trials * TEST_FRACTION)
        for epoch in range(1, epochs + 1):
            mine = [r for r in rows if int(r["epoch"]) == epoch]
            assert sorted(int(r["file_trial"]) for r in mine) == list(range(1, n_trials + 1))
            assert sum(r["split"] == "test" for r in mine) == n_test
            assert {r["split"] for r in mine} == {"train", "test"}
    assert all(r["target"] in actions and r["action"] in actions for r in rows)
    assert {r["success"] for r in rows} <= {"0", "1"}
    assert all(r["success"] == str(int(r["action"] == r["target"])) for r in rows)
    assert_attribution(rows, attribution=attribution, epochs=epochs)


def assert_attribution(rows: list[dict[str, str]], *, attribution: str, epochs: int | None) -> None:
    """The attributed rows (failed ones of the epochs ``attribution`` names, their training trials) hold a verdict
    and a posterior in [0, 1] in both forms; every other row's four cells are empty."""
    for row in rows:
        failed = row["success"] == "0"
        if attribution == "every-trial":
            judged = failed
        else:
            chosen = {"none": False, "every-epoch": True, "last-epoch": row["epoch"] == str(epochs)}[attribution]
            judged = failed and row["split"] == "train" and chosen
        cells = [row[c] for c in ATTRIBUTION_CELLS]
        if judged:
            assert cells[0] in VERDICTS and cells[1] in VERDICTS, row
            assert all(0.0 <= float(p) <= 1.0 for p in cells[2:]), row
        else:
            assert cells == ["", "", "", ""], row


def assert_summary(path: Path, *, n_trials: int, epochs: int | None) -> None:
    """``--summary``: ``run, epoch, split, success, n``; one row per epoch and split, n the split's trials."""
    assert path.is_file() and path.stat().st_size > 0
    with open(path, newline="", encoding="utf-8") as handle:
        assert next(csv.reader(handle)) == SUMMARY_COLUMNS
    rows = read_table(path)
    if epochs is None:
        assert [(r["run"], r["epoch"], r["split"], r["n"]) for r in rows] == [("1", "1", "train", str(n_trials))]
    else:
        n_test = round(n_trials * TEST_FRACTION)
        expected = {(str(e), split, str(n)) for e in range(1, epochs + 1) for split, n in
                    (("train", n_trials - n_test), ("test", n_test))}  # fmt: skip
        assert {(r["epoch"], r["split"], r["n"]) for r in rows} == expected and len(rows) == len(expected)
    assert all(0.0 <= float(r["success"]) <= 1.0 for r in rows)


def assert_figures(folder: Path, *, decoders: list[str] | None) -> None:
    """``--out``: Fig. 2 and Fig. 3 as PNG (a comparison: Fig. 3 per decoder and its summary table)."""
    pngs = sorted(folder.glob("*.png"))
    assert pngs and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 1000 for p in pngs)
    assert sum("fig2" in p.name for p in pngs) == 1
    if decoders is None:
        assert sum("fig3" in p.name for p in pngs) == 1
        return
    assert sorted(p.stem.rsplit("-", 1)[-1] for p in pngs if "fig3" in p.name) == sorted(decoders)
    (table,) = folder.glob("*summary.csv")
    assert sorted(r["decoder"] for r in read_table(table)) == sorted(decoders)


# ------------------------------------------------------------------ the matrix, in process
@pytest.mark.parametrize(("command", "source", "decoder", "flag"), _cases(accepted=True))
def test_an_output_flag_the_command_takes_is_written(
    command: Command,
    source: str,
    decoder: str,
    flag: str,
    recordings: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    output = tmp_path / OUTPUT_NAMES[flag]
    path = None if source == "scenario" else recordings[source]
    code, _, err = invoke([*command.argv(source, path, decoder), flag, str(output)], capfd)
    assert code == 0, err
    assert "Traceback" not in err, err
    assert_only(tmp_path, output.name)
    n_trials = expected_trials(source)
    epochs = 2 if command.name.startswith("replay-epochs") else None
    if flag == "--save":
        assert_rrd(output)
    elif flag == "--metrics":
        recorded = source != "scenario"
        assert_metrics(output, n_trials=n_trials, epochs=epochs, recorded=recorded, attribution=command.attribution)
    elif flag == "--summary":
        assert_summary(output, n_trials=n_trials, epochs=epochs)
    else:
        assert flag == "--out"
        comparison = command.name in ("compare", "report-decoders")
        assert_figures(output, decoders=compared(decoder).split(",") if comparison else None)


@pytest.mark.parametrize(("command", "source", "decoder", "flag"), _cases(accepted=False))
def test_an_output_flag_the_command_does_not_take_is_refused_in_one_line(
    command: Command,
    source: str,
    decoder: str,
    flag: str,
    recordings: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    path = None if source == "scenario" else recordings[source]
    code, _, err = invoke([*command.argv(source, path, decoder), flag, str(tmp_path / OUTPUT_NAMES[flag])], capfd)
    assert_refused(code, err, flag, tmp_path)


@pytest.mark.parametrize("flag", sorted(set(OUTPUT_FLAGS) - LIVE_TAKES))
@pytest.mark.parametrize("decoder", DECODERS)
def test_live_refuses_an_output_flag_it_does_not_take(
    decoder: str, flag: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    """Refused by the parser, before any stream is looked for (no LSL needed)."""
    monkeypatch.chdir(tmp_path)
    argv = ["live", "--neural", "n", "--markers", "m", "--decoder", decoder, "--headless", "--connect-secs", "1"]
    code, _, err = invoke([*argv, flag, str(tmp_path / OUTPUT_NAMES[flag])], capfd)
    assert_refused(code, err, flag, tmp_path)


@pytest.mark.parametrize("flag", sorted(set(OUTPUT_FLAGS) - STUDY_TAKES))
def test_study_refuses_an_output_flag_it_does_not_take(
    flag: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    grid = f"decoder={','.join(DECODERS)}"
    argv = ["study", "run", "--scenario", SCENARIO, "--grid", grid, "--out", str(tmp_path / "study"), "--quiet"]
    code, _, err = invoke([*argv, flag, str(tmp_path / OUTPUT_NAMES[flag])], capfd)
    assert_refused(code, err, flag, tmp_path)


# ------------------------------------------------------------------ the plane's settings
def test_the_preimage_choices_are_the_analysis_ones() -> None:
    from app.analysis.projection import PREIMAGES
    from app.cli.parser import PREIMAGE_CHOICES

    assert PREIMAGE_CHOICES == PREIMAGES


@pytest.mark.parametrize("command", COMMANDS, ids=[c.name for c in COMMANDS])
def test_every_command_that_draws_the_plane_takes_the_plain_preimage(
    command: Command,
    recordings: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    """``--preimage plain`` (the paper's), with the output that draws Fig. 3: the recording or the figures."""
    monkeypatch.chdir(tmp_path)
    source = command.sources[0]
    path = None if source == "scenario" else recordings[source]
    flag = "--save" if "--save" in command.takes else "--out"
    output = tmp_path / OUTPUT_NAMES[flag]
    argv = [*command.argv(source, path, DEFAULT_DECODER), "--preimage", "plain", flag, str(output)]
    code, _, err = invoke(argv, capfd)
    assert code == 0 and "Traceback" not in err, err
    assert_only(tmp_path, output.name)
    if flag == "--save":
        assert_rrd(output)
    else:
        comparison = command.name in ("compare", "report-decoders")
        assert_figures(output, decoders=compared(DEFAULT_DECODER).split(",") if comparison else None)


# ------------------------------------------------------------------ nonsense combinations
NONSENSE = {  # id: (the command line, what its one line must name); {npz} is a recording
    "compare-recording-trials": ("compare --decoders qktd --recording {npz} --trials 5", "--trials"),
    "compare-recording-scenario": (f"compare --decoders qktd --recording {{npz}} --scenario {SCENARIO}", "--scenario"),
    "compare-decoder-twice": (f"compare --decoders qktd,qktd --scenario {SCENARIO}", "qktd"),
    "report-metrics-decoders": ("report --metrics t.csv --decoders qktd,mlp", "--metrics"),
    "report-metrics-scenario": ("report --metrics t.csv --scenario lapses", "--metrics"),
    "report-replay-scenario": (f"report --replay {{npz}} --scenario {SCENARIO}", "--replay"),
    "report-replay-decoders": ("report --replay {npz} --decoders qktd,mlp", "--replay"),
    "report-decoders-step-size": ("report --decoders qktd,mlp --step-size 0.3", "--decoders"),
    "replay-protocol-mlp": ("replay {npz} --protocol lab2022 --decoder mlp", "--protocol"),
    "replay-linear-kernel-size": ("replay {npz} --decoder linear --kernel-size 5", "--kernel-size"),
    "replay-linear-minmax": ("replay {npz} --decoder linear --normalization minmax", "--normalization"),
    "run-mlp-shrinkage": ("run --decoder mlp --shrinkage 0.2 --headless", "--shrinkage"),
    "run-factor-without-lab-rule": ("run --kernel-size-factor 0.3 --headless", "--kernel-size-factor"),
    "run-decay-without-epsilon": ("run --epsilon-decay 0.9 --headless", "--epsilon-decay"),
    "run-preimage-unknown": ("run --preimage mean --headless", "--preimage"),
    "report-preimage-unknown": (f"report --scenario {SCENARIO} --preimage none", "--preimage"),
    "stream-scenario-recording": (f"stream --scenario {SCENARIO} --recording {{npz}}", "--recording"),
    "study-hidden-sizes-for-qktd": (
        f"study run --scenario {SCENARIO} --grid decoder=qktd,mlp --grid hidden_sizes=16 --out s",
        "hidden_sizes",
    ),
}


@pytest.mark.parametrize(("line", "named"), list(NONSENSE.values()), ids=list(NONSENSE))
def test_a_nonsense_combination_is_refused_in_one_line_naming_the_flag(
    line: str,
    named: str,
    recordings: dict[str, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, err = invoke([arg.format(npz=recordings["npz"]) for arg in line.split()], capfd)
    assert_refused(code, err, named, tmp_path)


# ------------------------------------------------------------------ live, over LSL on loopback
LIVE_SOURCES = ("scenario", *FORMATS)
LIVE_PAIRS_AT_ONCE = 2


@dataclass(frozen=True)
class LivePair:
    """``rlbmi stream`` and ``rlbmi live`` (all three outputs) run against each other; their exits and stderr."""

    folder: Path
    live_code: int
    live_out: str
    live_err: str
    stream_code: int
    stream_err: str


def _lsl_env(folder: Path) -> dict[str, str]:
    """LSL kept on this machine, with this module's own session id (its own streams' names besides)."""
    from app.live.config import write_machine_config

    config = write_machine_config(folder / "lsl_api.cfg", session_id=f"rlbmi-matrix-{uuid.uuid4().hex[:12]}")
    return {**os.environ, "PYTHONPATH": str(ROOT), "LSLAPICFG": str(config)}


def _live_pair(source: str, decoder: str, recordings: dict[str, Path], folder: Path, env: dict[str, str]) -> LivePair:
    tag = uuid.uuid4().hex[:8]
    names = ["--neural", f"neural-{tag}", "--markers", f"markers-{tag}"]
    outputs = [arg for flag in sorted(LIVE_TAKES) for arg in (flag, str(folder / OUTPUT_NAMES[flag]))]
    live_argv = ["live", *names, "--actions-out", f"actions-{tag}", "--decoder", decoder, "--targets",
                 target_labels(source), "--headless", *outputs, *GRID, "--connect-secs", "60"]  # fmt: skip
    given = ["--scenario", SCENARIO] if source == "scenario" else ["--recording", str(recordings[source])]
    stream_argv = ["stream", *given, *names, "--actions", f"actions-{tag}", "--speed", "200", "--wait-secs", "60"]
    live = subprocess.Popen(
        [sys.executable, "-m", "app", *live_argv],
        cwd=folder, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        stream = subprocess.run(
            [sys.executable, "-m", "app", *stream_argv],
            cwd=folder, env=env, capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        out, err = live.communicate(timeout=120)
    finally:
        if live.poll() is None:
            live.kill()
            live.communicate()
    return LivePair(folder, live.returncode, out, err, stream.returncode, stream.stderr)


@pytest.fixture(scope="module")
def live_pairs(
    request: pytest.FixtureRequest, recordings: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
) -> dict[tuple[str, str], Future[LivePair]]:
    """Every (source, decoder) pair the selected live tests need, started now, a few at a time, in the order the
    tests wait for them (so that each test waits for its own pair's run, not for the runs queued before it)."""
    needed = list(
        dict.fromkeys(
            (item.callspec.params["source"], item.callspec.params["decoder"])
            for item in request.session.items
            if getattr(item, "originalname", None) == "test_live_writes_every_output_it_promises"
        )
    )
    env = _lsl_env(tmp_path_factory.mktemp("lsl"))
    pool = ThreadPoolExecutor(max_workers=LIVE_PAIRS_AT_ONCE)
    request.addfinalizer(pool.shutdown)
    return {
        (source, decoder): pool.submit(
            _live_pair, source, decoder, recordings, tmp_path_factory.mktemp(f"live-{source}-{decoder}"), env
        )
        for source, decoder in needed
    }


def _live_cases() -> list:
    return [
        pytest.param(source, decoder, flag, id=f"live-{source}-{decoder}-{flag.removeprefix('--')}")
        for source in LIVE_SOURCES
        for decoder in DECODERS
        for flag in sorted(LIVE_TAKES)
    ]


@pytest.mark.slow
@pytest.mark.parametrize(("source", "decoder", "flag"), _live_cases())
def test_live_writes_every_output_it_promises(
    source: str,
    decoder: str,
    flag: str,
    live_pairs: dict[tuple[str, str], Future[LivePair]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    pair = live_pairs[source, decoder].result(timeout=300)
    n_trials = expected_trials(source)
    assert pair.stream_code == 0 and f"streamed {n_trials} trials" in pair.stream_err, pair.stream_err
    assert pair.live_code == 0, pair.live_err
    assert "Traceback" not in pair.live_err + pair.stream_err, pair.live_err + pair.stream_err
    assert f"{n_trials} trials decided, 0 skipped" in pair.live_out, pair.live_out + pair.live_err
    assert sorted(p.name for p in pair.folder.iterdir()) == sorted(OUTPUT_NAMES[f] for f in LIVE_TAKES)
    output = pair.folder / OUTPUT_NAMES[flag]
    if flag == "--save":
        assert_rrd(output)
    elif flag == "--metrics":
        assert_metrics(output, n_trials=n_trials)
    else:  # --nwb: the session, replayable; `rlbmi replay` of it decides exactly as the live run did
        assert flag == "--nwb" and output.stat().st_size > 0
        monkeypatch.chdir(tmp_path)
        replayed = tmp_path / "replayed.csv"
        argv = ["replay", str(output), "--decoder", decoder, "--headless", "--metrics", str(replayed)]
        code, _, err = invoke(argv, capfd)
        assert code == 0, err
        live_rows = read_table(pair.folder / OUTPUT_NAMES["--metrics"])
        assert [r["action"] for r in read_table(replayed)] == [r["action"] for r in live_rows]


def test_the_live_nwb_spike_times_of_a_session_without_a_decided_trial() -> None:
    """The NWB of a live session none of whose trials was decided still holds its bins' spikes (no traceback)."""
    from app.live.nwb import spike_times_of_bins

    ts, counts = np.array([1.0, 1.5, 2.0]), np.array([[1.0, 0.0], [2.0, 1.0], [0.0, 3.0]])
    spikes = spike_times_of_bins(ts, counts, np.array([]))
    for unit, times in enumerate(spikes):
        assert np.histogram(times, bins=[0.5, 1.0, 1.5, 2.0])[0].tolist() == counts[:, unit].tolist()


# ------------------------------------------------------------------ a study on a local Ray
@pytest.mark.slow
def test_a_study_over_every_decoder_a_scenario_and_every_format(recordings: dict[str, Path], tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    out = tmp_path / "study"
    sources = ["--scenario", SCENARIO, *(arg for name in FORMATS for arg in ("--recording", str(recordings[name])))]
    argv = ["study", "run", *sources, "--grid", f"decoder={','.join(DECODERS)}", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # RERUN not off: the study writes study.rrd
    done = subprocess.run(
        [sys.executable, "-m", "app", *argv, "--workers", "2", "--quiet"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study"]
    runs = pq.read_table(out / "runs.parquet").to_pandas()
    assert len(runs) == (1 + len(FORMATS)) * len(DECODERS)
    assert (runs.status == "ok").all(), runs[runs.status != "ok"].error.tolist()
    assert sorted(set(runs.decoder)) == sorted(DECODERS)
    assert runs.groupby("source").decoder.nunique().eq(len(DECODERS)).all()
    expected = runs.source.map(lambda s: SCENARIO_TRIALS if s == SCENARIO else RECORDING_TRIALS)
    assert (runs.n_trials == expected).all()
    trials = pq.read_table(out / "trials.parquet").to_pandas()
    assert len(trials) == expected.sum()
    # Every run's failures attributed (both forms: a verdict and a posterior), every success not.
    failed = ~trials.success.astype(bool)
    for word, p_user in (("attribution", "p_user"), ("attribution_causal", "p_user_causal")):
        assert trials[word][failed].isin(VERDICTS).all() and trials[word][~failed].isna().all()
        assert trials[p_user][failed].between(0.0, 1.0).all() and trials[p_user][~failed].isna().all()
    for name in ("success.png", "learning_curves.png"):
        assert (out / "figures" / name).stat().st_size > 1000
    assert_rrd(out / "study.rrd")
