"""Round-trip latency through each transport: request -> reply, as the controller sees it.

The measuring side is the controller: it opens the transport with python-can's own client
(``virtual``, ``slcan`` on the emulated adapter's pty, ``socketcand`` to the hub) and times
``send(request)`` -> ``recv`` of the matching reply with ``time.perf_counter_ns``. The device
side runs a *responder* ``responder(bus, stop)`` (default: echo every frame back) on the
emulated endpoint: in a thread for ``virtual`` (python-can's virtual bus is in-process only),
in a second process (``python -m drivers.transports.responder``) for ``slcan`` and
``socketcand``.

Both sides are pluggable, so the drive emulator can replace the echo for the
Feedback -> Setpoint round trip:

- ``--responder module:function``: the device side, ``function(bus, stop_event)``;
- ``--probe module:factory``: the controller side, ``factory()`` returning an object with
  ``setup(bus)``, ``request(i) -> can.Message`` and ``is_reply(i, msg) -> bool``
  (see :class:`EchoProbe`).

Usage::

    .venv/bin/python tools/bench_transport.py --count 20000
    .venv/bin/python tools/bench_transport.py --transports slcan --count 50000
"""

from __future__ import annotations

import argparse
import gc
import importlib
import json
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, cast

import can

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from drivers.transports import SlcanPtyEndpoint, SocketcandHub  # noqa: E402
from drivers.transports.responder import Responder, load_responder  # noqa: E402

__all__ = ["EchoProbe", "Probe", "RoundTripStats", "main", "measure", "open_transport"]

TRANSPORTS = ("virtual", "slcan", "socketcand")
#: the same endpoints with the responder in a thread of the measuring process
THREAD_TRANSPORTS = ("slcan-thread", "socketcand-thread")
DEFAULT_RESPONDER = "drivers.transports.responder:echo_responder"


class Probe(Protocol):
    """The controller side of one round trip."""

    def setup(self, bus: can.BusABC) -> None:
        """Prepare the device (configure, enable ...) before timing starts."""

    def request(self, i: int) -> can.Message:
        """The frame that starts round trip ``i``."""

    def is_reply(self, i: int, msg: can.Message) -> bool:
        """Whether ``msg`` ends round trip ``i``."""


class EchoProbe:
    """Classic 8-byte request (id 0x021, bytes 0-3 = i); the echo of it is the reply."""

    can_id = 0x021

    def setup(self, bus: can.BusABC) -> None:
        """Nothing to prepare for an echo."""

    def request(self, i: int) -> can.Message:
        """Round trip ``i``'s request frame."""
        return can.Message(
            arbitration_id=self.can_id,
            is_extended_id=False,
            data=(i & 0xFFFFFFFF).to_bytes(4, "little") + b"\x5a\xa5\x5a\xa5",
        )

    def is_reply(self, i: int, msg: can.Message) -> bool:
        """The echo carries the same id and counter."""
        return msg.arbitration_id == self.can_id and msg.data[:4] == (
            i & 0xFFFFFFFF
        ).to_bytes(4, "little")


@dataclass(frozen=True)
class RoundTripStats:
    """Round-trip latencies of one run, microseconds."""

    transport: str
    count: int
    timeouts: int
    median_us: float
    p99_us: float
    p999_us: float
    max_us: float


def _quantile(sorted_us: Sequence[float], q: float) -> float:
    """Nearest-rank quantile of an ascending sequence."""
    if not sorted_us:
        return float("nan")
    rank = min(len(sorted_us) - 1, max(0, int(q * len(sorted_us) + 0.5) - 1))
    return sorted_us[rank]


def _spawn_responder(
    transport: str, responder: str
) -> tuple[subprocess.Popen[str], dict[str, object]]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    child = subprocess.Popen(
        [sys.executable, "-m", "drivers.transports.responder", "--transport", transport,
         "--responder", responder],
        cwd=REPO,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None
    ready, _, _ = select.select([child.stdout.fileno()], [], [], 30.0)
    line = child.stdout.readline() if ready else ""
    if not line:
        child.kill()
        child.wait(5)
        raise RuntimeError(f"{transport} responder process did not start")
    return child, json.loads(line)


@contextmanager
def open_transport(transport: str, responder: str) -> Iterator[can.BusABC]:
    """The controller's python-can bus, with the responder serving the device side.

    Parameters
    ----------
    transport : str
        ``virtual``, ``slcan``, ``socketcand`` (device side in a second process, except
        ``virtual``), or ``slcan-thread`` / ``socketcand-thread`` (device side in a thread).
    responder : str
        ``module:function`` of the device-side responder.
    """
    if transport.endswith("-thread") or transport == "virtual":
        with _in_process(transport.removesuffix("-thread"), load_responder(responder)) as host:
            yield host
        return
    child, info = _spawn_responder(transport, responder)
    try:
        host = _host_bus(transport, info)
        try:
            yield host
        finally:
            host.shutdown()
    finally:
        assert child.stdin is not None
        child.stdin.close()
        try:
            child.wait(10.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait(5.0)


def _host_bus(transport: str, info: dict[str, object]) -> can.BusABC:
    """python-can's own client for the endpoint described by ``info``."""
    if transport == "slcan":
        return can.Bus(interface="slcan", channel=str(info["channel"]), sleep_after_open=0,
                       bitrate=1_000_000)
    return can.Bus(interface="socketcand", host=str(info["host"]), port=int(str(info["port"])),
                   channel=str(info["channel"]), tcp_tune=True)


@contextmanager
def _in_process(kind: str, func: Responder) -> Iterator[can.BusABC]:
    """Device side in a thread of this process (``virtual`` can only be used this way)."""
    closers: list[Callable[[], None]] = []
    device: can.BusABC
    if kind == "virtual":
        channel = f"bench-{os.getpid()}"
        device = can.Bus(interface="virtual", channel=channel)
        host = can.Bus(interface="virtual", channel=channel)
    elif kind == "slcan":
        endpoint = SlcanPtyEndpoint()
        device = endpoint
        host = _host_bus("slcan", {"channel": endpoint.channel})
    else:
        hub = SocketcandHub()
        closers.append(hub.close)
        device = hub.local_bus()
        address = hub.address
        host = _host_bus("socketcand", {"host": address[0], "port": address[1],
                                        "channel": hub.channel})
    stop = threading.Event()
    worker = threading.Thread(target=func, args=(device, stop), daemon=True)
    worker.start()
    try:
        yield host
    finally:
        stop.set()
        worker.join(5.0)
        host.shutdown()
        device.shutdown()
        for close in closers:
            close()


def measure(
    bus: can.BusABC,
    probe: Probe,
    count: int,
    *,
    warmup: int = 500,
    reply_timeout_s: float = 1.0,
    transport: str = "",
) -> RoundTripStats:
    """Time ``count`` round trips (after ``warmup`` untimed ones) with the GC frozen."""
    probe.setup(bus)
    clock = time.perf_counter_ns
    samples_ns: list[int] = []
    timeouts = 0
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for i in range(warmup + count):
            request = probe.request(i)
            t0 = clock()
            bus.send(request)
            while True:
                msg = bus.recv(reply_timeout_s)
                if msg is None:
                    timeouts += 1
                    break
                if probe.is_reply(i, msg):
                    break
            t1 = clock()
            if i >= warmup and msg is not None:
                samples_ns.append(t1 - t0)
    finally:
        gc.enable()
        gc.unfreeze()
    us = sorted(s / 1000.0 for s in samples_ns)
    return RoundTripStats(
        transport=transport,
        count=len(us),
        timeouts=timeouts,
        median_us=_quantile(us, 0.5),
        p99_us=_quantile(us, 0.99),
        p999_us=_quantile(us, 0.999),
        max_us=us[-1] if us else float("nan"),
    )


def _load_probe(spec: str | None) -> Callable[[], Probe]:
    if spec is None:
        return EchoProbe
    module_name, _, attr = spec.partition(":")
    factory = getattr(importlib.import_module(module_name), attr)
    return cast("Callable[[], Probe]", factory)


def format_table(rows: Sequence[RoundTripStats]) -> str:
    """The results as a fixed-width table."""
    head = f"{'transport':<18}{'n':>8}{'timeouts':>10}{'median µs':>12}{'p99 µs':>10}" \
        f"{'p99.9 µs':>10}{'max µs':>10}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.transport:<18}{r.count:>8}{r.timeouts:>10}{r.median_us:>12.1f}"
            f"{r.p99_us:>10.1f}{r.p999_us:>10.1f}{r.max_us:>10.1f}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code (1 if any reply timed out)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--count", type=int, default=20_000, help="timed round trips per transport")
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--transports", default=",".join(TRANSPORTS),
                        help="comma-separated subset of "
                        f"{','.join(TRANSPORTS + THREAD_TRANSPORTS)}")
    parser.add_argument("--responder", default=DEFAULT_RESPONDER,
                        help="device side, module:function(bus, stop_event)")
    parser.add_argument("--probe", default=None,
                        help="controller side, module:factory() -> Probe (default: echo)")
    args = parser.parse_args(argv)
    chosen = [t.strip() for t in args.transports.split(",") if t.strip()]
    unknown = sorted(set(chosen) - set(TRANSPORTS) - set(THREAD_TRANSPORTS))
    if unknown or args.count < 1:
        parser.error(f"unknown transports {unknown}" if unknown else "--count must be >= 1")
    make_probe = _load_probe(args.probe)
    rows = []
    for transport in chosen:
        with open_transport(transport, args.responder) as bus:
            rows.append(measure(bus, make_probe(), args.count, warmup=args.warmup,
                                transport=transport))
    print(f"round trip request -> reply, python-can {can.__version__}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    print(format_table(rows))
    return 1 if any(r.timeouts for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
