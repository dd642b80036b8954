"""Headless Chromium driven over its DevTools protocol (a websocket): the web viewer opened in a light or a dark
colour scheme, shot at 1920x1080, and asked what it rendered.

Chromium's own ``--screenshot`` shoots before the web viewer's WebAssembly has loaded, so the page is opened over
the protocol, given time, then shot (``Page.captureScreenshot``). ``prefers-color-scheme`` is emulated with
``Emulation.setEmulatedMedia``, which is what a browser set to a light or dark theme reports to the page.
"""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-breakpad",
    "--disable-crash-reporter",
    "--window-size=1920,1080",
)


def chromium_binary() -> str | None:
    """The Chromium on PATH (Debian's ``chromium``), or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Browser:
    """One headless Chromium with one page, driven over the DevTools protocol; ``close`` ends it by its pid."""

    def __init__(self, *, binary: str | None = None, start_secs: float = 30.0) -> None:
        import websocket  # websocket-client (the dev extra); imported here so that a missing one skips, not errors

        self._timeout = websocket.WebSocketTimeoutException
        binary = binary or chromium_binary()
        if binary is None:
            raise RuntimeError("no Chromium on PATH (apt-get install chromium)")
        self._profile = tempfile.mkdtemp(prefix="rlbmi-chromium-")
        port = _free_port()
        profile, debugging = f"--user-data-dir={self._profile}", f"--remote-debugging-port={port}"
        self.process = subprocess.Popen(
            [binary, *CHROMIUM_FLAGS, profile, debugging, "about:blank"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        self._ids = itertools.count(1)
        deadline = time.monotonic() + start_secs
        page = None
        while page is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as answer:
                    page = next((t for t in json.load(answer) if t.get("type") == "page"), None)
            except OSError:
                pass
            if page is None:
                if self.process.poll() is not None or time.monotonic() > deadline:
                    self.close()
                    raise RuntimeError(f"Chromium did not open its DevTools port within {start_secs:g} s")
                time.sleep(0.3)
        # No domain is enabled: the web viewer logs every shader it compiles, and a flood of console events
        # starved the answers on a loaded machine. Commands are answered without it.
        self._ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=5, suppress_origin=True)
        self.call("Emulation.setDeviceMetricsOverride", width=1920, height=1080, deviceScaleFactor=1, mobile=False)

    def call(self, method: str, *, timeout_secs: float = 120.0, **params: Any) -> dict[str, Any]:
        """Send one DevTools command and wait for its answer; ``TimeoutError`` after ``timeout_secs``."""
        ident = next(self._ids)
        self._ws.send(json.dumps({"id": ident, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_secs
        while time.monotonic() < deadline:
            try:
                message = json.loads(self._ws.recv())
            except self._timeout:
                continue
            if message.get("id") == ident:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error'].get('message')}")
                return message.get("result", {})
        raise TimeoutError(f"Chromium did not answer {method} within {timeout_secs:g} s")

    def color_scheme(self, scheme: str) -> None:
        """What the page's ``prefers-color-scheme`` media query answers: "light" or "dark"."""
        self.call("Emulation.setEmulatedMedia", media="", features=[{"name": "prefers-color-scheme", "value": scheme}])

    def open(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-serialisable results only)."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def screenshot(self, path: str | Path) -> Path:
        """The page as a PNG, 1920x1080."""
        data = self.call("Page.captureScreenshot", format="png")["data"]
        Path(path).write_bytes(base64.b64decode(data))
        return Path(path)

    def close(self) -> None:
        """End Chromium: its whole process group (it was started in a session of its own), by its id."""
        with contextlib.suppress(Exception):
            self._ws.close()
        for signum in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, signum)
            try:
                self.process.wait(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


CANVAS_PROBE = """(() => {
  const c = document.querySelector('canvas');
  return {canvas: c ? [c.width, c.height] : null, scheme: matchMedia('(prefers-color-scheme: dark)').matches ? 'dark'
    : 'light', text: document.body ? document.body.innerText.slice(0, 400) : ''};
})()"""
"""What the page holds: its canvas's size (the web viewer draws into one), the colour scheme it sees, its text."""
