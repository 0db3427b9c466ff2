"""``python -m firmware_sim`` / ``hil emulate``: options, ENDPOINT line, clean signal exit."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from drivers.client import DriveClient
from drivers.protocol import (
    DriveState,
    Feedback,
    FeedbackFlags,
    Message,
    Setpoint,
    Status,
    decode,
)
from firmware_sim.cli import main, parse_endpoint
from hil.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]


def _close_host(bus: can.BusABC) -> None:
    """Shut a pty host down; its closing "C" fails once the emulator closed the pty."""
    with contextlib.suppress(can.CanError, OSError):
        bus.shutdown()


@pytest.mark.parametrize("argv", [
    ["--node", "16"], ["--n", "0"], ["--period-s", "0"], ["--watchdog-periods", "0"],
    ["--tf-num", "1"], ["--pace", "fast"], ["--drop-rate", "2"], ["--bus-off", "3:1"],
    ["--encoder-jump-limit-counts", "0"], ["--monitor-port", "70000"],
])
def test_bad_options_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--transport", "virtual", *argv]) == 2
    assert "ENDPOINT" not in capsys.readouterr().out


def test_hil_emulate_is_the_same_command(capsys: pytest.CaptureFixture[str]) -> None:
    args = build_parser().parse_args(
        ["emulate", "--transport", "virtual", "-c", "cli-test", "--pace", "lockstep",
         "--idle-period-s", "0.0001", "--duration", "0.02"])
    assert args.func(args) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "ENDPOINT virtual cli-test"
    report = json.loads(out[-1].removeprefix("COUNTERS "))
    assert report["periods"] == 11 and report["state"] == DriveState.DISABLED


def test_socketcand_endpoint_serves_python_can_and_sigterm_turns_torque_off() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "--transport", "socketcand", "--pace", "lockstep",
         "--lockstep-timeout-s", "5", "--no-friction"],
        stdout=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None
        where = parse_endpoint(proc.stdout.readline())
        assert (where.interface, where.host, where.channel) == ("socketcand", "127.0.0.1",
                                                                "vcan0")
        bus = can.Bus(interface="socketcand", channel=where.channel, tcp_tune=True,
                      **where.options)
        try:
            client = DriveClient(bus, 1)
            client.wait_heartbeat(timeout_s=10.0)
            client.enable(timeout_s=10.0)
            fb = client.recv_feedback(timeout_s=10.0)
            for _ in range(20):
                client.send_setpoint(fb.seq, [1.0, 1.0, 1.0])
                prev, fb = fb.seq, client.recv_feedback(timeout_s=10.0)
                assert fb.applied_seq == prev
            proc.send_signal(signal.SIGTERM)
            last: Status | None = None
            while True:  # the emulator's last word on the bus is a torque-off Status
                frame = bus.recv(10.0)
                assert frame is not None, "no torque-off Status before the emulator exited"
                msg = decode(frame)[1]
                if isinstance(msg, Status):
                    last = msg
                    if msg.state == DriveState.DISABLED:
                        break
            assert last is not None and last.reply_opcode == 0
        finally:
            bus.shutdown()
        rest = proc.stdout.read()
        assert proc.wait(timeout=10.0) == 0
        report = json.loads(rest.strip().splitlines()[-1].removeprefix("COUNTERS "))
        assert report["firmware"]["applied"] == 20 and report["firmware"]["misses"] == 0
        assert report["state"] == DriveState.DISABLED
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_realtime_pty_process_sigint_torque_off_exit_0() -> None:
    """Real-time pacing over the pty adapter; Ctrl-C while enabled: torque-off Status, exit 0.

    Nothing here depends on timing: the host only checks the state machine and the exit path.
    """
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "--transport", "pty", "--pace", "realtime",
         "--watchdog-periods", "255"],
        stdout=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None
        where = parse_endpoint(proc.stdout.readline())
        assert where.interface == "slcan" and where.channel.startswith("/dev/")
        bus = can.Bus(interface="slcan", channel=where.channel, **where.options)
        try:
            client = DriveClient(bus, 1)
            client.wait_heartbeat(timeout_s=10.0)
            client.enable(timeout_s=10.0)
            for _ in range(50):
                fb = client.recv_feedback(timeout_s=10.0)
                client.send_setpoint(fb.seq, [0.0, 0.0, 0.0])
            proc.send_signal(signal.SIGINT)
            states = []
            while not states or states[-1] != DriveState.DISABLED:
                frame = bus.recv(10.0)
                assert frame is not None, "no torque-off Status before the emulator exited"
                msg = decode(frame)[1]
                if isinstance(msg, Status):
                    states.append(msg.state)
        finally:
            _close_host(bus)
        rest = proc.stdout.read()
        assert proc.wait(timeout=10.0) == 0
        report = json.loads(rest.strip().splitlines()[-1].removeprefix("COUNTERS "))
        assert report["firmware"]["expected"] == (report["firmware"]["applied"]
                                                  + report["firmware"]["misses"])
        assert report["state"] == DriveState.DISABLED
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_hil_emulate_monitor_line_follows_the_endpoint_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    args = build_parser().parse_args(
        ["emulate", "--transport", "virtual", "-c", "cli-monitor", "--pace", "lockstep",
         "--idle-period-s", "0.0001", "--duration", "0.01", "--monitor"])
    assert args.func(args) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "ENDPOINT virtual cli-monitor"
    watch = parse_endpoint(out[1], "MONITOR")
    assert (watch.interface, watch.host, watch.channel) == ("socketcand", "127.0.0.1", "vcan0")
    assert watch.port is not None and 0 < watch.port < 65536
    assert out[-1].startswith("COUNTERS ")


def test_pty_run_watched_through_the_monitor() -> None:
    """``--monitor``: a python-can socketcand client sees both directions of a pty run.

    The controller drives the emulator over the slcan pty; the watcher attached to the
    MONITOR endpoint (reading all along, as ``can.logger`` does) must see the drive's Feedback
    frames, the host's Setpoint frames and the final torque-off Status, which the host on the
    pty receives too (the endpoint drains before closing). Every wait is bounded.
    """
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "--transport", "pty", "--pace", "lockstep",
         "--lockstep-timeout-s", "5", "--no-friction", "--monitor"],
        stdout=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.split()[:2] == ["ENDPOINT", "slcan"]
        second = proc.stdout.readline()
        assert second.split()[:3] == ["MONITOR", "socketcand", "127.0.0.1"]
        watch = parse_endpoint(second, "MONITOR")
        assert watch.channel == "vcan0"
        watcher = can.Bus(interface="socketcand", channel=watch.channel, tcp_tune=True,
                          **watch.options)
        seen: list[Message] = []
        torque_off_seen = threading.Event()
        attached = threading.Event()  # the hub holds a new client's frames for a grace period

        def watch() -> None:
            deadline = time.monotonic() + 60.0
            enabled_once = False
            while not torque_off_seen.is_set() and time.monotonic() < deadline:
                frame = watcher.recv(0.5)
                if frame is None:
                    continue
                msg = decode(frame)[1]
                seen.append(msg)
                attached.set()
                if isinstance(msg, Feedback) and msg.flags & FeedbackFlags.ENABLED:
                    enabled_once = True  # the boot Status is DISABLED too: not that one
                elif (enabled_once and isinstance(msg, Status)
                      and msg.state == DriveState.DISABLED and msg.reply_opcode == 0):
                    torque_off_seen.set()

        reader = threading.Thread(target=watch, daemon=True)
        reader.start()
        # the idle drive sends Feedback every period: the watcher is live once it sees one
        assert attached.wait(10.0), "the watcher saw nothing from the idle drive"
        where = parse_endpoint(first)
        bus = can.Bus(interface="slcan", channel=where.channel, **where.options)
        try:
            client = DriveClient(bus, 1)
            client.wait_heartbeat(timeout_s=10.0)
            client.enable(timeout_s=10.0)
            fb = client.recv_feedback(timeout_s=10.0)
            host_feedback, host_setpoints = [fb], []
            for k in range(20):
                client.send_setpoint(fb.seq, [0.001 * k] * 3)
                host_setpoints.append((fb.seq, k))  # u_1 = k mN·m
                fb = client.recv_feedback(timeout_s=10.0)
                host_feedback.append(fb)
            proc.send_signal(signal.SIGTERM)
            while True:  # the host on the pty still gets the torque-off Status
                frame = bus.recv(10.0)
                assert frame is not None, "no torque-off Status on the pty"
                msg = decode(frame)[1]
                if isinstance(msg, Status) and msg.state == DriveState.DISABLED:
                    break
            reader.join(30.0)
            assert torque_off_seen.is_set(), "the watcher did not see the final Status"
        finally:
            _close_host(bus)
            torque_off_seen.set()
            reader.join(5.0)
            watcher.shutdown()
        watched_feedback = [m for m in seen if isinstance(m, Feedback)]
        watched_setpoints = [(m.seq, m.torques_mnm[0]) for m in seen if isinstance(m, Setpoint)]
        assert all(fb in watched_feedback for fb in host_feedback)
        assert watched_setpoints == host_setpoints
        rest = proc.stdout.read()
        assert proc.wait(timeout=10.0) == 0
        report = json.loads(rest.strip().splitlines()[-1].removeprefix("COUNTERS "))
        assert report["firmware"]["applied"] == 20 and report["firmware"]["misses"] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
