"""``python -m firmware_sim`` / ``hil emulate``: options, ENDPOINT line, clean signal exit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest

from drivers.client import DriveClient
from drivers.protocol import DriveState, Status, decode
from firmware_sim.__main__ import main
from hil.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("argv", [
    ["--node", "16"], ["--n", "0"], ["--period-s", "0"], ["--watchdog-periods", "0"],
    ["--tf-num", "1"], ["--pace", "fast"], ["--drop-rate", "2"], ["--bus-off", "3:1"],
])
def test_bad_options_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--transport", "virtual", *argv]) == 2
    assert "ENDPOINT" not in capsys.readouterr().out


def test_hil_emulate_is_the_same_command(capsys: pytest.CaptureFixture[str]) -> None:
    args = build_parser().parse_args(
        ["emulate", "--transport", "virtual", "-c", "cli-test", "--pace", "lockstep",
         "--idle-period-s", "0.0001", "--duration", "0.02", "--linger-s", "0"])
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
        kind, host, port, channel = proc.stdout.readline().split()[1:]
        assert (kind, host, channel) == ("socketcand", "127.0.0.1", "vcan0")
        bus = can.Bus(interface="socketcand", host=host, port=int(port), channel=channel,
                      tcp_tune=True)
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
        kind, channel = proc.stdout.readline().split()[1:]
        assert kind == "slcan" and channel.startswith("/dev/")
        bus = can.Bus(interface="slcan", channel=channel, sleep_after_open=0)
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
            bus.shutdown()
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
