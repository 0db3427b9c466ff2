"""Tests for hil.realtime.busload: frame lengths, frames per period and the bus-load refusal.

Golden figures, worked out by hand (classic frame of d bytes: 47 + 8d bits plus at most
⌊(34 + 8d − 1)/4⌋ stuff bits; CAN FD, 11-bit id, no BRS: 22 + 8d + 4 + CRC + fixed stuff bits
+ 13, CRC 17 with 6 fixed stuff bits up to 16 bytes, 21 with 7 beyond, plus at most
⌊(22 + 8d − 1)/4⌋ dynamic stuff bits):

- classic 8 bytes: 111 + ⌊97/4⌋ = 111 + 24 = 135; 2 bytes: 63 + ⌊49/4⌋ = 63 + 12 = 75;
  1 byte: 55 + ⌊41/4⌋ = 55 + 10 = 65; 0 bytes: 47 + ⌊33/4⌋ = 47 + 8 = 55.
- CAN FD 32 bytes: 22 + 256 + 4 + 21 + 7 + 13 = 323, stuff ⌊277/4⌋ = 69, 392 in all;
  64 bytes: 22 + 512 + 4 + 21 + 7 + 13 = 579, stuff ⌊533/4⌋ = 133, 712 (the Linux kernel's
  ``can_frame_bits()`` figures for a 64-byte SFF frame); 16 bytes: 22 + 128 + 4 + 17 + 6 + 13
  = 190, stuff ⌊149/4⌋ = 37.

T = 2 ms at 1 Mbit/s carries 2000 bits a period; 80 % is 1600 bits.

- hil protocol, n <= 3, one axis: Feedback 135 + Setpoint 135 = 270 every period; once every
  round(0.1 / 0.002) = 50 periods HeartbeatHost 75 + HeartbeatDrive 135 + MissReport 135 = 345,
  i.e. 6.9 a period: 276.9 bits, 13.845 %; 2 + 3/50 = 2.06 frames a period.
  5 axes: 1384.5 bits = 69.225 %, 6 axes: 1661.4 = 83.07 %, before the GroupSync (below).
- hil protocol, n = 4 (SetpointFD): 135 + 392 + 6.9 = 533.9 bits, 26.695 %; 2 axes 53.39 %;
  3 axes 1601.7 bits = 80.085 %, just above the limit: 2 fit.
- hil protocol, a group of two or more axes adds the time master's GroupSync (3 bytes) once a
  period: 71 + ⌊57/4⌋ = 71 + 14 = 85 bits, 4.25 %: 5 axes at n <= 3 1469.5 bits = 73.475 %
  (docs/multi_axis.md's figure), 6 axes 1746.4 = 87.32 %; n = 4: 2 axes 1152.8 = 57.64 %,
  3 axes 1686.7 = 84.335 %. One axis alone sends none.
- CiA 402, n = 2: shared 2 SYNC × 65 + host heartbeat 65 × 0.002/0.1 = 130 + 1.3 = 131.3;
  per axis 2 RPDO × 75 + TPDO 135 + drive heartbeat 1.3 = 286.3: one axis 417.6 bits =
  20.88 %, 5.04 frames a period; unstuffed 2 × 55 + 2 × 63 + 111 + 2 × 0.02 × 55 = 349.2 bits,
  17.46 % (tools/bench_cia402.py counted 5.04 frames a period in a lockstep trace and printed
  17.5 % and 20.9 %); N axes: 131.3 + 286.3 N <= 1600 gives N <= 5.13: 5 fit.
- CiA 402, n = 1: shared 65 + 1.3 = 66.3, per axis 75 + 135 + 1.3 = 211.3: 7 fit (1545.4 bits,
  77.27 %), 8 do not (1756.7, 87.835 %).
- CiA 402, n = 4: shared 260 + 1.3 = 261.3, per axis 300 + 135 + 1.3 = 436.3: 3 fit
  (1570.2 bits, 78.51 %).
"""

from __future__ import annotations

import importlib.util
import sys
from fractions import Fraction
from pathlib import Path
from types import ModuleType

import canopen
import pytest

from drivers.cia402.objects import DEFAULT_EDS, Index
from drivers.protocol import FrameLengths
from hil.errors import ParameterError
from hil.realtime.busload import (
    LOAD_LIMIT,
    BusLoadError,
    bus_load,
    check_bus_load,
    classic_frame_bits,
    fd_frame_bits,
    frame_rates,
    max_axes,
)

ROOT = Path(__file__).resolve().parent.parent
T = 0.002
MBIT = 1_000_000


@pytest.mark.parametrize(("d", "bits"), [(0, (47, 8)), (1, (55, 10)), (2, (63, 12)),
                                         (8, (111, 24))])
def test_classic_frame_bits(d: int, bits: tuple[int, int]) -> None:
    assert classic_frame_bits(d) == bits


@pytest.mark.parametrize(("d", "bits"), [(16, (190, 37)), (32, (323, 69)), (64, (579, 133))])
def test_fd_frame_bits(d: int, bits: tuple[int, int]) -> None:
    assert fd_frame_bits(d) == bits


def test_frame_lengths_outside_the_standard_are_refused() -> None:
    with pytest.raises(ParameterError, match=r"0\.\.8"):
        classic_frame_bits(9)
    with pytest.raises(ParameterError, match="CAN FD"):
        fd_frame_bits(10)


def test_hil_protocol_one_axis() -> None:
    b = bus_load(1, "hil", 2, T, MBIT)
    assert b.worst_bits_per_period == Fraction(2769, 10)
    assert b.load == Fraction(2769, 20000)  # 13.845 %
    assert b.frames_per_period == b.frames_per_period_per_axis == Fraction(103, 50)
    assert not b.needs_fd
    # unstuffed: 111 + 111 + (63 + 111 + 111) / 50 = 227.7 bits
    assert b.bits_per_period == Fraction(2277, 10)


def test_hil_protocol_uses_the_fd_setpoint_above_n_3() -> None:
    names = [f.name for f in frame_rates("hil", 3, T)]
    assert "Setpoint" in names and "SetpointFD" not in names
    b = bus_load(1, "hil", 4, T, MBIT)
    assert b.needs_fd
    assert b.worst_bits_per_period == Fraction(5339, 10)
    assert bus_load(3, "hil", 4, T, MBIT).load == Fraction(16867, 20000)  # 84.335 %
    assert bus_load(2, "hil", 4, T, MBIT).worst_bits_per_period == Fraction(11528, 10)


def test_hil_group_sync_is_shared_and_only_in_a_group() -> None:
    one, two, five = (bus_load(k, "hil", 2, T, MBIT) for k in (1, 2, 5))
    assert "GroupSync" not in [f.name for f in one.frames]
    assert two.worst_bits_per_period - 2 * one.worst_bits_per_period == 85
    assert five.worst_bits_per_period == Fraction(14695, 10)  # 73.475 %
    assert five.frames_per_period == 5 * Fraction(103, 50) + 1


def test_hil_frame_lengths_are_the_codecs() -> None:
    sizes = {f.name: f.data_bytes for f in frame_rates("hil", 4, T)}
    assert sizes == {"Feedback": FrameLengths.FEEDBACK, "SetpointFD": FrameLengths.SETPOINT_FD,
                     "HeartbeatHost": FrameLengths.HEARTBEAT_HOST,
                     "HeartbeatDrive": FrameLengths.HEARTBEAT_DRIVE,
                     "MissReport": FrameLengths.MISS_REPORT,
                     "GroupSync": FrameLengths.GROUP_SYNC}
    assert sizes["GroupSync"] == 3
    assert sizes["SetpointFD"] == 32 and sizes["HeartbeatHost"] == 2


def test_cia402_pdo_sizes_are_the_eds_objects() -> None:
    od = canopen.import_od(str(DEFAULT_EDS))
    bits = {i: len(od.get_variable(int(i), 0)) for i in (
        Index.TARGET_TORQUE, Index.STATUSWORD, Index.POSITION_ACTUAL, Index.RPDO_MISS_MASK,
        Index.SYNC_OVERFLOW)}
    sizes = {f.name: f.data_bytes for f in frame_rates("cia402", 2, T)}
    assert sizes["RPDO1"] * 8 == bits[Index.TARGET_TORQUE]
    assert sizes["TPDO1"] * 8 == (bits[Index.STATUSWORD] + bits[Index.POSITION_ACTUAL]
                                  + bits[Index.RPDO_MISS_MASK])
    assert sizes["SYNC"] * 8 == bits[Index.SYNC_OVERFLOW]  # the counter byte


def test_cia402_one_axis_matches_the_measured_trace() -> None:
    b = bus_load(1, "cia402", 2, T, MBIT)
    assert b.worst_bits_per_period == Fraction(4176, 10)
    assert b.load == Fraction(4176, 20000)  # 20.88 %
    assert b.frames_per_period == Fraction(252, 50)  # 5.04, as tools/bench_cia402.py counted
    # unstuffed: 2 × 55 + 2 × 63 + 111 + (55 + 55) × 0.02 = 349.2 bits, 17.46 % (the bench
    # printed 17.5 %)
    assert b.bits_per_period == Fraction(3492, 10)


def test_cia402_sync_and_host_heartbeat_are_shared() -> None:
    one, four = bus_load(1, "cia402", 2, T, MBIT), bus_load(4, "cia402", 2, T, MBIT)
    assert four.worst_bits_per_period - one.worst_bits_per_period == 3 * Fraction(2863, 10)
    assert four.frames_per_period == Fraction(2) + Fraction(1, 50) + 4 * Fraction(151, 50)


@pytest.mark.parametrize(("protocol", "n", "fit"), [
    ("hil", 1, 5), ("hil", 2, 5), ("hil", 3, 5), ("hil", 4, 2),
    ("cia402", 1, 7), ("cia402", 2, 5), ("cia402", 4, 3)])
def test_axes_that_fit_at_1_mbit(protocol: str, n: int, fit: int) -> None:
    assert max_axes(protocol, n, T, MBIT) == fit
    assert bus_load(fit, protocol, n, T, MBIT).load <= LOAD_LIMIT
    assert bus_load(fit + 1, protocol, n, T, MBIT).load > LOAD_LIMIT


def test_refusal_above_80_percent_names_the_figure() -> None:
    check_bus_load(bus_load(2, "hil", 4, T, MBIT))  # 57.6 %: fine
    check_bus_load(bus_load(7, "cia402", 1, T, MBIT))  # 77.3 %: fine
    with pytest.raises(BusLoadError) as err:
        check_bus_load(bus_load(3, "hil", 4, T, MBIT))
    msg = str(err.value)
    assert "bus load 84.3 %" in msg and "> 80 %" in msg and "3 axes" in msg
    assert "at most 2 axes fit" in msg
    assert isinstance(err.value, ParameterError)  # the CLI's one-line bad-input path
    with pytest.raises(BusLoadError, match=r"bus load 87\.3 %"):
        check_bus_load(bus_load(6, "hil", 2, T, MBIT))


def test_a_slower_bus_or_shorter_period_fits_fewer() -> None:
    # 1000 bits/period, 800 allowed: 276.9 × 2 + 85 (GroupSync)
    assert max_axes("hil", 2, T, 500_000) == 2
    assert max_axes("hil", 2, 0.001, MBIT) == 2  # heartbeat every 100 periods: 273.45 × 2 + 85
    assert max_axes("hil", 2, 0.1, 125_000) == 16  # all 16 node ids (79.4 %)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"protocol": "can"}, "protocol"), ({"n": 15}, r"1\.\.14"), ({"n": 0}, "n:"),
    ({"protocol": "cia402", "n": 17}, r"1\.\.16"), ({"axes": 17}, r"1\.\.16 axes"),
    ({"axes": 0}, "axes"), ({"period_s": 0.0}, "period_s"), ({"bitrate_bps": 0}, "bitrate"),
])
def test_bad_arguments_are_refused(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"axes": 1, "protocol": "hil", "n": 2, "period_s": T,
                               "bitrate_bps": MBIT}
    args.update(kwargs)
    with pytest.raises(ParameterError, match=match):
        bus_load(**args)  # type: ignore[arg-type]


def test_summary_and_json() -> None:
    b = bus_load(2, "hil", 2, T, MBIT)
    assert b.summary() == ("bus: 2 axes, hil, n=2, T=2 ms, 1000 kbit/s: 5.120 frames/period "
                           "(2.060 per axis), load 31.9 % worst case (26.3 % unstuffed)")
    d = b.as_dict()
    assert d["load"] == pytest.approx(0.31940) and d["needs_fd"] is False
    assert [f["name"] for f in d["frames"]][:2] == ["Feedback", "Setpoint"]


def _tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bus_budget", ROOT / "tools" / "bus_budget.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclass looks its module up
    spec.loader.exec_module(mod)
    return mod


def test_the_docs_table_is_the_tools_output() -> None:
    tool = _tool()
    text = (ROOT / "docs" / "multi_axis.md").read_text(encoding="utf-8")
    block = text.split("<!-- bus_budget:begin -->\n", 1)[1].split("\n<!-- bus_budget:end -->")[0]
    assert block == tool.markdown(tool.rows(T, MBIT, [1, 2, 3, 4]), T, MBIT)
    assert "| hil | 4 | 2.06 | 1.00 | 26.7 % | 2 | 57.6 %" in block


def test_the_tool_refuses_bad_input_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert _tool().main(["--n", "15"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: n: protocol hil takes 1..14, got 15"]
