"""The demo: the DMB1045 emulator in its own process, the adaptive controller in real time.

``hil demo`` starts ``python -m firmware_sim`` as a child process exposing itself as an slcan
adapter on a pseudo-terminal (or a socketcand endpoint on 127.0.0.1), opens it with python-can
exactly like a USB-CAN adapter, runs the n-delay limiting-zero MRACS on the packaged demo
configuration (``hil/data/demo.toml``) in real time, saves ``demo.rrd`` and prints the summary.
``hil demo --lockstep`` runs the same in-process against the lockstep emulator: deterministic,
faster than real time, and identical to ``hil sim`` of the same configuration.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import can

from drivers.bus import open_bus
from drivers.errors import BusError
from firmware_sim.cli import parse_endpoint
from hil.build.config import load_config
from hil.config.run import RunConfig

__all__ = ["DEMO_CONFIG", "EmulatorProcess", "demo_config", "emulator_options",
           "emulator_process", "endpoint_process"]

#: The packaged demo configuration.
DEMO_CONFIG = Path(str(resources.files("hil") / "data" / "demo.toml"))


def demo_config() -> RunConfig:
    """The demo's validated configuration."""
    return load_config(DEMO_CONFIG)


@dataclass
class EmulatorProcess:
    """A running emulator child process and the endpoint it printed."""

    process: subprocess.Popen[bytes]
    interface: str
    channel: str
    options: dict[str, object]
    counters_line: str | None = None
    #: ``(host, port, channel)`` of the socketcand watch point (``monitor=True``), else None.
    monitor: tuple[str, int, str] | None = None

    def watch_command(self) -> str | None:
        """A python-can command that shows the live bus, when there is a watch point."""
        if self.monitor is not None:
            host, port, channel = self.monitor
        elif self.interface == "socketcand":  # the hub itself takes more clients
            host, port, channel = (str(self.options["host"]), int(str(self.options["port"])),
                                   self.channel)
        else:
            return None
        return (f"{sys.executable} -m can.viewer -i socketcand -c {channel} "
                f"--bus-kwargs host={host} port={port} tcp_tune=True")

    def open_bus(self) -> can.BusABC:
        """Open the host's side of the endpoint with python-can."""
        return open_bus(self.interface, self.channel, **self.options)  # type: ignore[arg-type]


class _LineReader:
    """Lines of a child's stdout with a deadline (select on the raw fd, our own buffer)."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._buf = b""

    def line(self, deadline: float) -> str | None:
        """The next line, or None at EOF or the deadline."""
        while b"\n" not in self._buf:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            ready, _, _ = select.select([self._fd], [], [], remaining)
            if ready:
                chunk = os.read(self._fd, 4096)
                if not chunk:
                    return None
                self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode(errors="replace")

    def rest(self) -> str:
        """What was read but not returned as a line yet."""
        return self._buf.decode(errors="replace")


def emulator_options(cfg: RunConfig) -> list[str]:
    """The ``python -m firmware_sim`` options of the configured drive and DD motor: node, T,
    n, limits, plant, encoder noise (each node of ``firmware_sim/group_emulator.py`` takes
    them too)."""
    c = cfg.control
    return [
        "--node", str(cfg.bus.node_id),
        "--period-s", repr(c.period_s),
        "--n", str(c.n),
        "--torque-limit-nm", repr(cfg.drive.torque_limit_nm),
        "--watchdog-periods", str(cfg.drive.watchdog_periods),
        *(["--preset", cfg.plant.preset] if cfg.plant.preset else []),
        *(() if cfg.plant.friction else ("--no-friction",)),
        *(() if cfg.plant.current_lag else ("--no-current-lag",)),
        *(("--current-lag-s", repr(cfg.plant.current_lag_s))
          if cfg.plant.current_lag_s is not None else ()),
        *(("--encoder-noise-counts", repr(cfg.sim.encoder_noise_counts), "--seed",
           str(cfg.sim.seed)) if cfg.sim.encoder_noise_counts > 0 else ()),
    ]


@contextlib.contextmanager
def emulator_process(
    cfg: RunConfig,
    *,
    transport: str = "pty",
    pace: str = "realtime",
    extra_args: tuple[str, ...] = (),
    monitor: bool = False,
    start_timeout_s: float = 20.0,
) -> Iterator[EmulatorProcess]:
    """Start ``python -m firmware_sim`` for the configured DD motor; stop it on exit.

    The child prints ``ENDPOINT ...`` once its bus is up (and with ``monitor`` a
    ``MONITOR socketcand HOST PORT CHANNEL`` watch point for python-can's tools); this waits
    for them at most ``start_timeout_s``. On exit the child gets SIGTERM (it removes torque
    and prints its counters), then SIGKILL if it has not ended within 5 s.

    Raises
    ------
    BusError
        The emulator did not start or printed no endpoint in time.
    """
    argv = [
        sys.executable, "-m", "firmware_sim",
        "--transport", transport,
        "--pace", pace,
        *emulator_options(cfg),
        *(("--monitor",) if monitor else ()),
        *extra_args,
    ]
    if cfg.drive.protocol == "cia402":  # the emulated CiA 402 drive instead (drivers/CIA402.md)
        from hil.realtime.drives import cia402_emulator_argv

        argv = cia402_emulator_argv(cfg, transport=transport, pace=pace, monitor=monitor,
                                    extra_args=extra_args)
    with endpoint_process(argv, monitor=monitor, start_timeout_s=start_timeout_s) as handle:
        yield handle


@contextlib.contextmanager
def endpoint_process(argv: list[str], *, monitor: bool = False,
                     start_timeout_s: float = 20.0) -> Iterator[EmulatorProcess]:
    """Start an emulator command that prints ``ENDPOINT ...`` (and, with ``monitor``,
    ``MONITOR ...``); yield its handle; on exit SIGTERM, SIGKILL after 5 s, and its last
    ``COUNTERS`` line read (:attr:`EmulatorProcess.counters_line`).

    Raises
    ------
    BusError
        The emulator did not start or printed no endpoint in time.
    """
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=None, bufsize=0, env=env)
    assert proc.stdout is not None
    reader = _LineReader(proc.stdout.fileno())
    handle: EmulatorProcess | None = None
    try:
        deadline = time.monotonic() + start_timeout_s
        endpoint = None
        while endpoint is None:
            line = reader.line(deadline)
            if line is None:
                raise BusError(
                    f"the emulator printed no ENDPOINT within {start_timeout_s} s "
                    f"(exit code {proc.poll()})")
            if line.startswith("ENDPOINT "):
                endpoint = line.strip()
        where = parse_endpoint(endpoint)
        handle = EmulatorProcess(proc, where.interface, where.channel, where.options)
        while monitor and handle.monitor is None:
            line = reader.line(deadline)
            if line is None:
                raise BusError(f"the emulator printed no MONITOR line within {start_timeout_s} s")
            if line.startswith("MONITOR "):
                watch = parse_endpoint(line, "MONITOR")
                handle.monitor = (str(watch.host), int(watch.port or 0), watch.channel)
        yield handle
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate(timeout=5.0)
        rest = reader.rest() + (out or b"").decode(errors="replace")
        for line in rest.splitlines():
            if line.startswith("COUNTERS ") and handle is not None:
                handle.counters_line = line[len("COUNTERS "):]
