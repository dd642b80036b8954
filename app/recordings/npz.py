"""NPZ recordings (``np.load(path, allow_pickle=False)``: object arrays are refused): the states as given.

Layout. ``states`` (trials x units, Hz), ``targets`` (trials; strings or integers), optional ``outcomes`` (trials)
and optional ``unit_names`` (units; strings). No other array is accepted, so a misspelt name is an error. Units
are named ``unit_0``, ``unit_1``, ... unless ``unit_names`` is given. The arrays' names are fixed: the format has
no options.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from app.recordings.session import (
    RecordedSession,
    RecordingError,
    as_text,
    check_rates,
    encode_targets,
    make_session,
    one_line,
    parse_outcomes,
)

__all__ = ["NPZ_ARRAYS", "read_npz"]

NPZ_ARRAYS = ("states", "targets", "outcomes", "unit_names")
"""The arrays an NPZ recording may hold."""


def read_npz(source: Path, *, labels: tuple[str, ...] | None) -> RecordedSession:
    """The session of an NPZ file (module docstring). ``labels``: the targets' action order, None: sorted."""
    arrays = _read_arrays(source)
    for name in ("states", "targets"):
        if name not in arrays:
            raise RecordingError(f"{source}: missing array {name!r} (the file has: {', '.join(arrays) or 'nothing'})")
    raw_states = arrays["states"]
    if raw_states.dtype.kind not in "iuf":
        raise RecordingError(f"{source}: states must be numbers (Hz), got dtype {raw_states.dtype}")
    if raw_states.ndim != 2:
        raise RecordingError(f"{source}: states must be 2-D (trials x units), got shape {raw_states.shape}")
    n, d = raw_states.shape
    if n == 0:
        raise RecordingError(f"{source}: no trials (states has shape {raw_states.shape})")
    if d == 0:
        raise RecordingError(f"{source}: no units (states has shape {raw_states.shape})")
    raw_targets = arrays["targets"]
    if raw_targets.ndim != 1:
        raise RecordingError(f"{source}: targets must be 1-D (one per trial), got shape {raw_targets.shape}")
    if raw_targets.shape[0] != n:
        raise RecordingError(f"{source}: targets has {raw_targets.shape[0]} entries, states has {n} trials (rows)")
    if "unit_names" in arrays:
        raw_names = arrays["unit_names"]
        if raw_names.dtype.kind not in "US" or raw_names.shape != (d,):
            raise RecordingError(
                f"{source}: unit_names must be {d} strings (one per column of states), "
                f"got dtype {raw_names.dtype} shape {raw_names.shape}"
            )
        unit_names = tuple(as_text(v).strip() for v in raw_names)
    else:
        unit_names = tuple(f"unit_{k}" for k in range(d))
    states = raw_states.astype(np.float64)
    check_rates(source, states, unit_names, row_name=lambda k: f"trial {k + 1}")
    targets, target_labels = encode_targets(source, raw_targets, "targets", labels)
    outcomes = None
    if "outcomes" in arrays:
        raw_outcomes = arrays["outcomes"]
        if raw_outcomes.shape != (n,):
            raise RecordingError(
                f"{source}: outcomes must have one entry per trial ({n}), got shape {raw_outcomes.shape}"
            )
        outcomes = parse_outcomes(source, raw_outcomes, "outcomes")
    return make_session(
        states=states,
        targets=targets,
        target_labels=target_labels,
        outcomes=outcomes,
        unit_names=unit_names,
        go_cue_times=None,
        source=source,
        fmt="npz",
    )


def _read_arrays(source: Path) -> dict[str, np.ndarray]:
    """Every array of the archive, by name; ``RecordingError`` for anything that is not a plain NPZ archive."""
    arrays: dict[str, np.ndarray] = {}
    try:
        # Our own handle, closed on every path (np.load leaks its own when the archive is corrupt).
        with open(source, "rb") as handle:
            archive = np.load(handle, allow_pickle=False)
            if not isinstance(archive, np.lib.npyio.NpzFile):
                raise RecordingError(f"{source}: not an NPZ archive (a single array?); save with np.savez")
            with archive:
                names = list(archive.files)
                unknown = [name for name in names if name not in NPZ_ARRAYS]
                if unknown:
                    raise RecordingError(
                        f"{source}: unknown array {unknown[0]!r} (accepted: {', '.join(NPZ_ARRAYS)}; "
                        f"the file has: {', '.join(names)})"
                    )
                for name in names:
                    arrays[name] = _npz_member(source, archive, name)
    except RecordingError:
        raise
    except ValueError as error:
        if "Object arrays" in str(error):
            raise RecordingError(
                f"{source}: object arrays are not accepted (save strings as a fixed-width str array)"
            ) from None
        if "pickle" in str(error):  # neither a zip nor a .npy: numpy takes it for a pickle, which is never loaded
            raise RecordingError(f"{source}: not an NPZ archive (no zip or .npy header)") from None
        raise RecordingError(f"{source}: cannot be read as NPZ ({one_line(error)})") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as error:
        raise RecordingError(f"{source}: cannot be read as NPZ ({one_line(error)})") from None
    return arrays


def _npz_member(source: Path, archive: Any, name: str) -> np.ndarray:
    """One array of an NPZ archive, its ``.npy`` header checked first: the magic, and a shape whose data the
    member really holds (a header claiming (1e11, 2) is refused before anything is allocated)."""
    member = f"{name}.npy"
    try:
        info = archive.zip.getinfo(member)
        with archive.zip.open(member) as stream:
            version = np.lib.format.read_magic(stream)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
    except KeyError:
        raise RecordingError(f"{source}: array {name!r} is not a .npy member ({member} missing)") from None
    except ValueError as error:
        raise RecordingError(f"{source}: array {name!r} has no valid .npy header ({one_line(error)})") from None
    claimed = math.prod(shape) * dtype.itemsize
    if claimed > info.file_size:
        raise RecordingError(
            f"{source}: array {name!r} claims shape {shape} ({claimed:,} bytes) but holds {info.file_size:,} bytes"
        )
    array = archive[name]
    if not isinstance(array, np.ndarray):
        raise RecordingError(f"{source}: array {name!r} is not a .npy array")
    return array
