"""Start-up time of the command line (``rlbmi --help``, ``rlbmi run --help``, ``rlbmi scenarios``) and of reading
a recording (``app.recordings.load_recording`` of a 40-trial NPZ file, imports included).

    python benchmarks/cli_startup.py [--runs 9]

Each command runs as a fresh process (``python -m app ...``, what the ``rlbmi`` script runs), ``--runs`` times,
interleaved with ``python -c pass`` (the interpreter's own start, the floor); prints the median wall time of each
beside the floor and the load average. Target: each command under 0.5 s on the development machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COMMANDS = {
    "python -c pass": ["-c", "pass"],
    "rlbmi --help": ["-m", "app", "--help"],
    "rlbmi run --help": ["-m", "app", "run", "--help"],
    "rlbmi scenarios": ["-m", "app", "scenarios"],
    "read an NPZ file": ["-c", "import sys; from app.recordings import load_recording; load_recording(sys.argv[1])"],
}
"""Each command's arguments after the interpreter (the NPZ file's path is appended to the last one's)."""
TARGET_SECS = 0.5


def _wall_secs(args: list[str]) -> float:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    start = time.perf_counter()
    subprocess.run([sys.executable, *args], check=True, stdout=subprocess.DEVNULL, cwd=ROOT, env=env)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=9, help="runs per command (default 9)")
    args = parser.parse_args()
    folder = tempfile.TemporaryDirectory()
    npz = Path(folder.name) / "session.npz"
    import numpy as np  # (the benchmark's own process: the commands' start-ups are measured in their own)

    rng = np.random.default_rng(0)
    np.savez(npz, states=rng.poisson(10.0, (40, 14)).astype(np.float64), targets=np.array(["A", "B"] * 20))
    COMMANDS["read an NPZ file"] = [*COMMANDS["read an NPZ file"], str(npz)]
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    _wall_secs(COMMANDS["rlbmi scenarios"])  # warm the file cache and the bytecode once
    for _ in range(args.runs):
        for name, command in COMMANDS.items():  # interleaved: a load spike hits every command alike
            times[name].append(_wall_secs(command))
    floor = statistics.median(times["python -c pass"])
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"command line start-up, median of {args.runs} runs (load average {load}; target < {TARGET_SECS} s)")
    for name, values in times.items():
        median = statistics.median(values)
        verdict = "" if name == "python -c pass" else ("  ok" if median < TARGET_SECS else "  OVER TARGET")
        print(f"  {name:<18} {median:6.3f} s  (+{median - floor:.3f} s over python -c pass){verdict}")


if __name__ == "__main__":
    main()
