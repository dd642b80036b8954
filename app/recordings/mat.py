"""MATLAB recordings (``.mat``): the file's header picks the reader, HDF5 for v7.3 (h5py), else v5 / v4 (scipy).

Layouts. Either a trials x units matrix of counts or rates (variable ``states`` unless
``MATOptions.states_variable`` says otherwise; rates in Hz as given), a target vector (``targets`` /
``targets_variable``: integers, or in v5 files strings or a cell array of strings) and optionally an outcome vector
(``outcomes`` / ``outcomes_variable``: logical or 0/1); or, when the states variable is absent, a struct array
``trial(n, k)`` (``trials_variable``) with a field ``spikes`` (units x 1-ms bins from the trial start) as in teaching
datasets: k is the target (labels "1".."K"), the trials are taken n by n, each of the K targets in turn
(trial(1, 1), trial(1, 2), ..., trial(2, 1), ...), and a trial's state is each unit's rate in Hz over the bins
[start, end) of ``window_ms`` = (start, end) ms after the trial start (default (0, 300)). Missing variables are one
line that lists the variables present. v7.3 files store matrices transposed (MATLAB is column-major); they are read
back in MATLAB's orientation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.recordings.session import (
    RecordedSession,
    RecordingError,
    check_rates,
    encode_targets,
    make_session,
    one_line,
    parse_outcomes,
)

__all__ = ["MATOptions", "read_mat"]


@dataclass(frozen=True)
class MATOptions:
    """Which variables of a MAT file hold the session, and the struct layout's window."""

    states_variable: str = "states"
    """The trials x units matrix of counts or rates."""
    targets_variable: str = "targets"
    """The target vector."""
    outcomes_variable: str = "outcomes"
    """The outcome vector, used when present."""
    trials_variable: str = "trial"
    """The struct array ``trial(n, k).spikes``, used when ``states_variable`` is absent."""
    window_ms: tuple[int, int] = (0, 300)
    """(start, end) ms after the trial start of the struct layout's rates, whole milliseconds."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "window_ms", _check_window_ms(self.window_ms))


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_MAT73_USERBLOCK = 512  # MATLAB's v7.3 files: a 512-byte MAT header, then HDF5


def _mat_is_hdf5(source: Path) -> bool:
    """v7.3 (HDF5 after MATLAB's 512-byte header block), else v5/v4: decided by the bytes, not the name."""
    with open(source, "rb") as handle:
        head = handle.read(_MAT73_USERBLOCK + len(_HDF5_SIGNATURE))
    return head[:8] == _HDF5_SIGNATURE or head[_MAT73_USERBLOCK:] == _HDF5_SIGNATURE


def read_mat(source: Path, options: MATOptions, *, labels: tuple[str, ...] | None) -> RecordedSession:
    """The session of a MAT file (module docstring). ``labels``: the targets' action order, None: sorted."""
    reader = _read_mat73 if _mat_is_hdf5(source) else _read_mat5
    try:
        raw = reader(source, options)
    except RecordingError:
        raise
    except Exception as error:  # scipy and h5py raise many types for a truncated or foreign file
        raise RecordingError(f"{source}: cannot be read as a MAT file ({one_line(error)})") from None
    if "spikes" in raw:
        states = _window_rates(source, raw["spikes"], raw["where"], options.window_ms, options.trials_variable)
        n = states.shape[0]
        raw_targets = np.array([str(j) for j in raw["targets"]])
        outcomes = None
    else:
        states = raw["states"]
        if states.ndim != 2:
            raise RecordingError(
                f"{source}: {options.states_variable} must be a trials x units matrix, got shape {states.shape}"
            )
        n, d = states.shape
        if n == 0 or d == 0:
            raise RecordingError(f"{source}: {options.states_variable} is empty (shape {states.shape})")
        raw_targets = raw["targets"]
        if raw_targets.shape[0] != n:
            raise RecordingError(
                f"{source}: {options.targets_variable} has {raw_targets.shape[0]} entries, "
                f"{options.states_variable} has {n} trials (rows)"
            )
        outcomes = None
        if raw.get("outcomes") is not None:
            if raw["outcomes"].shape[0] != n:
                raise RecordingError(
                    f"{source}: {options.outcomes_variable} has {raw['outcomes'].shape[0]} entries, "
                    f"{options.states_variable} has {n} trials"
                )
            outcomes = parse_outcomes(source, raw["outcomes"], options.outcomes_variable)
    unit_names = tuple(f"unit_{k}" for k in range(states.shape[1]))
    check_rates(source, states, unit_names, row_name=lambda k: f"trial {k + 1}")
    targets, target_labels = encode_targets(source, raw_targets, options.targets_variable, labels)
    return make_session(
        states=states,
        targets=targets,
        target_labels=target_labels,
        outcomes=outcomes,
        unit_names=unit_names,
        go_cue_times=None,
        source=source,
        fmt="mat",
    )


def _check_whole(source: Path, present: list[str]) -> None:
    """Raise when the file ends inside a variable: a truncated v5 file lists only the variables before the cut, so a
    variable missing from it is the cut's doing, not the file's content."""
    import scipy.io

    try:
        scipy.io.loadmat(str(source), variable_names=present or None)
    except Exception as error:  # scipy raises OSError, ValueError... for a file cut short
        listed = ", ".join(present) or "no variable"
        raise RecordingError(
            f"{source}: the file is truncated or damaged ({one_line(error)}): only {listed} could be listed"
        ) from None


def _missing(source: Path, options: MATOptions, present: list[str]) -> RecordingError:
    listed = ", ".join(sorted(present)) or "none"
    return RecordingError(
        f"{source}: no variable {options.states_variable!r} (trials x units) "
        f"nor struct array {options.trials_variable!r} "
        f"(variables: {listed}); choose them with --states-variable / --trials-variable"
    )


def _mat_vector(source: Path, value: np.ndarray, name: str) -> np.ndarray:
    """A MATLAB vector (n x 1 or 1 x n) as 1-D; integer-valued numbers as int64, strings as str."""
    array = np.asarray(value)
    if array.dtype.kind == "O":  # a cell array of strings (v5)
        flat = array.ravel()
        if not all(isinstance(v, np.ndarray) and v.dtype.kind == "U" and v.size <= 1 for v in flat):
            raise RecordingError(f"{source}: {name} must be a numeric vector or a cell array of strings")
        return np.array([str(v[0]) if v.size else "" for v in flat])
    if array.dtype.kind == "U":  # a char matrix (v5): one row per trial
        return np.array([str(v) for v in array.ravel()])
    if array.ndim > 2 or (array.ndim == 2 and min(array.shape) > 1):
        raise RecordingError(f"{source}: {name} must be a vector (one entry per trial), got shape {array.shape}")
    flat = array.ravel()
    if flat.dtype.kind == "b":
        return flat
    if flat.dtype.kind not in "iuf":
        raise RecordingError(f"{source}: {name} must be numbers or strings, got dtype {flat.dtype}")
    if flat.dtype.kind == "f":
        if not np.all(np.isfinite(flat)) or not np.all(flat == np.round(flat)):
            raise RecordingError(f"{source}: {name} must hold whole numbers (target codes), not fractions or NaN")
        return flat.astype(np.int64)
    return flat.astype(np.int64)


def _read_mat5(source: Path, options: MATOptions) -> dict[str, Any]:
    import scipy.io

    try:
        present = [name for name, _, _ in scipy.io.whosmat(str(source))]
    except Exception as error:
        raise RecordingError(f"{source}: cannot be read as a MAT file ({one_line(error)})") from None
    if options.states_variable in present:
        wanted = [options.states_variable, options.targets_variable] + (
            [options.outcomes_variable] if options.outcomes_variable in present else []
        )
        if options.targets_variable not in present:
            _check_whole(source, present)
            raise RecordingError(
                f"{source}: no target variable {options.targets_variable!r} (variables: {', '.join(sorted(present))}); "
                "choose it with --targets-variable"
            )
        data = scipy.io.loadmat(str(source), variable_names=wanted, squeeze_me=False, chars_as_strings=True)
        states = np.asarray(data[options.states_variable])
        if states.dtype.kind not in "iufb":
            raise RecordingError(
                f"{source}: {options.states_variable} must be numbers (counts or Hz), got dtype {states.dtype}"
            )
        out = {
            "states": states.astype(np.float64),
            "targets": _mat_vector(source, data[options.targets_variable], options.targets_variable),
        }
        if options.outcomes_variable in data:
            out["outcomes"] = _mat_vector(source, data[options.outcomes_variable], options.outcomes_variable)
        return out
    if options.trials_variable not in present:
        _check_whole(source, present)
        raise _missing(source, options, present)
    data = scipy.io.loadmat(
        str(source), variable_names=[options.trials_variable], squeeze_me=False, struct_as_record=True
    )
    trials = data[options.trials_variable]
    if trials.dtype.names is None or "spikes" not in trials.dtype.names:
        fields = ", ".join(trials.dtype.names or ()) or "none"
        raise RecordingError(
            f"{source}: {options.trials_variable} must be a struct array with a field 'spikes' (fields: {fields})"
        )
    if trials.ndim != 2:
        raise RecordingError(
            f"{source}: {options.trials_variable} must be an n x k struct array, got shape {trials.shape}"
        )
    n, k = trials.shape
    spikes = [[np.asarray(trials[i, j]["spikes"]) for j in range(k)] for i in range(n)]
    return _struct_layout(spikes)


def _struct_layout(spikes: list[list[np.ndarray]]) -> dict[str, Any]:
    """trial(i, j) spikes in the session order of the module docstring: i outer, j (the target) inner."""
    ordered, targets, where = [], [], []
    for i, row in enumerate(spikes):
        for j, array in enumerate(row):
            ordered.append(array)
            targets.append(j + 1)
            where.append((i + 1, j + 1))
    return {"spikes": ordered, "targets": targets, "where": where}


def _read_mat73(source: Path, options: MATOptions) -> dict[str, Any]:
    import h5py

    with h5py.File(source, "r") as handle:
        present = [name for name in handle if not name.startswith("#")]
        if options.states_variable in present:
            if options.targets_variable not in present:
                raise RecordingError(
                    f"{source}: no target variable {options.targets_variable!r} "
                    f"(variables: {', '.join(sorted(present))}); "
                    "choose it with --targets-variable"
                )
            states, targets = options.states_variable, options.targets_variable
            out = {
                "states": _h5_matrix(source, handle[states], states).astype(np.float64),
                "targets": _mat_vector(source, _h5_matrix(source, handle[targets], targets), targets),
            }
            if options.outcomes_variable in present:
                raw = _h5_matrix(source, handle[options.outcomes_variable], options.outcomes_variable)
                out["outcomes"] = _mat_vector(source, raw, options.outcomes_variable)
            return out
        if options.trials_variable not in present:
            raise _missing(source, options, present)
        group = handle[options.trials_variable]
        if not isinstance(group, h5py.Group) or _h5_class(group) != "struct":
            raise RecordingError(
                f"{source}: {options.trials_variable} is not a struct array (MATLAB class {_h5_class(group)})"
            )
        if "spikes" not in group:
            fields = ", ".join(group) or "none"
            raise RecordingError(f"{source}: {options.trials_variable} has no field 'spikes' (fields: {fields})")
        field = group["spikes"]
        if field.dtype != h5py.ref_dtype:
            raise RecordingError(
                f"{source}: {options.trials_variable} has a single element; a replay needs an n x k array"
            )
        refs = field[()].T  # MATLAB's (n, k)
        if refs.ndim != 2:
            raise RecordingError(
                f"{source}: {options.trials_variable} must be an n x k struct array, got shape {refs.shape}"
            )
        spikes = [
            [
                _h5_matrix(source, handle[refs[i, j]], f"{options.trials_variable}({i + 1}, {j + 1}).spikes")
                for j in range(refs.shape[1])
            ]
            for i in range(refs.shape[0])
        ]
        return _struct_layout(spikes)


def _h5_class(node: Any) -> str:
    value = node.attrs.get("MATLAB_class", b"")
    return value.decode("ascii", errors="replace") if isinstance(value, bytes) else str(value)


def _h5_matrix(source: Path, dataset: Any, name: str) -> np.ndarray:
    """A numeric v7.3 variable in MATLAB's orientation (HDF5 holds it transposed)."""
    import h5py

    if not isinstance(dataset, h5py.Dataset):
        raise RecordingError(f"{source}: {name} is a {_h5_class(dataset) or 'group'}, not a numeric matrix")
    cls = _h5_class(dataset)
    if dataset.attrs.get("MATLAB_empty", 0):
        return np.zeros((0, 0))
    if cls == "char" or dataset.dtype.kind not in "iufb":
        raise RecordingError(f"{source}: {name} must be numeric in a v7.3 file (MATLAB class {cls or dataset.dtype})")
    array = np.asarray(dataset[()])
    if cls == "logical":
        array = array.astype(bool)
    return array.T


def _window_rates(
    source: Path, spikes: list[np.ndarray], where: list[tuple[int, int]], window_ms: tuple[int, int], variable: str
) -> np.ndarray:
    """Each trial's rate in Hz per unit over the 1-ms bins [start, end) of its ``spikes`` (units x bins)."""
    start, end = window_ms
    rates = []
    units = None
    for array, (i, j) in zip(spikes, where, strict=True):
        name = f"{variable}({i}, {j}).spikes"
        if array.dtype.kind not in "iufb" or array.ndim != 2:
            raise RecordingError(f"{source}: {name} must be a units x 1-ms bins numeric matrix, got {array.shape}")
        if units is None:
            units = array.shape[0]
        elif array.shape[0] != units:
            raise RecordingError(f"{source}: {name} has {array.shape[0]} units, {variable}(1, 1).spikes {units}")
        if array.shape[1] < end:
            raise RecordingError(
                f"{source}: {name} has {array.shape[1]} ms of bins, the window ends at {end} ms (--window-ms)"
            )
        counts = array[:, start:end].astype(np.float64).sum(axis=1)
        rates.append(counts / ((end - start) / 1000.0))
    if not rates:
        raise RecordingError(f"{source}: {variable} has no trials")
    return np.stack(rates)


def _check_window_ms(window_ms: Any) -> tuple[int, int]:
    try:
        start, end = (float(v) for v in window_ms)
    except (TypeError, ValueError):
        raise ValueError(f"window_ms must be (start, end) in ms, got {window_ms!r}") from None
    if not (math.isfinite(start) and math.isfinite(end)) or start != int(start) or end != int(end):
        raise ValueError(f"window_ms must be whole milliseconds (1-ms bins), got {window_ms!r}")
    if start < 0 or end <= start:
        raise ValueError(f"window_ms must have 0 <= start < end, got {window_ms!r}")
    return int(start), int(end)
