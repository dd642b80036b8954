"""Shared fixtures and readers of the test suite: the rerun binary, recordings and tables read back, free ports."""

from __future__ import annotations

import csv
import socket
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from app.viz.recorder import rerun_binary


def rerun_cli(*args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run the rerun binary of this interpreter's rerun-sdk (no activated venv needed)."""
    return subprocess.run([rerun_binary(), *map(str, args)], capture_output=True, text=True, timeout=timeout)


def rrd_verify(path: str | Path) -> subprocess.CompletedProcess[str]:
    """``rerun rrd verify PATH``: exit 0 when the file is a whole, valid recording."""
    return rerun_cli("rrd", "verify", path)


@pytest.fixture
def verify_rrd():
    return rrd_verify


def rrd_compare(first: str | Path, second: str | Path, *, folder: str | Path) -> subprocess.CompletedProcess[str]:
    """``rerun rrd compare --unordered`` of the two recordings after compacting each (``rerun rrd optimize``).

    Exit 0 when they hold the same data. The recorder batches chunks on a clock, so two equal runs can cut the
    same rows into different chunks (more so on a loaded machine); compacting first makes the chunks comparable.
    ``log_time`` (wall clock) is ignored by the comparison. The compacted copies are written to ``folder``.
    """
    compacted = []
    for k, path in enumerate((first, second)):
        out = Path(folder) / f"compacted-{k}-{Path(path).name}"
        optimized = rerun_cli("rrd", "optimize", path, "-o", out)
        if optimized.returncode != 0:
            return optimized
        compacted.append(out)
    return rerun_cli("rrd", "compare", "--unordered", *compacted)


# ------------------------------------------------------------------ recordings and tables read back
def rrd_series(path: str | Path, entity: str) -> dict[int, list]:
    """Per trial, the values logged on ``entity`` (its first component column), read with Rerun's own reader."""
    out: dict[int, list] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or "trial" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]
        for trial, value in zip(batch.column("trial").to_pylist(), batch.column(names[0]).to_pylist(), strict=True):
            out[trial].append(value)
    return out


def rrd_trials(path: str | Path, entity: str = "/metrics/success") -> set[int]:
    """The trials that have data on ``entity`` in the recording (default: every recorded trial's success)."""
    trials: set[int] = set()
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity and "trial" in chunk.timeline_names:
            trials.update(chunk.to_record_batch().column("trial").to_pylist())
    return trials


def read_table(path: str | Path) -> list[dict[str, str]]:
    """A CSV table (the metrics table) as one dict per row, keyed by column."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def read_rows(path: str | Path) -> list[list[str]]:
    """A CSV file's rows as written, the header included."""
    with open(path, newline="") as f:
        return list(csv.reader(f))


# ------------------------------------------------------------------ the machine
def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def vulkan_available() -> bool:
    """Whether a Vulkan driver is installed (the real viewer needs one; mesa-vulkan-drivers renders in software)."""
    return any(any(Path(folder).glob("*.json")) for folder in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d"))


def write_eight_target_npz(path, *, trials: int = 24, units: int = 12, seed: int = 0, labels=None):
    """A small recording of 8 cosine-tuned reach directions (labels may hold '/', spaces, unicode)."""
    rng = np.random.default_rng(seed)
    labels = labels or [f"T{k}" for k in range(8)]
    angles = 2.0 * np.pi * np.arange(8) / 8
    preferred = rng.uniform(0.0, 2.0 * np.pi, size=units)
    order = np.concatenate([rng.permutation(8) for _ in range(-(-trials // 8))])[:trials]
    rates = 10.0 + 6.0 * np.cos(angles[order][:, None] - preferred[None, :]) + rng.normal(0.0, 1.0, (trials, units))
    np.savez(path, states=np.maximum(rates, 0.0), targets=np.array(labels)[order])
    return path


def verdict_cells(attribution, trial: int) -> tuple[str, str, str, str]:
    """The table's four attribution cells of ``trial`` (attribution, attribution_causal, p_user, p_user_causal),
    worked out from a ``SessionAttribution``'s records by the rule in words, independently of
    ``app.experiment.verdicts``: undetermined when the model had too little data or p_user is within 0.1 of 0.5,
    else the model's call; p_user as its repr; all empty where a form has no record of the trial."""
    words, posteriors = [], []
    for form in (attribution.hindsight, attribution.causal):
        found = form.get(trial)
        if found is None:
            words.append("")
            posteriors.append("")
            continue
        near = abs(found.p_user - 0.5) < 0.1
        words.append("undetermined" if not found.determined or near else str(found.attribution))
        posteriors.append(repr(float(found.p_user)))
    return (words[0], words[1], posteriors[0], posteriors[1])
