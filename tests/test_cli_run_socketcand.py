"""``hil run`` over socketcand: the server's address from --host/--port (or [bus] host/port),
no python-can CAN_CONFIG JSON; missing or bad addresses are one-line errors (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import EXIT_CONFIG, EXIT_OK, main
from hil.realtime.demo import DEMO_CONFIG, demo_config, emulator_process


def test_run_over_socketcand_with_host_and_port_flags(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    with emulator_process(demo_config(), transport="socketcand", pace="lockstep",
                          extra_args=("--idle-period-s", "0.002")) as emu:
        host, port = emu.options["host"], emu.options["port"]
        assert host == "127.0.0.1"
        code = main(["run", str(DEMO_CONFIG), "-i", "socketcand", "-c", emu.channel,
                     "--host", str(host), "--port", str(port), "--duration", "0.2",
                     "--no-telemetry", "--json"])
    out = capsys.readouterr()
    assert code == EXIT_OK, out.err
    doc = json.loads(out.out)
    assert doc["stop_reason"] == "completed" and doc["periods"] == 100
    assert "incomplete message" not in out.err.lower()


def test_run_over_socketcand_from_bus_keys(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The same from the configuration: [bus] interface, channel, host, port; no flags."""
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    with emulator_process(demo_config(), transport="socketcand", pace="lockstep",
                          extra_args=("--idle-period-s", "0.002")) as emu:
        text = DEMO_CONFIG.read_text()
        assert "[bus]\n" in text
        cfg = tmp_path / "socketcand.toml"
        cfg.write_text(text.replace("[bus]\n", "[bus]\ninterface = \"socketcand\"\n"
                                    f"channel = \"{emu.channel}\"\nhost = \"127.0.0.1\"\n"
                                    f"port = {emu.options['port']}\n", 1))
        code = main(["run", str(cfg), "--duration", "0.1", "--rrd", str(tmp_path / "r.rrd")])
    out = capsys.readouterr()
    assert code == EXIT_OK, out.err
    assert "run: completed after 50 periods" in out.out
    # no display here (DISPLAY unset): the headless way to look at the recording
    assert out.out.strip().splitlines()[-1].startswith(
        "no display here: serve it to a browser with: ")
    assert f"--serve-web --bind 127.0.0.1 {tmp_path / 'r.rrd'}" in out.out


def test_bus_host_for_another_interface_is_a_config_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(DEMO_CONFIG.read_text().replace(
        "[bus]\n", "[bus]\ninterface = \"socketcan\"\nhost = \"127.0.0.1\"\nport = 0\n", 1))
    assert main(["run", str(cfg), "--no-telemetry"]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert "bus.host: host/port name a socketcand server, not interface 'socketcan'" in err
    assert "bus.port: must be >= 1" in err  # every bad field at once


@pytest.mark.parametrize(("flags", "message"), [
    (["--host", "127.0.0.1"], "socketcand needs the server's host and port (--host/--port"),
    ([], "socketcand needs the server's host and port (--host/--port"),
    (["--host", "127.0.0.1", "--port", "70000"], "bus.port: must be 1..65535, got 70000"),
])
def test_socketcand_address_errors_exit_2(flags: list[str], message: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", str(DEMO_CONFIG), "-i", "socketcand", "-c", "vcan0", "--no-telemetry",
                 *flags])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert err.startswith("hil run: error: ") and message in err
    assert "Traceback" not in err
