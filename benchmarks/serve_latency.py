"""How far a live viewer falls behind a run: the bytes the gRPC stream carries per trial (against the saved file) and
the lag of a headless native viewer fed that stream, at the end of the run.

    python benchmarks/serve_latency.py [--scenario paper-exp2] [--frame-every K] [--grid-size N]

The run (``rlbmi run --connect ... --save ...``) streams to a headless native viewer (``ViewerClient.spawn``)
through a TCP relay that counts the bytes, and saves the same recording to a file. Printed: trials, run time,
bytes per trial on the stream and in the file, the viewer's newest trial when the run ended and how long after
the run's end the viewer held the last trial (its latency at the end), and the viewer's own frame time
(``capture_profile_trace`` is not needed: the lag is read from the viewer's state). The native viewer here renders
with lavapipe (Vulkan on the CPU), as the web viewer renders with SwiftShader in headless Chromium: a lag that
grows with the heavy frames on the stream and vanishes without them is the rendering's, not the network's.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Relay:
    """A TCP relay from a local port to the viewer's, counting the bytes sent towards the viewer."""

    def __init__(self, target_port: int) -> None:
        self.port, self.target_port, self.bytes_up = free_port(), target_port, 0
        self._server = socket.create_server(("127.0.0.1", self.port))
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            client, _ = self._server.accept()
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            threading.Thread(target=self._pipe, args=(client, upstream, True), daemon=True).start()
            threading.Thread(target=self._pipe, args=(upstream, client, False), daemon=True).start()

    def _pipe(self, source: socket.socket, sink: socket.socket, up: bool) -> None:
        try:
            while data := source.recv(1 << 16):
                if up:
                    self.bytes_up += len(data)
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for s in (source, sink):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)


def newest_trial(viewer) -> int | None:
    for recording in viewer.get_state().recordings:
        for timeline in recording.timelines:
            if timeline.name == "trial" and timeline.end is not None:
                return int(timeline.end)
    return None


def web(args: argparse.Namespace) -> None:
    """The same run streamed to a ``rerun --serve-web`` server (what ``--serve`` starts) and shown in headless
    Chromium (software WebGL): shots of the page after the run, whose top bar says the viewer's latency."""
    sys.path.insert(0, str(ROOT / "tests"))
    from browser import Browser

    from app.viz.recorder import rerun_binary, web_viewer_url

    grpc, port = free_port(), free_port()
    server = subprocess.Popen(
        [rerun_binary(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc), "--web-viewer-port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    shots = Path(args.shots)
    shots.mkdir(parents=True, exist_ok=True)
    try:
        time.sleep(3.0)
        with Browser() as browser:
            browser.color_scheme("light")
            browser.open(web_viewer_url("127.0.0.1", grpc_port=grpc, web_port=port))
            time.sleep(20.0)  # the app loads
            command = [sys.executable, "-m", "app", "run", "--scenario", args.scenario, "--seed", str(args.seed)]
            command += ["--connect", f"rerun+http://127.0.0.1:{grpc}/proxy", "--grid-size", str(args.grid_size)]
            command += ["--frame-every", str(args.frame_every)] if args.frame_every else []
            start = time.monotonic()
            subprocess.run(command, check=True, cwd=shots, env={**os.environ, "PYTHONPATH": str(ROOT)},
                           stdout=subprocess.DEVNULL)  # fmt: skip
            print(f"{args.scenario}: run {time.monotonic() - start:.1f} s, frame every {args.frame_every or 'auto'}")
            for k in range(3):
                shot = browser.screenshot(shots / f"serve-{args.frame_every or 'auto'}-{k}.png")
                print(f"  {shot} at {time.monotonic() - start:.0f} s after the run started (read its latency)")
                time.sleep(10.0)
    finally:
        os.killpg(server.pid, 15)
        server.wait(timeout=10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-exp2")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grid-size", type=int, default=128)
    parser.add_argument("--frame-every", type=int)
    parser.add_argument("--wait-secs", type=float, default=300.0, help="give the viewer this long to catch up")
    parser.add_argument("--web", action="store_true", help="headless Chromium's web viewer instead of the native")
    parser.add_argument("--shots", default="artifacts/serve", help="where --web saves its shots")
    args = parser.parse_args()
    if args.web:
        web(args)
        return

    from rerun.experimental import ViewerClient

    from app.viz.recorder import rerun_binary

    os.environ["PATH"] = os.pathsep.join([str(Path(rerun_binary()).parent), os.environ.get("PATH", "")])
    port = free_port()
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True)  # its gRPC server's port
    relay = Relay(port)
    folder = Path(tempfile.mkdtemp(prefix="rlbmi-serve-"))
    rrd, metrics = folder / "run.rrd", folder / "run.csv"
    command = [sys.executable, "-m", "app", "run", "--scenario", args.scenario, "--seed", str(args.seed)]
    command += ["--connect", f"rerun+http://127.0.0.1:{relay.port}/proxy", "--save", str(rrd)]
    command += ["--metrics", str(metrics), "--grid-size", str(args.grid_size)]
    if args.frame_every:
        command += ["--frame-every", str(args.frame_every)]
    try:
        start = time.monotonic()
        subprocess.run(command, check=True, cwd=folder, env={**os.environ, "PYTHONPATH": str(ROOT)},
                       stdout=subprocess.DEVNULL)  # fmt: skip
        run_secs = time.monotonic() - start
        n_trials = sum(1 for _ in metrics.open()) - 1
        at_end = newest_trial(viewer)
        deadline = time.monotonic() + args.wait_secs
        while (newest_trial(viewer) or 0) < n_trials and time.monotonic() < deadline:
            time.sleep(0.25)
        behind = time.monotonic() - start - run_secs
        caught = (newest_trial(viewer) or 0) >= n_trials
        print(f"{args.scenario} seed {args.seed}, grid {args.grid_size}, frame every {args.frame_every or 'auto'}")
        print(f"  trials: {n_trials}; run: {run_secs:.1f} s ({n_trials / run_secs:.1f} trials/s)")
        print(f"  stream to the viewer: {relay.bytes_up / n_trials / 1e3:.0f} KB/trial ({relay.bytes_up / 1e6:.1f} MB)")
        print(f"  saved file:           {rrd.stat().st_size / n_trials / 1e3:.0f} KB/trial")
        print(f"  viewer's newest trial when the run ended: {at_end}")
        print(f"  viewer latency at the end: {behind:.1f} s" + ("" if caught else " (not caught up: gave up)"))
    finally:
        viewer.quit()


if __name__ == "__main__":
    main()
