"""The served web viewer, in a real browser: headless Chromium renders the run's blueprint.

A recording of a synthetic run is streamed to :class:`hil.telemetry.WebViewerSink`
(bound to 127.0.0.1). Headless Chromium (Debian's ``chromium``) opens the URL with a
DevTools port; the test captures screenshots over the DevTools protocol until the
viewer has drawn the blueprint, bounded by a deadline (the first render with software
WebGL takes tens of seconds, DESIGN.md section 6).

What "rendered the blueprint" means here, so that a blank, loading or error page fails:
the series colours fixed in :data:`hil.telemetry.blueprint.SERIES_STYLES` must appear
as plot lines (hundreds of pixels) in the places the blueprint puts their views —
position top left, tracking error top right, reply latency in the timing row. The
same check is first run on Chromium's own error page and must fail there.
The last screenshot is kept as ``tests/artifacts/web_viewer.png``.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from hil.telemetry import Telemetry, WebViewerSink, paths
from hil.telemetry.blueprint import SERIES_STYLES
from hil.telemetry.sinks import free_local_port

CHROMIUM = "/usr/bin/chromium"
ARTIFACT = Path(__file__).parent / "artifacts" / "web_viewer.png"
RENDER_DEADLINE_S = 120.0
PERIOD_S = 0.002

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--window-size=1600,1000",
    "--remote-debugging-address=127.0.0.1",
    "--remote-debugging-port=0",
)


def _chromium() -> str | None:
    if os.access(CHROMIUM, os.X_OK):
        return CHROMIUM
    return shutil.which("chromium")


class DevTools:
    """A minimal Chrome DevTools Protocol client over one WebSocket (RFC 6455, text frames)."""

    def __init__(self, ws_url: str, timeout_s: float) -> None:
        assert ws_url.startswith("ws://127.0.0.1:"), ws_url
        hostport, path = ws_url[len("ws://") :].split("/", 1)
        host, port = hostport.split(":")
        self._sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self._sock.sendall(
            (
                f"GET /{path} HTTP/1.1\r\nHost: {hostport}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            data = self._sock.recv(4096)
            if not data:
                raise ConnectionError("DevTools closed the handshake")
            head += data
        status, _, self._buf = head.partition(b"\r\n\r\n")
        assert b" 101 " in status.split(b"\r\n")[0], status
        self._id = 0

    def _exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            data = self._sock.recv(1 << 20)
            if not data:
                raise ConnectionError("DevTools closed the socket")
            self._buf += data
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _frame(self) -> tuple[int, bytes]:
        message = b""
        while True:
            b0, b1 = self._exact(2)
            length = b1 & 0x7F
            if length == 126:
                length = struct.unpack(">H", self._exact(2))[0]
            elif length == 127:
                length = struct.unpack(">Q", self._exact(8))[0]
            mask = self._exact(4) if b1 & 0x80 else b""
            data = self._exact(length)
            if mask:
                data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
            message += data
            if b0 & 0x80:
                return b0 & 0x0F, message

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        payload = json.dumps({"id": self._id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(payload)
        if n < 126:
            header = bytes([0x81, 0x80 | n])
        elif n < 1 << 16:
            header = bytes([0x81, 0x80 | 126]) + struct.pack(">H", n)
        else:
            header = bytes([0x81, 0x80 | 127]) + struct.pack(">Q", n)
        masked = bytes(c ^ mask[i % 4] for i, c in enumerate(payload))
        self._sock.sendall(header + mask + masked)
        while True:
            opcode, data = self._frame()
            if opcode != 1:
                continue
            reply = json.loads(data)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                result: dict[str, Any] = reply["result"]
                return result

    def screenshot(self) -> tuple[bytes, npt.NDArray[np.uint8]]:
        from PIL import Image

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.uint8)
        return png, rgb

    def close(self) -> None:
        self._sock.close()


@dataclass(frozen=True)
class Expectation:
    """A series colour that must be drawn inside a region (fractions of width/height)."""

    path: str
    x: tuple[float, float]
    y: tuple[float, float]


# Where servo_blueprint() puts these views (rows 3:3:3:2 below the top bar; the
# first and third rows split 3:2 left/right).
EXPECTED = (
    Expectation(paths.SERVO_POSITION, x=(0.0, 0.62), y=(0.0, 0.40)),
    Expectation(paths.SERVO_ERROR, x=(0.55, 1.0), y=(0.0, 0.40)),
    Expectation(paths.TIMING_REPLY_LATENCY_US, x=(0.0, 0.62), y=(0.40, 0.85)),
)
MIN_LINE_PIXELS = 150
MIN_INSIDE_FRACTION = 0.7
COLOUR_TOLERANCE = 24


def _colour_pixels(rgb: npt.NDArray[np.uint8], path: str) -> int:
    colour = np.array(SERIES_STYLES[path].color, dtype=np.int16)
    return int((np.abs(rgb.astype(np.int16) - colour).max(axis=2) <= COLOUR_TOLERANCE).sum())


def blueprint_problems(rgb: npt.NDArray[np.uint8]) -> list[str]:
    """Why this screenshot is *not* the rendered blueprint (empty list: it is)."""
    height, width, _ = rgb.shape
    problems: list[str] = []
    packed = (rgb[::2, ::2].astype(np.int32) << np.array([16, 8, 0], dtype=np.int32)).sum(axis=2)
    if len(np.unique(packed)) < 64:
        problems.append("page is (nearly) uniform")
    img = rgb.astype(np.int16)
    for exp in EXPECTED:
        colour = np.array(SERIES_STYLES[exp.path].color, dtype=np.int16)
        ys, xs = np.nonzero(np.abs(img - colour).max(axis=2) <= COLOUR_TOLERANCE)
        if len(xs) < MIN_LINE_PIXELS:
            problems.append(f"{exp.path}: {len(xs)} pixels of its colour")
            continue
        inside = (
            (xs >= exp.x[0] * width)
            & (xs <= exp.x[1] * width)
            & (ys >= exp.y[0] * height)
            & (ys <= exp.y[1] * height)
        )
        if inside.mean() < MIN_INSIDE_FRACTION:
            problems.append(f"{exp.path}: only {inside.mean():.0%} of its line in its view")
    return problems


def _record_demo_run(tel: Telemetry, num_periods: int) -> None:
    n = tel.n
    for i in range(num_periods):
        t = i * PERIOD_S
        ref = np.sin(2 * np.pi * 0.5 * t)
        pos = np.sin(2 * np.pi * 0.5 * (t - 0.05))
        row = {
            paths.SERVO_REFERENCE: ref,
            paths.SERVO_POSITION: pos,
            paths.SERVO_ERROR: pos - ref,
            **{paths.torque_path(j): 0.1 * np.cos(3 * t + j) for j in range(1, n + 1)},
            **{paths.theta_path(k): 1.0 - np.exp(-t * (k + 1)) for k in range(3)},
            paths.ADAPTIVE_TRACE_P: 10.0 * np.exp(-t),
            paths.TIMING_REPLY_LATENCY_US: 120.0 + 60.0 * np.sin(7 * t),
            paths.TIMING_SLACK_US: 1500.0 - 40.0 * np.sin(5 * t),
            paths.TIMING_MISS: float(i % 997 == 0),
            paths.DRIVE_CONSECUTIVE_MISSES: 0.0,
        }
        tel.record(i, t, row)
    tel.log_event(1000, 1000 * PERIOD_S, "overrun: deadline missed", "WARN")


def _listening_addresses(port: int) -> set[str]:
    """Local addresses with a TCP socket in LISTEN state on ``port`` (Linux /proc)."""
    found: set[str] = set()
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr_hex, port_hex = local.split(":")
            if state == "0A" and int(port_hex, 16) == port and len(addr_hex) == width:
                if width == 8:
                    found.add(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr_hex)[::-1]))
                else:
                    found.add(addr_hex)
    return found


def _serve(*, blueprint: bool) -> tuple[WebViewerSink, Telemetry]:
    sink = WebViewerSink()
    tel = Telemetry(
        sink,
        recording_name="web-viewer-test",
        # the viewer remembers a blueprint per application id: keep the control apart
        application_id="hil" if blueprint else "hil-test-no-blueprint",
        n=3,
        period_s=PERIOD_S,
        config={"plant": {"preset": "DMB1045"}, "control": {"n": 3}},
        blueprint=blueprint,
    )
    _record_demo_run(tel, 3000)
    assert tel.close().rows_written == 3000
    return sink, tel


@pytest.fixture(scope="module")
def served_run() -> Any:
    sink, tel = _serve(blueprint=True)
    try:
        yield sink
    finally:
        tel.close()
        sink.shutdown()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/tcp")
def test_web_viewer_listens_on_localhost_only(served_run: WebViewerSink) -> None:
    assert served_run.running
    assert served_run.url.startswith(f"http://127.0.0.1:{served_run.web_port}/?url=")
    for port in (served_run.grpc_port, served_run.web_port):
        assert _listening_addresses(port) == {"127.0.0.1"}, port


def test_blueprint_check_rejects_blank_and_error_pages() -> None:
    blank = np.full((800, 1200, 3), 13, dtype=np.uint8)
    assert "page is (nearly) uniform" in blueprint_problems(blank)
    noise = np.random.default_rng(0).integers(0, 256, (800, 1200, 3), dtype=np.uint8)
    assert blueprint_problems(noise)  # colourful, but not lines in the right places


def _devtools_port(user_data_dir: Path, proc: subprocess.Popen[bytes], deadline: float) -> int:
    marker = user_data_dir / "DevToolsActivePort"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"chromium exited with {proc.returncode} while starting")
        try:
            return int(marker.read_text().splitlines()[0])
        except (OSError, ValueError, IndexError):
            time.sleep(0.1)
    raise AssertionError("chromium did not open its DevTools port in time")


def _page_websocket(port: int, deadline: float) -> str:
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages:
                url: str = pages[0]["webSocketDebuggerUrl"]
                return url
        except OSError:
            pass
        time.sleep(0.1)
    raise AssertionError("no page target in chromium")


def _screenshot_when_attached(
    devtools: DevTools, deadline: float
) -> tuple[bytes, npt.NDArray[np.uint8]]:
    """Screenshot, retrying while a navigation swaps the page (bounded by ``deadline``)."""
    while True:
        try:
            return devtools.screenshot()
        except RuntimeError as err:
            if "Not attached" not in str(err) or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@pytest.mark.skipif(_chromium() is None, reason="chromium is not installed (CI installs Debian's)")
def test_headless_chromium_renders_the_run_blueprint(
    served_run: WebViewerSink, tmp_path: Path
) -> None:
    chromium = _chromium()
    assert chromium is not None
    user_data_dir = tmp_path / "chromium-profile"
    user_data_dir.mkdir()
    closed_port = free_local_port()  # nothing listens there: Chromium shows its error page
    proc = subprocess.Popen(
        [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={user_data_dir}", "about:blank"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + RENDER_DEADLINE_S
    devtools: DevTools | None = None
    last_png: bytes | None = None
    try:
        port = _devtools_port(user_data_dir, proc, deadline)
        devtools = DevTools(_page_websocket(port, deadline), timeout_s=30.0)
        devtools.call("Page.enable")

        # Negative control: Chromium's error page must not pass the check.
        devtools.call("Page.navigate", url=f"http://127.0.0.1:{closed_port}/")
        _, error_page = _screenshot_when_attached(devtools, deadline)
        assert blueprint_problems(error_page), "the check passed on Chromium's error page"

        devtools.call("Page.navigate", url=served_run.url)
        problems = ["no screenshot taken"]
        while time.monotonic() < deadline:
            last_png, rgb = _screenshot_when_attached(devtools, deadline)
            problems = blueprint_problems(rgb)
            if not problems:
                break
            time.sleep(1.0)
        assert not problems, f"web viewer did not render the blueprint: {problems}"

        # Control: the same run without the blueprint (viewer's auto layout) must fail the
        # check once its plots are drawn, so the check sees the layout, not just data.
        bare_sink, bare_tel = _serve(blueprint=False)
        try:
            devtools.call("Page.navigate", url=bare_sink.url)
            drawn = False
            while time.monotonic() < deadline and not drawn:
                time.sleep(1.0)
                _, rgb = _screenshot_when_attached(devtools, deadline)
                drawn = any(_colour_pixels(rgb, e.path) >= MIN_LINE_PIXELS for e in EXPECTED)
            assert drawn, "the run without blueprint was never drawn"
            assert blueprint_problems(rgb), "the check passed without the blueprint"
        finally:
            bare_tel.close()
            bare_sink.shutdown()
    finally:
        if last_png is not None:
            ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
            ARTIFACT.write_bytes(last_png)
        if devtools is not None:
            devtools.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
