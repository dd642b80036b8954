"""Latency of the live loop: from the arrival of the bin that closes a trial's window to the action pushed on LSL.

A simulated rig (``rlbmi stream --scenario paper-exp2``, in its own process as a real rig would be) publishes
1,000 trials on this machine's LSL; ``run_live`` decodes them in this process with the Rerun recording on (saved to
a file: the analysis frames and the views are computed and logged in the observer process) and the metrics table.
The latency of a trial is ``pushed - completed_at``: ``completed_at`` is the LSL clock read by the inlet's reader
thread right after it pulled the closing bin, ``pushed`` right after ``push_sample`` of the action returned; in
between: the queue to the decode thread, the state over the window, the decoder's Q values and action (eq. (3)),
the push. The floor beside it, measured in the same run: the decoder's ``decide`` plus the same ``push_sample``
on the same states in a tight loop (no threads, no queue, no recording). The observer draws a trial's heavy frame
(Q images, projection) only when no later trial is already waiting, so at high speeds fewer trials get one (the
series and the table get every trial): at --speed 100 on this machine about half did, at 1000 a few.

    python benchmarks/live_latency.py [--trials 1000] [--speed 1000] [--frame-every 1] [--grid-size 128]
                                      [--no-recording]

Target (issue 17): p99 under 5 ms here. LSL stays on this machine (an lsl_api.cfg written here, its own
SessionID). Note the load average printed beside the figures: the machine is shared.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

from app.live.config import write_machine_config  # noqa: E402

_FOLDER = Path(tempfile.mkdtemp(prefix="rlbmi-live-latency-"))
os.environ["LSLAPICFG"] = str(write_machine_config(_FOLDER / "lsl_api.cfg", session_id=f"bench-{uuid.uuid4().hex}"))

import numpy as np  # noqa: E402

from app.experiment.loop import make_decoder  # noqa: E402
from app.experiment.replay import decide  # noqa: E402
from app.live.lsl import local_clock, marker_outlet  # noqa: E402
from app.live.session import LiveConfig, latency_summary, live_scenario, run_live  # noqa: E402
from app.runs.options import RunOptions  # noqa: E402


def floor_secs(states: np.ndarray, targets: np.ndarray, config: LiveConfig) -> list[float]:
    """decide + push_sample per state, learning as the loop does, with nothing else running."""
    labels = ("A", "B")
    decoder = make_decoder(live_scenario(config, labels), config.seed, 2)
    outlet = marker_outlet(f"floor-{uuid.uuid4().hex[:8]}", source_id="floor")
    out = []
    for state, target in zip(states, targets, strict=True):
        start = local_clock()
        _, action = decide(decoder, state)
        outlet.push_sample([f"action {labels[action]}"])
        out.append(local_clock() - start)
        decoder.update(state, action, 1.0 if action == target else -1.0)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument("--speed", type=float, default=1000.0, help="the rig's clock speed")
    parser.add_argument("--frame-every", type=int, default=1, help="analysis frames every K trials")
    parser.add_argument("--grid-size", type=int, default=128)
    parser.add_argument("--no-recording", action="store_true", help="no Rerun recording (for comparison)")
    args = parser.parse_args()

    tag = uuid.uuid4().hex[:8]
    config = LiveConfig(
        neural=f"bench-neural-{tag}",
        markers=f"bench-markers-{tag}",
        actions_out=f"bench-actions-{tag}",
        trials=args.trials,
        connect_secs=120.0,
    )
    rrd = _FOLDER / "live.rrd"
    options = RunOptions(
        headless=True,
        save=None if args.no_recording else rrd,
        metrics=_FOLDER / "live.csv",
        grid_size=args.grid_size,
        frame_every=args.frame_every,
    )
    rig = subprocess.Popen(
        [
            sys.executable, "-m", "app", "stream", "--scenario", "paper-exp2", "--trials", str(args.trials),
            "--speed", str(args.speed), "--neural", config.neural, "--markers", config.markers,
            "--actions", config.actions_out, "--wait-secs", "120",
        ],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    started = time.perf_counter()
    try:
        live = run_live(config, options, log=lambda _: None)
    finally:
        rig.wait(timeout=120)
    wall = time.perf_counter() - started
    states = np.stack([t.state for t in live.session.trials])
    targets = np.array([t.target for t in live.session.trials])
    floor = floor_secs(states, targets, config)
    load = os.getloadavg()
    recording = "off" if args.no_recording else f"on (saved to {rrd}, frames every {args.frame_every})"
    print(f"live loop over LSL, {len(live.session.trials)} trials at {args.speed:g}x, Rerun recording {recording}")
    print(f"  window closed -> action pushed: {latency_summary(live.latencies_secs)}")
    print(f"  floor (decide + push, tight loop): {latency_summary(floor)}")
    print(f"  skipped trials: {len(live.skipped)}; session wall time {wall:.1f} s")
    print(f"  load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 shared cores); target p99 < 5 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
