"""The drive-protocol seam: ``[drive] protocol = "hil" | "cia402"``.

The runner asks this module for the client of the configured protocol and for its bring-up;
everything protocol-specific lives in ``drivers/`` (``drivers/client.py`` for the hil protocol,
``drivers/cia402/`` for CiA 402) and ``firmware_sim/``. Both clients present the interface
:class:`hil.loop.ControlLoop` uses, so one loop, one telemetry and one summary serve both.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from drivers.cia402.client import Cia402Client
from drivers.cia402.client import open_client as open_cia402_client
from drivers.client import DriveClient
from hil.config import RunConfig
from hil.factory import build_plant

__all__ = ["PROTOCOLS", "cia402_lockstep", "open_client", "prepare_cia402", "protocol_of"]

PROTOCOLS = ("hil", "cia402")


def protocol_of(cfg: RunConfig) -> str:
    """The configured drive protocol (``"hil"`` when the configuration predates the field)."""
    return str(getattr(cfg.drive, "protocol", "hil"))


def open_client(cfg: RunConfig, bus: Any) -> DriveClient | Cia402Client:
    """The client of the configured protocol for the drive behind ``bus``."""
    if protocol_of(cfg) == "cia402":
        return open_cia402_client(bus, _cia402_node(cfg), eds=getattr(cfg.drive, "eds", None))
    return DriveClient(bus, node_id=cfg.bus.node_id)


def _cia402_node(cfg: RunConfig) -> int:
    node = getattr(cfg.drive, "node_id", None)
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

    c = cfg.control
    encoder_plant = build_plant(cfg)  # a SimPlant: it has its encoder

    def make(clock: Any) -> Cia402Drive:
        return Cia402Drive(_cia402_node(cfg), encoder_plant, clock=clock, period_s=c.period_s,
                           n=c.n, faults=faults)

    link = Cia402Lockstep(make)
    try:
        yield link, link.drive
    finally:
        link.close()
