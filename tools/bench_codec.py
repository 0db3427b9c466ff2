"""Benchmark the protocol codec: encode + decode time per frame, hand codec vs cantools.

For each frame type, times ``decode(encode(msg, node))`` of the hand-written codec (which
builds a python-can ``can.Message``) against cantools' ``encode_message`` + ``decode_message``
of the DBC (plus our CRC patch/check for the E2E frames, so both do the same work), one
frame per sample, and prints median / p99 in µs.

Usage::

    .venv/bin/python tools/bench_codec.py [--samples 20000]
"""

from __future__ import annotations

import argparse
import gc
import random
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools

import drivers
from drivers.protocol import (
    PERIODIC_FUNCTIONS,
    Command,
    Feedback,
    FeedbackFlags,
    Function,
    HeartbeatDrive,
    HeartbeatHost,
    Message,
    Opcode,
    Setpoint,
    Status,
    dbc_signals,
    decode,
    e2e_crc,
    encode,
)

NODE = 1


def _time(fn: Callable[[], object], samples: int) -> list[float]:
    out = []
    clock = time.perf_counter_ns
    for _ in range(samples):
        t0 = clock()
        fn()
        out.append((clock() - t0) * 1e-3)
    return out


def _stats(xs: list[float]) -> tuple[float, float]:
    xs = sorted(xs)
    return statistics.median(xs), xs[min(len(xs) - 1, int(0.99 * len(xs)))]


def _hand_encode(msg: Message) -> Callable[[], object]:
    return lambda: encode(msg, NODE)


def _hand_decode(frame: can.Message) -> Callable[[], object]:
    return lambda: decode(frame)


def _hand(msg: Message) -> Callable[[], object]:
    return lambda: decode(encode(msg, NODE))


def _cantools(dbc: Any, signals: dict[str, int], arb: int) -> Callable[[], object]:
    e2e = "Crc" in signals

    def run() -> object:
        data = bytearray(dbc.encode(signals, scaling=False))
        if e2e:
            data[1] = e2e_crc(arb, data)
        decoded = dbc.decode(bytes(data), scaling=False, decode_choices=False)
        if e2e and e2e_crc(arb, data) != decoded["Crc"]:
            raise AssertionError("crc")
        return decoded

    return run


class _NullBus(can.BusABC):
    """A bus whose recv returns the next of some prepared frames; sent frames are dropped."""

    def __init__(self, frames: list[can.Message]) -> None:
        self._frames = frames
        self._i = 0
        self.channel_info = "null"
        super().__init__(channel="null")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._i += 1
        return self._frames[self._i % len(self._frames)], False


def _bench_client(samples: int) -> None:
    """The per-period client path (recv_feedback + send_setpoint), bus cost excluded."""
    from drivers.client import DriveClient

    frames = [encode(Feedback(s, 1000 * s, s, FeedbackFlags.ENABLED, 0), NODE) for s in range(256)]
    bus = _NullBus(frames)
    client = DriveClient(bus, NODE)
    torques = (0.1, -0.2, 0.3)

    def period() -> object:
        fb = client.recv_feedback(1.0)
        return client.send_setpoint(fb.seq, torques)

    med, p99 = _stats(_time(period, samples))
    bus.shutdown()
    assert client.counters.stale_feedback == 0 and client.counters.lost_feedback == 0
    print(f"DriveClient recv_feedback + send_setpoint (n=3, null bus): {med:.2f} / {p99:.2f} µs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20000)
    args = parser.parse_args()
    db: Any = cantools.database.load_file(str(Path(drivers.__file__).with_name("hil_drive.dbc")))
    rng = random.Random(1)
    cases: list[tuple[str, Message]] = [
        ("Setpoint n=3", Setpoint(17, (1200, -3400, 5600))),
        ("SetpointFD n=8", Setpoint(17, tuple(rng.randrange(-30000, 30000) for _ in range(8)))),
        ("Feedback", Feedback(200, -123456789, 199, FeedbackFlags.ENABLED, 0)),
        ("Command", Command(Opcode.CONFIGURE, 7, 2000, 3, 5, 30000)),
        ("Status", Status(2, 0, 1, 7, 0, 12)),
        ("HeartbeatHost", HeartbeatHost(9)),
        ("HeartbeatDrive", HeartbeatDrive(1, 1, 2000, 3, 5, 30000)),
    ]
    gc.collect()
    gc.freeze()
    print(f"encode+decode per frame, {args.samples} samples, µs (median / p99)")
    print(
        f"{'frame':<16} {'enc':>6} {'dec':>6} {'hand enc+dec':>16} {'cantools enc+dec':>16}"
        f" {'speed-up':>9}"
    )
    for label, msg in cases:
        frame = encode(msg, NODE)
        dbc = db.get_message_by_frame_id((frame.arbitration_id & ~0xF) | 1)
        e2e = Function(frame.arbitration_id >> 4) in PERIODIC_FUNCTIONS
        signals = dbc_signals(msg) | ({"Crc": 0} if e2e else {})
        expected = dbc.encode({**signals, "Crc": frame.data[1]} if e2e else signals, scaling=False)
        assert bytes(frame.data) == expected, label  # same bytes before timing anything
        e_med, _ = _stats(_time(_hand_encode(msg), args.samples))
        d_med, _ = _stats(_time(_hand_decode(frame), args.samples))
        h_med, h_p99 = _stats(_time(_hand(msg), args.samples))
        c_med, c_p99 = _stats(
            _time(_cantools(dbc, signals, frame.arbitration_id), max(1000, args.samples // 4))
        )
        print(
            f"{label:<16} {e_med:6.2f} {d_med:6.2f} {h_med:7.2f} / {h_p99:6.2f}"
            f" {c_med:7.2f} / {c_p99:6.2f} {c_med / h_med:8.1f}x"
        )
    _bench_client(args.samples)
    gc.unfreeze()


if __name__ == "__main__":
    main()
