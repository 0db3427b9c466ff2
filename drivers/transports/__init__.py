"""Emulated CAN adapters for machines without kernel CAN.

- :class:`SlcanPtyEndpoint`: an slcan (Lawicel) USB-CAN adapter on a pseudo-terminal; the
  controller opens it with python-can's ``slcan`` interface, the emulator uses it as its bus.
- :class:`SocketcandHub`: a socketcand-compatible TCP server on 127.0.0.1 that joins any
  number of python-can ``socketcand`` clients and in-process participants into one bus.
- :class:`TappedBus`: copies a link's traffic to a monitor (a hub participant) so
  python-can's tools can watch the pty link while the controller uses it.

Only python-can, pyserial and the standard library are used.
"""

from drivers.transports.errors import (
    TransportClosed,
    TransportConfigError,
    TransportError,
    TransportTimeout,
)
from drivers.transports.slcan_pty import SlcanCounters, SlcanPtyEndpoint
from drivers.transports.socketcand_hub import HubBus, HubCounters, SocketcandHub
from drivers.transports.tap import TappedBus

__all__ = [
    "HubBus",
    "HubCounters",
    "SlcanCounters",
    "SlcanPtyEndpoint",
    "SocketcandHub",
    "TappedBus",
    "TransportClosed",
    "TransportConfigError",
    "TransportError",
    "TransportTimeout",
]
