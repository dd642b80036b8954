"""The recordings package: its reader table, its light imports, the command line's format flags, atomic NWB writes."""

from __future__ import annotations

import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from pynwb import NWBHDF5IO, NWBFile

from app.cli.main import build_parser
from app.cli.recording_args import read_options
from app.recordings import (
    FORMATS,
    READERS,
    MATOptions,
    NWBOptions,
    ReadOptions,
    RecordingError,
    TableOptions,
    load_recording,
)
from app.recordings.examples import write_example_nwb

ROOT = Path(__file__).resolve().parent.parent
HEAVY = {"torch", "sim", "decoder", "gymnasium", "pybullet"}


def _modules_after(code: str) -> set[str]:
    """The top-level packages a fresh interpreter has imported after running ``code``."""
    script = f"import sys\n{code}\nprint(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=ROOT)
    return set(result.stdout.split())


def test_reading_a_recording_imports_neither_the_decoder_nor_the_simulator(tmp_path: Path) -> None:
    npz = tmp_path / "s.npz"
    np.savez(npz, states=np.array([[1.0, 2.0], [3.0, 1.0]]), targets=np.array(["A", "B"]))
    nwb = write_example_nwb(tmp_path / "s.nwb", n_trials=4)
    read = f"from app.recordings import load_recording; load_recording({str(npz)!r}); load_recording({str(nwb)!r})"
    loaded = _modules_after(read)
    assert "numpy" in loaded and "pynwb" in loaded and not loaded & HEAVY, loaded & HEAVY


def test_the_format_flags_import_nothing_heavy() -> None:
    # (``app.cli`` itself names the decoders from ``decoder.names``, which loads no decoder.)
    assert not _modules_after("import app.cli.recording_args") & {"numpy", "torch", "sim", "gymnasium", "pybullet"}


def test_the_reader_table_names_every_format_and_the_extension_is_case_insensitive(tmp_path: Path) -> None:
    assert FORMATS == {".nwb": "nwb", ".npz": "npz", ".csv": "csv", ".mat": "mat"}
    assert {extension: reader.name for extension, reader in READERS.items()} == FORMATS
    path = tmp_path / "UPPER.NPZ"
    with open(path, "wb") as handle:  # (np.savez would append ".npz" to the name)
        np.savez(handle, states=np.array([[1.0, 2.0], [3.0, 1.0]]), targets=np.array([1, 2]))
    assert load_recording(path).format == "npz"


def test_each_reading_command_takes_the_same_format_flags_into_the_same_options() -> None:
    parser = build_parser()
    flags = [
        "--window-secs", "0.3", "--go-cue-column", "cue", "--target-column", "side", "--outcome-column", "hit",
        "--states-variable", "rates", "--targets-variable", "classID", "--outcomes-variable", "ok",
        "--trials-variable", "trials", "--window-ms", "50:250",
    ]  # fmt: skip
    expected = ReadOptions(
        nwb=NWBOptions(window_secs=0.3, go_cue_column="cue", target_column="side", outcome_column="hit"),
        table=TableOptions(target_column="side", outcome_column="hit"),
        mat=MATOptions(
            states_variable="rates",
            targets_variable="classID",
            outcomes_variable="ok",
            trials_variable="trials",
            window_ms=(50, 250),
        ),
    )
    commands = {
        "replay": ["replay", "f.nwb"],
        "compare": ["compare", "--decoders", "qktd", "--recording", "f.nwb"],
        "report": ["report", "--replay", "f.nwb"],
        "stream": ["stream", "--recording", "f.nwb"],
    }
    for name, command in commands.items():
        # No flag: the options' own defaults (the window unset: the file's own, else 2 s).
        assert read_options(parser.parse_args(command)) == ReadOptions(), name
        assert read_options(parser.parse_args([*command, *flags])) == expected, name


def _nwb_with_scratch(path: Path, **scratch: object) -> Path:
    nwb = NWBFile(session_description="s", identifier="i", session_start_time=datetime(2024, 1, 1, tzinfo=UTC))
    nwb.add_trial_column(name="go_cue_time", description="go")
    nwb.add_trial_column(name="target", description="target")
    for k, target in enumerate("ABAB"):
        nwb.add_trial(start_time=3.0 * k, stop_time=3.0 * k + 2.5, go_cue_time=3.0 * k, target=target)
    nwb.add_unit(spike_times=np.arange(0.0, 12.0, 0.1))
    for name, value in scratch.items():
        nwb.add_scratch(value, name=name, description=name)
    with NWBHDF5IO(str(path), mode="w") as io:
        io.write(nwb)
    return path


def test_a_files_own_window_and_labels_are_checked_and_given_options_win(tmp_path: Path) -> None:
    path = _nwb_with_scratch(tmp_path / "own.nwb", window_secs=np.float64(0.5), target_labels=np.array(["B", "A"]))
    own = load_recording(path)
    assert own.window_secs == 0.5 and own.target_labels == ("B", "A") and own.targets.tolist() == [1, 0, 1, 0]
    np.testing.assert_allclose(own.states[:, 0], 5 / 0.5)  # spikes at 0.0, 0.1, ..., 0.4 in [go, go + 0.5)
    given = load_recording(path, ReadOptions(nwb=NWBOptions(window_secs=1.0), target_labels=("A", "B")))
    assert given.window_secs == 1.0 and given.target_labels == ("A", "B")
    assert load_recording(_nwb_with_scratch(tmp_path / "plain.nwb")).window_secs == 2.0
    for name, scratch, message in (
        ("negative", {"window_secs": np.float64(-1.0)}, "scratch 'window_secs' must be one positive number"),
        ("twice", {"target_labels": np.array(["A", "A"])}, "scratch 'target_labels': target_labels must be distinct"),
        ("numbers", {"target_labels": np.array([1, 2])}, "scratch 'target_labels' must be a list of target labels"),
    ):
        bad = _nwb_with_scratch(tmp_path / f"{name}.nwb", **scratch)
        with pytest.raises(RecordingError) as caught:
            load_recording(bad)
        assert str(bad) in str(caught.value) and message in str(caught.value) and "\n" not in str(caught.value)


def test_an_nwb_write_that_fails_leaves_the_old_file_and_no_temporary(tmp_path: Path, monkeypatch) -> None:
    path = write_example_nwb(tmp_path / "example.nwb", n_trials=4)
    before = path.read_bytes()

    def fail(self, *args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(NWBHDF5IO, "write", fail)
    with pytest.raises(OSError, match="disk full"):
        write_example_nwb(path, n_trials=6)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["example.nwb"]
