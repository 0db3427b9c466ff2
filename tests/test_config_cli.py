"""A bad configuration is refused, every problem named, before anything reaches the wire."""

from __future__ import annotations

import os
from pathlib import Path

import can
import pytest

from hil.cli import EXIT_CONFIG, main

DEMO = Path(__file__).resolve().parent.parent / "hil" / "data" / "demo.toml"


def _demo_with(tmp_path: Path, old: str, new: str) -> Path:
    text = DEMO.read_text()
    assert old in text
    path = tmp_path / "c.toml"
    path.write_text(text.replace(old, new))
    return path


def test_hil_sim_refuses_a_duration_beyond_the_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["sim", str(DEMO), "--duration", "1e12"])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert "sim.duration_s: at most" in err and "Traceback" not in err


def _on_channel(cfg: Path, channel: str) -> None:
    text = cfg.read_text().replace(
        "node_id = 1", f'interface = "virtual"\nchannel = "{channel}"\nnode_id = 1', 1
    )
    cfg.write_text(text)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        # used to pass validation, send CONFIGURE and ENABLE, then divide by zero in the law
        ("theta0_scale = 0.8", "theta0_scale = 0.0", "estimator.theta0_scale: must be > 0"),
        # found only when the law is built
        ('theta0 = "scaled"', "theta0 = [1.0, 2.0]", "estimator.theta0: needs 3 entries"),
        # the drive refuses it (firmware_sim.firmware.MIN_PERIOD_US)
        ("period_s = 0.002", "period_s = 0.00005",
         "control.period_s: must be within what the drive accepts, 0.0001"),
    ],
)
def test_hil_run_refuses_before_the_bus_sees_a_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, message: str
) -> None:
    channel = f"cfg-cli-{os.getpid()}-{abs(hash(new))}"
    cfg = _demo_with(tmp_path, old, new)
    _on_channel(cfg, channel)
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        code = main(["run", str(cfg), "--no-telemetry", "--duration", "0.1"])
        assert listener.recv(timeout=0.0) is None
    finally:
        listener.shutdown()
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert message in err and "Traceback" not in err, err
