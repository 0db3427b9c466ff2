"""Drive-state supervision and lost Feedback on our protocol, in lockstep (docs/supervision.md).

A run that went wrong never reports success: a drive disabled by another client ends the run
within 2 periods with its reason named and torque off; a Feedback lost on the bus costs one
period (the law runs it on a prediction), never a kick.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from drivers.protocol import DriveState
from firmware_sim.faults import FaultConfig, FaultInjector
from hil.adaptive.mracs import NDelayMracs
from hil.build.config import load_config, parse_config
from hil.build.law import build_law
from hil.config.run import RunConfig
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.loop import StopReason
from hil.realtime.runner import execute, lockstep_drive

PERIOD_S = 0.002


@pytest.fixture(scope="module")
def demo_cfg() -> RunConfig:
    return load_config(DEMO_CONFIG).with_duration(3.0)


def _run(cfg: RunConfig, faults: FaultConfig | None) -> tuple[object, object]:
    inj = FaultInjector(faults) if faults is not None else None
    with lockstep_drive(cfg, faults=inj) as (bus, emulator):
        out = execute(cfg, bus, history_periods=cfg.num_periods)
        fw = emulator.firmware
        state = fw.state
        torques = fw.applied_torques_nm
        enabled_periods = fw.counters.expected
    return out, (state, torques, enabled_periods)


@pytest.mark.parametrize("at_s", [0.4, 0.9, 1.37, 2.1])
def test_foreign_torque_off_ends_the_run_within_two_periods(
    demo_cfg: RunConfig, at_s: float
) -> None:
    """Another client's TORQUE_OFF mid-run: exit 1 (not "completed"), reason named, torque
    off, at most 2 periods after the drive obeyed it (before: 4,000 setpoints ignored and
    "completed", exit 0)."""
    out, (state, torques, enabled) = _run(demo_cfg, FaultConfig(foreign_torque_off_at_s=at_s))
    res = out.result
    assert res.stop_reason is StopReason.DRIVE_STATE, res.message
    assert not res.ok
    assert res.fault_reason in ("foreign_command", "drive_disabled")
    assert "another client" in res.message or "left ENABLED" in res.message
    assert state == DriveState.DISABLED and torques == (0.0,) * demo_cfg.control.n
    # The drive was enabled for `enabled` periods (it latched a setpoint or a miss in each);
    # the host stopped within 2 periods of the drive obeying the foreign command.
    assert 0 <= res.periods - enabled <= 2
    summary = res.summary()
    assert summary["fault_reason"] == res.fault_reason
    assert summary["stop_reason"] == "drive_state"


def test_clean_run_is_not_flagged(demo_cfg: RunConfig) -> None:
    """Vacuity guard: the same run without the foreign command completes."""
    out, (state, _, _) = _run(demo_cfg, None)
    assert out.result.stop_reason is StopReason.COMPLETED, out.result.message
    assert out.result.fault_reason is None
    assert state == DriveState.DISABLED


def test_lost_feedback_costs_one_period_not_a_kick(demo_cfg: RunConfig) -> None:
    """Drive -> host frames lost at p = 0.002 during the demo's moves: peak torque within 10 %
    of the clean run's, max error <= 2x (before: 20 N·m bang-bang, 40x the max error)."""
    clean, _ = _run(demo_cfg, None)
    c = clean.result.summary()
    for seed in (0, 1, 3):
        out, _ = _run(demo_cfg, FaultConfig(seed=seed, drop_tx=0.002))
        res = out.result
        s = res.summary()
        assert res.stop_reason is StopReason.COMPLETED, res.message
        assert s["lost_feedback_periods"] > 0  # vacuity: frames really were lost
        assert s["lost_feedback_periods"] == out.client_counters["lost_feedback"]
        assert s["peak_torque_nm"] <= 1.10 * c["peak_torque_nm"]
        assert s["max_abs_error_counts"] <= 2.0 * c["max_abs_error_counts"]
        assert res.periods == demo_cfg.num_periods


def test_mracs_step_missing_predicts_and_skips_the_updates_that_hold_the_prediction() -> None:
    """The law's own rule: y(i) from the model (eq. 38), no estimator update on it nor on the
    next nd regressors that contain it; the control law still runs every period. The demo's
    law with its excitation gates off: the reference here stands still, and the gates would
    hold every update whatever the prediction did."""
    text = DEMO_CONFIG.read_text(encoding="utf-8")
    for gate in ("excitation_velocity = 0.03", "excitation_acc = 3.0"):
        assert gate in text
        text = text.replace(gate, gate.split("=")[0] + "= 0.0")
    cfg = parse_config(tomllib.loads(text), source="demo, gates off",
                       base_dir=DEMO_CONFIG.parent)
    law = build_law(cfg)
    assert isinstance(law, NDelayMracs) and law.rls is not None
    rng = np.random.default_rng(5)
    y = 0.0
    for _ in range(50):
        y += 1e-4 * rng.standard_normal()
        law.step_list(y, y + 1e-3)
    rls = law.rls
    before = rls.updates
    theta_before = list(rls.theta)
    u = law.step_missing(123.0, y + 1e-3)  # the extrapolation is ignored: the model predicts
    assert all(math.isfinite(v) for v in u)
    assert law.predicted_steps == 1
    assert law.prediction_error == 0.0  # y was its own prediction
    assert rls.updates == before and rls.theta == theta_before
    for _ in range(law.nd):
        law.step_list(y, y + 1e-3)
    assert rls.updates == before  # the nd regressors holding the prediction: no update
    law.step_list(y, y + 1e-3)
    assert rls.updates == before + 1 or rls.dead_zone_hits > 0


def test_a_run_with_lost_feedback_replays_identically(tmp_path: object) -> None:
    """The lost Feedbacks are absent from the host's trace too, so ``hil replay`` takes the
    same prediction path offline and reproduces every Setpoint (issue 16, item 3 target)."""
    import json
    from pathlib import Path

    from drivers.trace import TracingBus
    from hil.cli import EXIT_OK, main

    cfg = load_config(DEMO_CONFIG).with_duration(2.0)
    trace = Path(str(tmp_path)) / "lossy.blf"
    with lockstep_drive(cfg, faults=FaultInjector(FaultConfig(seed=1, drop_tx=0.004))) as (
            bus, _):
        traced = TracingBus(bus, trace)
        try:
            out = execute(cfg, traced)
        finally:
            traced.shutdown()
    res = out.result
    assert res.ok, res.message
    lost = res.stats.lost_periods
    assert lost > 0
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["replay", str(trace), str(DEMO_CONFIG), "--duration", "2.0", "--json"])
    summary = json.loads(buf.getvalue())
    assert code == EXIT_OK, summary
    assert summary["identical"] is True
    # Every Setpoint the run sent was recomputed (the lost periods sent none).
    assert summary["recorded_setpoints"] == summary["computed_setpoints"] == res.periods - lost


# ---------------------------------------------------------------------------- host stall
def _lockstep_client(clock: object = None, **faults: object) -> tuple[object, object, object]:
    """DriveClient ↔ the emulated drive in lockstep (its host heartbeat consumer on: 0.3 s)."""
    import can

    from drivers.client import DriveClient
    from firmware_sim.emulator import Emulator, LockstepHostBus
    from firmware_sim.firmware import DriveFirmware
    from firmware_sim.motor import DMB1045, MotorPlant

    fw = DriveFirmware(1, MotorPlant(DMB1045, period_s=PERIOD_S, n=3), period_s=PERIOD_S, n=3,
                       torque_limit_nm=10.0, watchdog_periods=5,
                       faults=FaultInjector(FaultConfig(**faults)),  # type: ignore[arg-type]
                       host_heartbeat_timeout_s=0.3)
    channel = f"stall-{id(fw)}"
    emu = Emulator.on_virtual(channel, fw)
    bus = LockstepHostBus(can.Bus(interface="virtual", channel=channel), emu)
    kw = {} if clock is None else {"clock": clock}
    client = DriveClient(bus, 1, **kw)  # type: ignore[arg-type]
    client.wait_heartbeat(5.0)
    client.configure(PERIOD_S, 3, 10.0, 5, timeout_s=5.0)
    client.enable(timeout_s=5.0)
    return client, emu, bus


def test_a_host_that_stops_answering_is_named_as_the_cause_of_the_watchdog() -> None:
    """The host stops answering for N periods (and its heartbeat stops with it): the drive
    latches WATCHDOG after 5 periods, long before its 0.3 s heartbeat timeout; the message
    names what latched and the host's stall as the cause, never HOST_HEARTBEAT_LOST."""
    from drivers.errors import DriveFault
    from drivers.protocol import FaultCode

    client, emu, bus = _lockstep_client()
    try:
        fb = client.recv_feedback(5.0)
        for _ in range(20):
            client.send_setpoint(fb.seq, [0.0, 0.0, 0.0])
            client.send_heartbeat()
            fb = client.recv_feedback(5.0)
        periods = 0
        with pytest.raises(DriveFault) as err:
            while periods < 400:  # 0.8 s: past the heartbeat timeout, if it were not latched
                client.recv_feedback(5.0)
                periods += 1
        assert periods == 4  # the 5th Feedback unanswered: the 5th miss latches (its Status)
        assert err.value.fault_code == FaultCode.WATCHDOG
        msg = str(err.value)
        assert "the drive latched WATCHDOG" in msg and "HEARTBEAT" not in msg
        assert "the cause is this host, which answered none of the last 5 Feedbacks" in msg
        assert emu.firmware.fault_code == FaultCode.WATCHDOG
        assert client.torque_off(timeout_s=5.0)
    finally:
        emu.close()
        bus.shutdown()


def test_a_host_stall_on_its_clock_is_named_and_a_transport_loss_is_not_blamed_on_it(
) -> None:
    """Real time, the host that stalled reads the Feedbacks queued meanwhile and answers them
    late: the gap between its setpoints on its own clock (injected: 0.5 s) is the cause.
    A host that answered everything while the setpoints were lost on the way is not blamed."""
    from drivers.errors import DriveFault
    from drivers.protocol import FaultCode

    now = [0.0]
    client, emu, bus = _lockstep_client(clock=lambda: now[0])
    try:
        fb = client.recv_feedback(5.0)
        for _ in range(10):
            now[0] += PERIOD_S
            client.send_setpoint(fb.seq, [0.0, 0.0, 0.0])
            client.send_heartbeat()
            fb = client.recv_feedback(5.0)
        for _ in range(250):  # the host is stalled 0.5 s: the drive's periods go by unread
            emu.service()
        now[0] += 0.5
        with pytest.raises(DriveFault) as err:
            for _ in range(300):  # it wakes up and answers each Feedback queued meanwhile
                client.send_setpoint(fb.seq, [0.0, 0.0, 0.0])
                fb = client.recv_feedback(5.0)
        assert err.value.fault_code == FaultCode.WATCHDOG
        assert "the cause is this host, which stalled 500.0 ms between two setpoints" in str(
            err.value)
    finally:
        emu.close()
        bus.shutdown()
    # every setpoint lost on the way from the 5th on: the host answered each Feedback
    client, emu, bus = _lockstep_client()
    send, sent = bus.send, [0]

    def lossy(frame: object, timeout: float | None = None) -> None:
        sent[0] += 1
        if sent[0] <= 5:
            send(frame, timeout)  # type: ignore[arg-type]

    bus.send = lossy  # type: ignore[method-assign]
    try:
        fb = client.recv_feedback(5.0)
        with pytest.raises(DriveFault) as err:
            for _ in range(100):
                client.send_setpoint(fb.seq, [0.0, 0.0, 0.0])
                fb = client.recv_feedback(5.0)
        assert err.value.fault_code == FaultCode.WATCHDOG
        msg = str(err.value)
        assert "this host answered the Feedbacks" in msg and "the cause is this host" not in msg
    finally:
        emu.close()
        bus.shutdown()
