"""open_bus: python-can configuration precedence, backends by name, errors naming the bus."""

from __future__ import annotations

import socket
from pathlib import Path

import can
import pytest

from drivers.bus import open_bus, resolve_bus_config
from drivers.errors import BusError
from drivers.protocol import HeartbeatHost, decode, encode


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """No CAN_* env vars and an empty config file, so the host's ~/.canrc cannot leak in."""
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can, "rc", {})
    empty = tmp_path / "empty.canrc"
    empty.write_text("[default]\n")
    return empty


def test_virtual_bus_carries_frames(clean_env: Path) -> None:
    with (
        open_bus("virtual", "t-bus-1", config_file=str(clean_env)) as a,
        open_bus("virtual", "t-bus-1", config_file=str(clean_env)) as b,
    ):
        assert isinstance(a, can.BusABC)
        a.send(encode(HeartbeatHost(7), 1))
        frame = b.recv(timeout=0)
        assert frame is not None
        assert decode(frame) == (1, HeartbeatHost(7))


def test_env_vars_used_when_no_args(monkeypatch: pytest.MonkeyPatch, clean_env: Path) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "env-chan")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    cfg = resolve_bus_config(config_file=str(clean_env))
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", "env-chan", 500000)
    with open_bus(config_file=str(clean_env)) as bus:
        assert bus.channel_info == "Virtual bus channel env-chan"


def test_explicit_args_beat_env_and_env_beats_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, clean_env: Path
) -> None:
    rc = tmp_path / "canrc"
    rc.write_text("[default]\ninterface = virtual\nchannel = file-chan\nbitrate = 250000\n")
    # file only
    cfg = resolve_bus_config(config_file=str(rc))
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", "file-chan", 250000)
    # env beats file
    monkeypatch.setenv("CAN_CHANNEL", "env-chan")
    cfg = resolve_bus_config(config_file=str(rc))
    assert (cfg["channel"], cfg["bitrate"]) == ("env-chan", 250000)
    # explicit beats env and file
    cfg = resolve_bus_config(channel="arg-chan", bitrate=1_000_000, config_file=str(rc))
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", "arg-chan", 1_000_000)
    # the resolved config really opens that channel
    with open_bus(channel="arg-chan", config_file=str(rc)) as bus:
        assert bus.channel_info == "Virtual bus channel arg-chan"


def test_home_canrc_is_honoured(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, clean_env: Path
) -> None:
    """With no config_file, python-can's own files are read: ~/.canrc under a fake HOME."""
    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = home-chan\n")
    with open_bus() as bus:
        assert bus.channel_info == "Virtual bus channel home-chan"
    cfg = resolve_bus_config(channel="other")
    assert (cfg["interface"], cfg["channel"]) == ("virtual", "other")


def test_transport_defaults(clean_env: Path) -> None:
    cfg = resolve_bus_config("slcan", "/dev/pts/7", config_file=str(clean_env))
    assert cfg["sleep_after_open"] == 0
    cfg = resolve_bus_config(
        "slcan", "/dev/pts/7", sleep_after_open=1.5, config_file=str(clean_env)
    )
    assert cfg["sleep_after_open"] == 1.5  # an explicit value wins
    cfg = resolve_bus_config("slcan", "/dev/ttyACM0", config_file=str(clean_env))
    assert "sleep_after_open" not in cfg  # real adapters keep python-can's default
    cfg = resolve_bus_config(
        "socketcand", "vcan0", host="127.0.0.1", port=1, config_file=str(clean_env)
    )
    assert cfg["tcp_tune"] is True
    cfg = resolve_bus_config("virtual", "x", fd=True, config_file=str(clean_env))
    assert cfg["fd"] is True


def test_unknown_interface_is_bus_error(clean_env: Path) -> None:
    with pytest.raises(BusError, match=r"'no-such-can'.*'chan9'") as info:
        open_bus("no-such-can", "chan9", config_file=str(clean_env))
    assert isinstance(info.value.__cause__, can.CanInterfaceNotImplementedError)
    assert isinstance(info.value, OSError)


def test_no_interface_anywhere_is_bus_error(clean_env: Path) -> None:
    with pytest.raises(BusError, match="CAN_INTERFACE"):
        open_bus(config_file=str(clean_env))


def test_slcan_missing_port_is_bus_error(clean_env: Path) -> None:
    with pytest.raises(BusError, match=r"'slcan'.*'/dev/pts/99999'") as info:
        open_bus("slcan", "/dev/pts/99999", config_file=str(clean_env))
    assert info.value.__cause__ is not None


def test_socketcand_refused_fails_fast(clean_env: Path) -> None:
    # a port that was free a moment ago: connection refused, not python-can's 10 s retry loop
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(BusError, match=rf"127\.0\.0\.1:{port} unreachable"):
        open_bus("socketcand", "vcan0", host="127.0.0.1", port=port, config_file=str(clean_env))
    with pytest.raises(BusError, match="host= and port="):
        open_bus("socketcand", "vcan0", config_file=str(clean_env))


def _af_can_works() -> bool:
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def test_socketcan_without_kernel_support_is_bus_error(clean_env: Path) -> None:
    if _af_can_works():
        pytest.skip("this kernel has AF_CAN; the no-support error path cannot be exercised")
    with pytest.raises(BusError, match=r"'socketcan'.*'vcan0'"):
        open_bus("socketcan", "vcan0", config_file=str(clean_env))


@pytest.mark.skipif(not _af_can_works(), reason="kernel has no AF_CAN (no SocketCAN, no vcan)")
def test_socketcan_vcan0_opens(clean_env: Path) -> None:
    try:
        bus = open_bus("socketcan", "vcan0", config_file=str(clean_env))
    except BusError as err:
        pytest.skip(f"AF_CAN works but vcan0 is not up: {err}")
    with bus:
        bus.send(encode(HeartbeatHost(1), 1))
