"""The reference of a real-time run is computed a chunk at a time (issue 9: long runs are
normal runs): its memory does not depend on the run's length, and its values are the bits
of the one array ``hil sim`` computes (:func:`hil.reference.dispatch.from_config`).
"""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from hil.build.config import load_config
from hil.config.run import RunConfig
from hil.errors import ConfigError
from hil.realtime.controller import Controller
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.runner import build_controller
from hil.reference.dispatch import DEFAULT_CHUNK, ReferenceConfig, ReferenceStream, from_config

T_S = 0.002
N = 3001  # periods before the hold: about a dozen default chunks, not a multiple of any
HOLD = 400  # periods read after the end


def _cases(tmp: Path) -> dict[str, ReferenceConfig]:
    table = tmp / "ref.csv"
    table.write_text("time_s,value\n0,0\n0.5,1\n1.3,-0.4\n2.0,0.7\n", encoding="utf-8")
    sogo_num, sogo_den = (0.0, 1.0, -0.02, 0.0001), (1.0, -2.7, 2.43, -0.729)
    return {
        "step": ReferenceConfig(kind="step", amplitude=1.5, start_s=0.1, offset=0.2),
        "sine": ReferenceConfig(kind="sine", amplitude=0.7, frequency_hz=3.3, start_s=0.05),
        "step_sine": ReferenceConfig(
            kind="step_sine", amplitude=1.0, sine_amplitude=0.3, frequency_hz=2.1, start_s=0.2
        ),
        # Sogo section 5: pulses through eq. (28) (an IIR model: state across chunks)
        "pulse_train": ReferenceConfig(
            kind="pulse_train", pulse_period_s=0.8, duty=0.3, model_num=sogo_num,
            model_den=sogo_den, offset=-0.1,
        ),
        "pulse_train_raw": ReferenceConfig(
            kind="pulse_train", pulse_period_s=0.8, duty=0.3, amplitude=-2.0, offset=0.1
        ),
        "csv": ReferenceConfig(kind="csv", path=str(table), offset=0.1),
        "move": ReferenceConfig(
            kind="move", amplitude=2.0, move_time_s=0.7, dwell_s=0.2, start_s=0.1
        ),
        "move_through_iir_model": ReferenceConfig(
            kind="move", amplitude=2.0, move_time_s=0.7, dwell_s=0.2, model_num=(0.0, 0.1),
            model_den=(1.0, -0.9),
        ),
        # a = 1: scipy's lfilter convolves (an FIR model: the previous inputs across chunks)
        "sine_through_fir_model": ReferenceConfig(
            kind="sine", amplitude=1.0, frequency_hz=1.7, model_num=(0.2, 0.3, 0.5),
            model_den=(1.0,),
        ),
    }


@pytest.fixture(scope="module")
def cases(tmp_path_factory: pytest.TempPathFactory) -> dict[str, ReferenceConfig]:
    return _cases(tmp_path_factory.mktemp("ref"))


def _bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.int64)


@pytest.mark.parametrize("chunk", [7, DEFAULT_CHUNK])
@pytest.mark.parametrize(
    "name",
    ["step", "sine", "step_sine", "pulse_train", "pulse_train_raw", "csv", "move",
     "move_through_iir_model", "sine_through_fir_model"],
)
def test_stream_is_the_full_array_bit_for_bit_then_holds(
    cases: dict[str, ReferenceConfig], name: str, chunk: int
) -> None:
    cfg = cases[name]
    full = from_config(cfg, period_s=T_S, num_periods=N)
    assert np.ptp(full) > 0.1  # a trajectory that moves, not a constant
    stream = ReferenceStream(cfg, period_s=T_S, num_periods=N, chunk=chunk)
    stream.retain(3)
    got = np.array([stream.value(k) for k in range(N + HOLD)])
    expected = np.concatenate([full, np.full(HOLD, full[-1])])
    np.testing.assert_array_equal(_bits(got), _bits(expected))
    assert stream.size <= chunk + 3  # the window, not the run
    assert stream.value(-5) == full[0] and stream.value(10**12) == full[-1]


@pytest.mark.parametrize("name", ["sine", "pulse_train", "sine_through_fir_model"])
def test_reads_behind_and_far_ahead_of_the_window_give_the_same_bits(
    cases: dict[str, ReferenceConfig], name: str
) -> None:
    cfg = cases[name]
    full = from_config(cfg, period_s=T_S, num_periods=N)
    stream = ReferenceStream(cfg, period_s=T_S, num_periods=N, chunk=64)
    ahead = [2900, 1500, 10, 2999, 0, 3000, 2500, 1]  # forward jumps, then behind the window
    got = np.array([stream.value(k) for k in ahead])
    np.testing.assert_array_equal(_bits(got), _bits(full[ahead]))


def test_stream_reports_bad_configuration_like_the_array(cases: dict[str, ReferenceConfig]) -> None:
    bad = ReferenceConfig(kind="sine", amplitude=1.0, frequency_hz=300.0)  # above Nyquist
    with pytest.raises(ConfigError, match="freq_hz"):
        from_config(bad, period_s=T_S, num_periods=10)
    with pytest.raises(ConfigError, match="freq_hz"):
        ReferenceStream(bad, period_s=T_S, num_periods=10)
    with pytest.raises(ConfigError, match="num_periods"):
        ReferenceStream(cases["step"], period_s=T_S, num_periods=0)


@pytest.fixture(scope="module")
def demo_cfg() -> RunConfig:
    return load_config(DEMO_CONFIG)


def test_run_controller_reads_the_sim_reference_bit_for_bit(demo_cfg: RunConfig) -> None:
    """``hil run``'s controller (a stream) and ``hil sim``'s (an array): same y_m, same u."""
    cfg = demo_cfg.with_duration(3.0)
    run = build_controller(cfg, cfg.num_periods)
    d = run.delay_periods
    array = from_config(cfg.reference, period_s=T_S, num_periods=cfg.num_periods + d + 1,
                        base_dir=cfg.base_dir)
    sim = Controller(build_controller(cfg, 1).law, array, torque_limit_nm=run.torque_limit_nm,
                     quantize_mnm=True)
    for c in (run, sim):
        c.rebase(0.25)
    y = 0.25
    for i in range(cfg.num_periods + 300):  # 300 periods into the hold
        u_run, u_sim = run.step_list(i, y), sim.step_list(i, y)
        assert u_run == u_sim and run.y_m(i) == sim.y_m(i), i
        y = 0.9 * y + 0.1 * run.y_m(i + d)  # a plant that follows, so the law works
    assert run.metrics() == sim.metrics()


def _retained_and_peak(cfg: RunConfig, periods: int) -> tuple[int, int]:
    gc.collect()
    tracemalloc.start()
    try:
        ctrl = build_controller(cfg, periods)
        for i in range(2000):  # run it a little: chunks come and go
            ctrl.step_list(i, 0.0)
        retained, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    del ctrl
    return retained, peak


def test_reference_memory_of_a_one_hour_run_is_that_of_a_one_second_run(
    demo_cfg: RunConfig,
) -> None:
    """1.8 M periods (one hour at 2 ms) against 500: retained and peak memory within 64 KB.

    The whole-run array was 8 B per period: 14 MB retained for the hour, more at its peak.
    """
    assert demo_cfg.control.period_s == T_S
    hour, second = 1_800_000, 500
    _retained_and_peak(demo_cfg, second)  # warm caches (imports, designs) first
    r_hour, p_hour = _retained_and_peak(demo_cfg, hour)
    r_second, p_second = _retained_and_peak(demo_cfg, second)
    bound = 64 * 1024
    assert abs(r_hour - r_second) < bound, (r_hour, r_second)
    assert abs(p_hour - p_second) < bound, (p_hour, p_second)
