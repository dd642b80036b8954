"""MATLAB input: v5 files written by scipy.io.savemat and v7.3 files written as MATLAB does (HDF5 with a 512-byte
MAT header and MATLAB_class attributes), in the matrix and the struct-array layouts; round trips equal the NPZ."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import scipy.io

from app.recordings import MATOptions, ReadOptions, RecordingError, load_recording

# ------------------------------------------------------------------ writers
_MAT73_HEADER = (
    b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
).ljust(116, b" ")


def write_mat73(path: Path, variables: dict[str, Any]) -> Path:
    """A v7.3 MAT-file as MATLAB writes one: HDF5 behind a 512-byte user block whose first 128 bytes are the MAT
    header (116 bytes of text, 8 of subsystem offset, version 0x0200, endian indicator "IM"); every variable
    transposed (MATLAB is column-major) with its MATLAB_class; a struct array (a dict holding a 2-D object array
    of dicts) as a group of MATLAB_class "struct" with MATLAB_fields, each field a dataset of object references
    into "#refs#"."""
    with h5py.File(path, "w", userblock_size=512) as handle:
        refs = handle.create_group("#refs#")
        for name, value in variables.items():
            if isinstance(value, np.ndarray) and value.dtype == object:
                _struct(handle, refs, name, value)
            else:
                _numeric(handle, name, np.asarray(value))
    with open(path, "r+b") as raw:
        raw.write(_MAT73_HEADER + b"\x00" * 8 + b"\x00\x02" + b"IM")
    return path


def _numeric(parent: Any, name: str, array: np.ndarray) -> h5py.Dataset:
    matlab = array if array.ndim == 2 else array.reshape(-1, 1)
    klass = "logical" if matlab.dtype == bool else "double"
    data = matlab.astype(np.uint8) if klass == "logical" else matlab.astype(np.float64)
    dataset = parent.create_dataset(name, data=data.T)
    dataset.attrs["MATLAB_class"] = np.bytes_(klass)
    if klass == "logical":
        dataset.attrs["MATLAB_int_decode"] = np.int32(1)
    return dataset


def _struct(handle: h5py.File, refs: h5py.Group, name: str, elements: np.ndarray) -> None:
    group = handle.create_group(name)
    group.attrs["MATLAB_class"] = np.bytes_("struct")
    fields = list(elements.flat[0])
    names = np.empty(len(fields), dtype=object)
    for k, field in enumerate(fields):
        names[k] = np.array(list(field), dtype="S1")
    group.attrs.create("MATLAB_fields", names, dtype=h5py.vlen_dtype(np.dtype("S1")))
    n, k = elements.shape
    for field in fields:
        references = np.empty((k, n), dtype=h5py.ref_dtype)  # MATLAB's (n, k), transposed
        for i in range(n):
            for j in range(k):
                target = _numeric(refs, f"{name}_{field}_{i}_{j}", np.asarray(elements[i, j][field]))
                references[j, i] = target.ref
        group.create_dataset(field, data=references, dtype=h5py.ref_dtype)


def _dataset(n: int = 24, d: int = 5, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    targets = rng.permutation(np.arange(n) % 3) + 1  # MATLAB codes 1..3
    states = rng.poisson(8.0, size=(n, d)).astype(float) + 1.0
    outcomes = rng.random(n) < 0.5
    return {"states": states, "targets": targets, "outcomes": outcomes}


def _same(a, b) -> None:
    assert np.array_equal(a.states, b.states)
    assert np.array_equal(a.targets, b.targets)
    assert a.target_labels == b.target_labels
    assert a.unit_names == b.unit_names
    assert (a.outcomes is None and b.outcomes is None) or np.array_equal(a.outcomes, b.outcomes)


# -------------------------------------------------------------------- tests
def test_v5_and_v73_matrices_read_as_the_npz_of_the_same_data(tmp_path: Path) -> None:
    data = _dataset()
    np.savez(tmp_path / "same.npz", **data)
    scipy.io.savemat(tmp_path / "v5.mat", {**data, "targets": data["targets"][:, None]})  # MATLAB's n x 1
    write_mat73(tmp_path / "v73.mat", data)
    assert (tmp_path / "v73.mat").read_bytes()[:10] == b"MATLAB 7.3"
    assert h5py.is_hdf5(tmp_path / "v73.mat")
    npz = load_recording(tmp_path / "same.npz")
    for name in ("v5.mat", "v73.mat"):
        mat = load_recording(tmp_path / name)
        assert mat.format == "mat"
        _same(mat, npz)
    assert npz.target_labels == ("1", "2", "3")


def test_selectable_variable_names_and_a_one_line_error_listing_the_variables(tmp_path: Path) -> None:
    data = _dataset()
    renamed = {"rates": data["states"], "classID": data["targets"], "hit": data["outcomes"]}
    scipy.io.savemat(tmp_path / "v5.mat", renamed)
    write_mat73(tmp_path / "v73.mat", renamed)
    for name in ("v5.mat", "v73.mat"):
        with pytest.raises(RecordingError) as error:
            load_recording(tmp_path / name)
        message = str(error.value)
        assert "\n" not in message and "no variable 'states'" in message
        assert "variables: classID, hit, rates" in message
        names = MATOptions(states_variable="rates", targets_variable="classID", outcomes_variable="hit")
        got = load_recording(tmp_path / name, ReadOptions(mat=names))
        assert np.array_equal(got.states, data["states"]) and np.array_equal(got.outcomes, data["outcomes"])
        with pytest.raises(RecordingError, match="no target variable 'targets'"):
            load_recording(tmp_path / name, ReadOptions(mat=MATOptions(states_variable="rates")))


def _struct_trials(n: int, k: int, units: int, bins: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    trials = np.empty((n, k), dtype=object)
    for i in range(n):
        for j in range(k):
            rate = 0.02 + 0.03 * ((np.arange(units) + j) % k) / k  # spikes per 1-ms bin, tuned to the target
            trials[i, j] = {
                "trialId": float(i * k + j + 1),
                "spikes": (rng.random((units, bins)) < rate[:, None]).astype(float),
            }
    return trials


def test_the_struct_array_layout_counts_the_window_from_the_trial_start(tmp_path: Path) -> None:
    n, k, units, bins = 4, 3, 6, 400
    trials = _struct_trials(n, k, units, bins, seed=1)
    v5 = np.empty((n, k), dtype=[("trialId", object), ("spikes", object)])
    for i in range(n):
        for j in range(k):
            v5[i, j] = (trials[i, j]["trialId"], trials[i, j]["spikes"])
    scipy.io.savemat(tmp_path / "v5.mat", {"trial": v5})
    write_mat73(tmp_path / "v73.mat", {"trial": trials})
    # By hand: trial(i, j) in the order i outer, j inner; rate = spikes in bins [50, 250) / 0.2 s.
    expected = np.array([trials[i, j]["spikes"][:, 50:250].sum(axis=1) / 0.2 for i in range(n) for j in range(k)])
    targets = np.array([j for _ in range(n) for j in range(k)])
    np.savez(tmp_path / "same.npz", states=expected, targets=targets + 1)
    npz = load_recording(tmp_path / "same.npz")
    for name in ("v5.mat", "v73.mat"):
        mat = load_recording(tmp_path / name, ReadOptions(mat=MATOptions(window_ms=(50, 250))))
        _same(mat, npz)
    with pytest.raises(RecordingError, match=r"trial\(1, 1\)\.spikes has 400 ms of bins, the window ends at 500 ms"):
        load_recording(tmp_path / "v73.mat", ReadOptions(mat=MATOptions(window_ms=(0, 500))))
    with pytest.raises(RecordingError, match="variables: trial"):
        load_recording(tmp_path / "v5.mat", ReadOptions(mat=MATOptions(trials_variable="trials")))


@pytest.mark.parametrize("version", ["v5", "v73"])
def test_bad_mat_contents_are_one_line_errors_as_for_the_other_formats(tmp_path: Path, version: str) -> None:
    data = _dataset()
    write = (lambda p, v: scipy.io.savemat(p, v)) if version == "v5" else write_mat73
    cases = {
        "negative": ({**data, "states": -data["states"]}, "negative rate"),
        "short": ({**data, "targets": data["targets"][:-1]}, "has 23 entries"),
        "fraction": ({**data, "targets": data["targets"] + 0.5}, "whole numbers"),
        "one-target": ({**data, "targets": np.ones(24)}, "only one target"),
    }
    for name, (variables, fragment) in cases.items():
        path = write(tmp_path / f"{name}.mat", variables) or tmp_path / f"{name}.mat"
        with pytest.raises(RecordingError) as error:
            load_recording(path)
        assert fragment in str(error.value) and "\n" not in str(error.value), (name, str(error.value))
    garbage = tmp_path / "garbage.mat"
    garbage.write_bytes(b"not a mat file at all" * 10)
    with pytest.raises(RecordingError, match="cannot be read as a MAT file"):
        load_recording(garbage)


def test_rlbmi_replay_reads_a_mat_file_over_epochs(tmp_path: Path) -> None:
    from app.cli.main import main

    n, k, units, bins = 6, 3, 6, 300
    write_mat73(tmp_path / "teach.mat", {"trial": _struct_trials(n, k, units, bins, seed=2)})
    summary = tmp_path / "summary.csv"
    args = ["replay", str(tmp_path / "teach.mat"), "--window-ms", "0:300", "--epochs", "2", "--headless"]
    assert main([*args, "--summary", str(summary)]) == 0
    assert summary.read_text().splitlines()[0] == "run,epoch,split,success,n"
    with pytest.raises(SystemExit) as stop:  # argparse: one line, exit 2
        main(["replay", str(tmp_path / "teach.mat"), "--window-ms", "300:0", "--headless"])
    assert stop.value.code == 2
    assert main(["replay", str(tmp_path / "teach.mat"), "--window-ms", "0:400", "--headless"]) == 2  # too long
