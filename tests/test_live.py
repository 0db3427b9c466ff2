"""Live operation (hil.realtime.live, hil ctl): changes validated before they are queued, applied at
a
period boundary (in lockstep exactly at the requested period), recorded, replayed identically;
the control socket against bad values, unknown names, disconnects, many clients and a run
that ended (issue 20)."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.trace import TracingBus
from hil.build.config import load_config
from hil.build.law import build_law
from hil.cli import EXIT_OK, main
from hil.config.run import RunConfig
from hil.errors import ConfigError
from hil.realtime.controller import Controller
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.live import (
    ControlServer,
    LiveControl,
    changes_path,
    live_parameters,
    request,
    write_changes,
)
from hil.realtime.loop import StopReason
from hil.realtime.runner import execute, lockstep_drive

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def demo_cfg() -> RunConfig:
    return load_config(DEMO_CONFIG).with_duration(1.0)


def _lockstep(cfg: RunConfig, changes: list[dict[str, Any]], **kw: Any) -> Any:
    with lockstep_drive(cfg) as (bus, _):
        return execute(cfg, bus, history_periods=cfg.num_periods, changes=changes, **kw)


def test_a_reference_shift_takes_effect_exactly_at_the_requested_period(
        demo_cfg: RunConfig) -> None:
    base = _lockstep(demo_cfg, []).result
    out = _lockstep(demo_cfg, [{"period": 300, "name": "reference.offset_rad", "new": 0.05}])
    res = out.result
    assert res.ok, res.message
    shift = res.reference_rad - base.reference_rad
    assert np.all(shift[:300] == 0.0)
    np.testing.assert_allclose(shift[300:], 0.05, rtol=0, atol=1e-12)
    # the torque reacts from period 300 on, not before
    assert np.array_equal(res.torque_nm[:300], base.torque_nm[:300])
    assert not np.array_equal(res.torque_nm[300], base.torque_nm[300])
    assert out.live_changes == ({"period": 300, "name": "reference.offset_rad", "old": 0.0,
                                 "new": 0.05},)
    # and the servo follows the new target
    assert abs(res.position_rad[-1] - res.reference_rad[-1]) < 1e-3


def test_hold_freezes_the_estimates_from_that_period(demo_cfg: RunConfig) -> None:
    loops: list[Any] = []
    out = _lockstep(demo_cfg, [{"period": 100, "name": "estimator.hold", "new": 1.0}],
                    observe=loops.append)
    assert out.result.ok and out.live_changes[0]["period"] == 100
    live = loops[0].live
    assert live.state()["estimator.hold"] == 1.0
    base = _lockstep(demo_cfg, [])
    assert not np.array_equal(out.result.torque_nm, base.result.torque_nm)
    assert np.array_equal(out.result.torque_nm[:100], base.result.torque_nm[:100])


def test_stop_and_torque_off_actions(demo_cfg: RunConfig) -> None:
    out = _lockstep(demo_cfg, [{"period": 200, "name": "stop", "new": 0.0}])
    assert out.result.stop_reason is StopReason.STOPPED and out.result.ok
    assert out.result.periods == 200
    out = _lockstep(demo_cfg, [{"period": 150, "name": "torque_off", "new": 0.0}])
    assert out.result.stop_reason is StopReason.TORQUE_OFF_REQUESTED and not out.result.ok
    assert out.result.periods == 150
    assert out.result.events[-1].startswith("torque off")


def test_bad_values_and_unknown_names_are_refused_and_nothing_is_queued() -> None:
    cfg = load_config(DEMO_CONFIG)
    ctrl = Controller(build_law(cfg), np.zeros(10))
    live = LiveControl(live_parameters(ctrl))
    for name, value, words in [
        ("estimator.dead_zone", -1.0, "must be finite and >= 0"),
        ("estimator.lambda1", 1.5, "(0, 1]"),
        ("estimator.hold", 0.5, "0 or 1"),
        ("reference.offset_rad", float("nan"), "finite"),
        ("pid.kp", 1.0, "unknown parameter"),  # the demo's law is no PID
        ("estimator.dead_zone", "x", "must be a number"),
        ("estimator.dead_zone", True, "must be a number"),
    ]:
        with pytest.raises(ConfigError) as exc:
            live.submit(name, value)
        assert words in str(exc.value), (name, str(exc.value))
    assert not live.pending
    live.end("completed")
    with pytest.raises(ConfigError, match="run has ended"):
        live.submit("estimator.dead_zone", 0.0)


def test_pid_gains_change_live_and_ki_is_bumpless() -> None:
    cfg = load_config(EXAMPLES / "compare" / "pid_robust_move.toml")
    law = build_law(cfg)
    ctrl = Controller(law, np.linspace(0, 1, 200))
    live = LiveControl(live_parameters(ctrl))
    assert {"pid.kp", "pid.ki", "pid.kd"} <= set(live.parameters)
    for i in range(50):
        ctrl.step_list(i, 0.001 * i)
    law.set_gain("ki", max(law.ki, 1.0))  # integral action on
    for i in range(50, 80):
        ctrl.step_list(i, 0.001 * i)
    before = law.ki * float(law.telemetry()["integral"])
    assert before != 0.0  # vacuity: there is integral action to keep
    live.submit("pid.ki", 2.0 * law.ki)
    live.apply_due(80)
    assert live.applied[-1][1] == "pid.ki"
    assert law.ki * float(law.telemetry()["integral"]) == pytest.approx(before, rel=1e-12)


def test_hold_adaptation_stops_the_estimator_updates() -> None:
    """On an exciting reference (a 2 Hz sine of 0.5 rad: the excitation gate lets updates
    through), the estimator updates; held, it does not; resumed, it does again."""
    law = build_law(load_config(DEMO_CONFIG))
    rng = np.random.default_rng(3)
    k = [0]

    def period() -> None:
        t = k[0] * 0.002
        k[0] += 1
        ym = 0.5 * np.sin(2 * np.pi * 2.0 * t)
        law.step_list(float(ym + 1e-3 * rng.standard_normal()), float(ym))

    for _ in range(200):
        period()
    rls = law.rls
    n0, theta0 = rls.updates, list(rls.theta)
    assert n0 > 0  # vacuity: this reference does excite the estimator
    law.hold_adaptation = True
    for _ in range(200):
        period()
    assert rls.updates == n0 and rls.theta == theta0
    law.hold_adaptation = False
    for _ in range(200):
        period()
    assert rls.updates > n0


def test_a_recorded_run_with_live_changes_replays_identically(tmp_path: Path,
                                                              demo_cfg: RunConfig,
                                                              capsys: pytest.CaptureFixture[str]
                                                              ) -> None:
    trace = tmp_path / "live.blf"
    changes = [{"period": 120, "name": "estimator.dead_zone", "new": 2e-5},
               {"period": 250, "name": "reference.offset_rad", "new": -0.02},
               {"period": 400, "name": "estimator.reset_covariance", "new": 0.0}]
    with lockstep_drive(demo_cfg) as (bus, _):
        traced = TracingBus(bus, trace)
        try:
            out = execute(demo_cfg, traced, changes=changes)
        finally:
            traced.shutdown()
    assert out.result.ok and len(out.live_changes) == 3
    assert write_changes(trace, out.live_changes) == changes_path(trace)  # as hil run does
    code = main(["replay", str(trace), str(DEMO_CONFIG), "--duration", "1.0", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == EXIT_OK and summary["identical"] is True, summary
    # Vacuity: without the changes file the same trace does not replay identically.
    changes_path(trace).unlink()
    assert main(["replay", str(trace), str(DEMO_CONFIG), "--duration", "1.0", "--json"]) != 0
    capsys.readouterr()


def test_no_allocation_in_the_period_while_a_change_is_pending() -> None:
    """What the loop runs every period while a change waits for a later period (its one
    attribute read and ``apply_due``) allocates nothing: not one block in 10,000 periods."""
    cfg = load_config(DEMO_CONFIG)
    ctrl = Controller(build_law(cfg), np.zeros(10))
    live = LiveControl(live_parameters(ctrl))
    live.submit("estimator.dead_zone", 1e-5, at_period=1_000_000)
    apply_due = live.apply_due
    for k in range(100):  # warm (CPython specialises the bytecode after a few calls)
        if live.pending:
            apply_due(k)
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for k in range(100, 10_100):
            if live.pending:
                apply_due(k)
        diff = tracemalloc.take_snapshot().compare_to(before, "filename")
    finally:
        tracemalloc.stop()
    grown = [d for d in diff if d.size_diff > 0
             and d.traceback[0].filename.endswith(("hil/realtime/live.py", "hil/realtime/loop.py"))]
    assert grown == [] and live.pending and not live.applied


def test_a_pending_change_waits_in_a_run_then_applies(demo_cfg: RunConfig) -> None:
    out = _lockstep(demo_cfg, [{"period": 450, "name": "estimator.dead_zone", "new": 1e-5}])
    assert out.result.ok and out.live_changes[0]["period"] == 450


def _server(tmp_path: Path) -> tuple[ControlServer, LiveControl]:
    cfg = load_config(DEMO_CONFIG)
    ctrl = Controller(build_law(cfg), np.zeros(10))
    live = LiveControl(live_parameters(ctrl))
    return ControlServer(live, tmp_path / "ctl" / "run.sock", apply_timeout_s=0.2), live


def test_the_socket_is_private_and_answers_every_client(tmp_path: Path) -> None:
    server, live = _server(tmp_path)
    with server:
        mode = stat.S_IMODE(os.stat(server.path).st_mode)
        assert mode == 0o600
        assert stat.S_IMODE(os.stat(server.path.parent).st_mode) == 0o700
        # bad requests: one line back each, nothing applied
        r = request(server.path, {"op": "state", "x": 1})
        assert r["ok"]
        r = request(server.path, {"op": "set", "name": "nope", "value": 1})
        assert r["ok"] is False and "unknown parameter" in r["error"]
        r = request(server.path, {"op": "set", "name": "estimator.dead_zone", "value": -3})
        assert r["ok"] is False and ">= 0" in r["error"]
        r = request(server.path, {"op": "frobnicate"})
        assert r["ok"] is False and "unknown op" in r["error"]
        assert not live.pending
        # a valid change with no loop running: queued, reported as not applied yet
        r = request(server.path, {"op": "set", "name": "estimator.dead_zone", "value": 1e-6})
        assert r["ok"] and r.get("queued")
        live.apply_due(7)
        assert live.applied[-1][:2] == (7, "estimator.dead_zone")
        # many clients at once
        replies: list[dict[str, Any]] = []

        def ask() -> None:
            replies.append(request(server.path, {"op": "state"}))

        threads = [threading.Thread(target=ask) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
        assert len(replies) == 6 and all(r["ok"] for r in replies)
        # a client that disconnects mid-command: the server goes on
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(server.path))
            s.sendall(b'{"op": "set", "name": "estimator.dea')
        assert request(server.path, {"op": "list"})["ok"]
        # a change that arrives after the run ended (a fault): refused, named
        live.end("drive_fault")
        r = request(server.path, {"op": "set", "name": "estimator.dead_zone", "value": 0.0})
        assert r["ok"] is False and "ended (drive_fault)" in r["error"]
    assert not server.path.exists()
