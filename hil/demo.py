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
from hil.config import RunConfig, load_config

__all__ = ["DEMO_CONFIG", "EmulatorProcess", "demo_config", "emulator_process"]

#: The packaged demo configuration.
DEMO_CONFIG = Path(str(resources.files("hil") / "data" / "demo.toml"))


def demo_config() -> RunConfig:
    """The demo's validated configuration."""
    return load_config(DEMO_CONFIG)


@dataclass
class EmulatorProcess:
    """A running emulator child process and the endpoint it printed."""

    process: subprocess.Popen[str]
    interface: str
    channel: str
    options: dict[str, object]
    counters_line: str | None = None

    def open_bus(self) -> can.BusABC:
        """Open the host's side of the endpoint with python-can."""
        return open_bus(self.interface, self.channel, **self.options)  # type: ignore[arg-type]


def _read_line(proc: subprocess.Popen[str], deadline: float) -> str | None:
    """One line of the child's stdout, or None at EOF / the deadline."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        ready, _, _ = select.select([fd], [], [], remaining)
        if ready:
            line = proc.stdout.readline()
            return line if line else None


def _parse_endpoint(line: str) -> tuple[str, str, dict[str, object]]:
    parts = line.split()
    kind = parts[1]
    if kind == "slcan":
        return "slcan", parts[2], {"sleep_after_open": 0}
    if kind == "socketcand":
        return "socketcand", parts[4], {"host": parts[2], "port": int(parts[3])}
    return kind, parts[2] if len(parts) > 2 else "", {}


@contextlib.contextmanager
def emulator_process(
    cfg: RunConfig,
    *,
    transport: str = "pty",
    pace: str = "realtime",
    extra_args: tuple[str, ...] = (),
    start_timeout_s: float = 20.0,
) -> Iterator[EmulatorProcess]:
    """Start ``python -m firmware_sim`` for the configured DD motor; stop it on exit.

    The child prints ``ENDPOINT ...`` once its bus is up; this waits for it at most
    ``start_timeout_s``. On exit the child gets SIGTERM (it removes torque and prints its
    counters), then SIGKILL if it has not ended within 5 s.

    Raises
    ------
    BusError
        The emulator did not start or printed no endpoint in time.
    """
    c = cfg.control
    argv = [
        sys.executable, "-m", "firmware_sim",
        "--transport", transport,
        "--pace", pace,
        "--node", str(cfg.bus.node_id),
        "--period-s", repr(c.period_s),
        "--n", str(c.n),
        "--torque-limit-nm", repr(cfg.drive.torque_limit_nm),
        "--watchdog-periods", str(cfg.drive.watchdog_periods),
        *(["--preset", cfg.plant.preset] if cfg.plant.preset else []),
        *(() if cfg.plant.friction else ("--no-friction",)),
        *(() if cfg.plant.current_lag else ("--no-current-lag",)),
        *extra_args,
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=None, text=True, env=env)
    handle: EmulatorProcess | None = None
    try:
        deadline = time.monotonic() + start_timeout_s
        endpoint = None
        while endpoint is None:
            line = _read_line(proc, deadline)
            if line is None:
                raise BusError(
                    f"the emulator printed no ENDPOINT within {start_timeout_s} s "
                    f"(exit code {proc.poll()})")
            if line.startswith("ENDPOINT "):
                endpoint = line.strip()
        interface, channel, options = _parse_endpoint(endpoint)
        handle = EmulatorProcess(proc, interface, channel, options)
        yield handle
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate(timeout=5.0)
        for line in (out or "").splitlines():
            if line.startswith("COUNTERS ") and handle is not None:
                handle.counters_line = line[len("COUNTERS "):]
