"""``hil demo`` as a new user meets it: how to open the recording, headless or not; the exit
code of Ctrl-C while the web viewer serves the finished run; no python-can noise on stderr."""

from __future__ import annotations

import logging
import os
import select
import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest

from drivers.bus import SOCKETCAND_PARTIAL_READ_FILTER, open_bus
from drivers.transports.socketcand_hub import SocketcandHub
from hil.cli import EXIT_INTERRUPTED, main

ROOT = Path(__file__).resolve().parents[1]


def _demo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
          display: str | None) -> str:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if display is not None:
        monkeypatch.setenv("DISPLAY", display)
    rrd = tmp_path / "my demo.rrd"
    assert main(["demo", "--lockstep", "--duration", "0.2", "--rrd", str(rrd)]) == 0
    assert rrd.is_file()
    return capsys.readouterr().out


def test_headless_demo_names_the_web_viewer_on_localhost(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _demo(tmp_path, monkeypatch, capsys, display=None)
    last = out.strip().splitlines()[-1]
    assert last.startswith("no display here: serve it to a browser with: ")
    assert "--serve-web --bind 127.0.0.1 " in last
    assert f"'{tmp_path / 'my demo.rrd'}'" in last  # quoted: it can be pasted as is
    assert "open it with" not in out


def test_demo_with_a_display_names_the_native_viewer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _demo(tmp_path, monkeypatch, capsys, display=":0")
    last = out.strip().splitlines()[-1]
    assert last.startswith("open it with: ") and last.endswith(f"'{tmp_path / 'my demo.rrd'}'")
    assert "--serve-web" not in last


def _line(proc: subprocess.Popen[str], prefix: str, timeout_s: float) -> str:
    """The first stdout line starting with ``prefix`` (bounded wait)."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    os.set_blocking(fd, False)
    buf = ""
    while True:
        for line in buf.splitlines(keepends=True):
            if line.endswith("\n") and line.startswith(prefix):
                return line
        ready, _, _ = select.select([fd], [], [], timeout_s)
        assert ready, f"no {prefix!r} line within {timeout_s} s; got {buf!r}"
        chunk = os.read(fd, 65536).decode()
        assert chunk, f"the demo ended before printing {prefix!r}: {buf!r}"
        buf += chunk


def test_ctrl_c_while_serving_the_finished_run_exits_130(tmp_path: Path) -> None:
    """``hil demo --serve-web``: after the run it keeps serving; Ctrl-C then exits 130."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "demo", "--lockstep", "--duration", "0.2", "--serve-web"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        line = _line(proc, "web viewer still serving the run at http://127.0.0.1:", 60.0)
        assert "press Ctrl-C to stop" in line
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == EXIT_INTERRUPTED
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def test_socketcand_partial_reads_are_not_warned_and_no_frame_is_lost(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A burst much larger than python-can's 1024-byte read: every read but the last ends
    inside a frame. python-can warns each time (the filter counts what it dropped); nothing
    reaches the log, and every frame arrives intact, in order."""
    hub = SocketcandHub(host="127.0.0.1", port=0, channel="vcan0")
    client = None
    try:
        host, port = hub.address
        client = open_bus("socketcand", "vcan0", host=host, port=port)
        drive = hub.local_bus()
        before = SOCKETCAND_PARTIAL_READ_FILTER.dropped
        sent = [can.Message(arbitration_id=0x031, data=[i % 256, 1, 2, 3, 4, 5, 6, 7],
                            is_extended_id=False) for i in range(300)]
        with caplog.at_level(logging.DEBUG, logger="can"):
            for msg in sent:
                drive.send(msg)
            got = []
            while len(got) < len(sent):
                msg = client.recv(timeout=10.0)
                assert msg is not None, f"only {len(got)} of {len(sent)} frames arrived"
                got.append(msg)
        assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent]
        assert SOCKETCAND_PARTIAL_READ_FILTER.dropped > before  # the case did happen ...
        assert not [r for r in caplog.records if "incomplete" in r.getMessage().lower()]
        drive.shutdown()
    finally:
        if client is not None:
            client.shutdown()
        hub.close()
