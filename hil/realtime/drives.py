"""The drive-protocol seam: ``[drive] protocol = "hil" | "cia402"``.

The runner asks this module for the client of the configured protocol and for its bring-up;
everything protocol-specific lives in ``drivers/`` (``drivers/client.py`` for the hil protocol,
``drivers/cia402/`` for CiA 402) and ``firmware_sim/``. Both clients present the interface
:class:`hil.realtime.loop.ControlLoop` uses, so one loop, one telemetry and one summary serve both.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

from drivers.cia402.client import DEFAULT_HOST_NODE_ID, Cia402Client
from drivers.cia402.client import open_client as open_cia402_client
from drivers.cia402.objects import eds_problem, interpolation_period
from drivers.client import DriveClient

if TYPE_CHECKING:
    from hil.config.run import RunConfig

__all__ = [
    "PROTOCOLS",
    "DriveProtocol",
    "cia402_emulator_argv",
    "cia402_lockstep",
    "cia402_node",
    "cia402_problems",
    "open_client",
    "prepare_cia402",
    "protocol_of",
]

#: ``[drive] protocol``: the hil protocol (drivers/PROTOCOL.md) or CiA 402 (drivers/CIA402.md).
DriveProtocol = Literal["hil", "cia402"]
PROTOCOLS: tuple[str, ...] = get_args(DriveProtocol)
_CIA402_MAX_N = 16  # the RPDO miss mask (0x2001) is 16 bits


def protocol_of(cfg: RunConfig) -> str:
    """The configured drive protocol."""
    return str(cfg.drive.protocol)


def cia402_problems(cfg: RunConfig,
                    bad: frozenset[str] = frozenset()) -> Iterator[tuple[str, str]]:
    """What a CiA 402 drive cannot do with ``cfg`` (``(field, message)``, for RunConfig.check).

    ``bad``: fields already reported as bad (their value is a default here): checks that read
    them are skipped, the others still run, so every bad CiA 402 field is named at once.
    """
    c = cfg.control
    if not bad & {"control.period_s", "control.n"}:
        cycle_us = c.period_s * 1e6 / c.n
        if abs(cycle_us - round(cycle_us)) > 1e-6:
            yield ("control.period_s",
                   f"protocol cia402: T/n = {cycle_us:.6g} µs must be a whole number of µs "
                   "(the SYNC cycle 0x1006), e.g. T = 2.1 ms for n = 3 (drivers/CIA402.md)")
        else:
            try:
                interpolation_period(round(cycle_us))
            except ValueError as err:
                yield "control.period_s", f"protocol cia402: T/n for 0x60C2: {err}"
    if "control.n" not in bad and c.n > _CIA402_MAX_N:
        yield "control.n", f"protocol cia402: at most {_CIA402_MAX_N} (RPDO miss mask)"
    if not bad & {"drive.node_id", "bus.node_id"}:
        field = "drive.node_id" if cfg.drive.node_id is not None else "bus.node_id"
        node = cia402_node(cfg)
        if node == 0:
            yield "drive.node_id", "protocol cia402: CANopen node ids are 1..127 (bus.node_id is 0)"
        elif node == DEFAULT_HOST_NODE_ID:
            yield (field, f"protocol cia402: {node} is the host's own node id (its heartbeat "
                          f"0x{0x700 + node:03X}, which the drive's consumer 0x1016 watches): "
                          "use 1..126 for the drive")
    if cfg.drive.eds is not None and "drive.eds" not in bad:
        problem = eds_problem(cfg.resolve_path(cfg.drive.eds))
        if problem is not None:
            yield "drive.eds", problem


def cia402_emulator_argv(cfg: RunConfig, *, transport: str, pace: str, monitor: bool,
                         extra_args: Sequence[str] = ()) -> list[str]:
    """``python -m firmware_sim.cia402_emulator`` for the configured plant (``hil demo``)."""
    c, plant = cfg.control, cfg.plant
    return [
        sys.executable, "-m", "firmware_sim.cia402_emulator",
        "--transport", transport, "--pace", pace, "--node", str(cia402_node(cfg)),
        "--period-s", repr(c.period_s), "--n", str(c.n),
        *(["--preset", plant.preset] if plant.preset else []),
        *(() if plant.friction else ("--no-friction",)),
        *(() if plant.current_lag else ("--no-current-lag",)),
        *(("--current-lag-s", repr(plant.current_lag_s))
          if plant.current_lag_s is not None else ()),
        *(("--encoder-noise-counts", repr(cfg.sim.encoder_noise_counts), "--seed",
           str(cfg.sim.seed)) if cfg.sim.encoder_noise_counts > 0 else ()),
        *(("--monitor",) if monitor else ()),
        *extra_args,
    ]


def _eds(cfg: RunConfig) -> Path | None:
    return None if cfg.drive.eds is None else cfg.resolve_path(cfg.drive.eds)


def open_client(cfg: RunConfig, bus: Any) -> DriveClient | Cia402Client:
    """The client of the configured protocol for the drive behind ``bus``."""
    if protocol_of(cfg) == "cia402":
        return open_cia402_client(bus, cia402_node(cfg), eds=_eds(cfg))
    return DriveClient(bus, node_id=cfg.bus.node_id)


def cia402_node(cfg: RunConfig) -> int:
    """The CANopen node id of the drive: ``drive.node_id``, else ``bus.node_id``."""
    node = cfg.drive.node_id
    return int(node if node is not None else cfg.bus.node_id)


def prepare_cia402(client: Cia402Client, cfg: RunConfig, *, reset_fault: bool = False) -> None:
    """CiA 402 bring-up (``drivers/CIA402.md``): heartbeat, fault check, SDO configuration
    read back, PDO mapping, NMT start, state machine to OPERATION ENABLED."""
    client.prepare(
        cfg.control.period_s,
        cfg.control.n,
        cfg.drive.torque_limit_nm,
        cfg.drive.watchdog_periods,
        heartbeat_timeout_s=cfg.drive.heartbeat_timeout_s,
        reset_fault=reset_fault,
    )


@contextlib.contextmanager
def cia402_lockstep(cfg: RunConfig, *, faults: Any = None) -> Iterator[tuple[Any, Any]]:
    """The configured plant behind an emulated CiA 402 drive in lockstep; yields (link, drive).

    The link (:class:`firmware_sim.cia402_lockstep.Cia402Lockstep`) stands in for the bus:
    :func:`open_client` on it gives a client paced on simulated time.
    """
    from firmware_sim.cia402 import Cia402Drive
    from firmware_sim.cia402_lockstep import Cia402Lockstep
    from hil.build.law import build_plant

    c = cfg.control
    encoder_plant = build_plant(cfg)  # a SimPlant: it has its encoder

    def make(clock: Any) -> Cia402Drive:
        return Cia402Drive(cia402_node(cfg), encoder_plant, clock=clock, period_s=c.period_s,
                           n=c.n, faults=faults)

    link = Cia402Lockstep(make)
    try:
        yield link, link.drive
    finally:
        link.close()
