"""A bus whose traffic is copied to a monitor bus, so tools can watch a point-to-point link.

An slcan pty has exactly one host (the controller). To let ``python -m can.logger`` or
``python -m can.viewer`` watch that link at the same time, the emulator wraps its endpoint::

    hub = SocketcandHub()
    bus = TappedBus(SlcanPtyEndpoint(), hub.local_bus(listen=False))

Every frame the emulator sends or receives through ``bus`` is also sent to the monitor (the
hub's socketcand clients see it). The copy is one-way: frames sent by watchers do not reach the
emulator. A monitor that refuses a frame (socketcand cannot carry remote frames) never
disturbs the primary link; refusals are counted.
"""

from __future__ import annotations

from typing import Any

import can

__all__ = ["TappedBus"]


class TappedBus(can.BusABC):
    """``primary`` with every sent and received frame copied to ``monitor``.

    Parameters
    ----------
    primary : can.BusABC
        The real link (e.g. a :class:`~drivers.transports.SlcanPtyEndpoint`).
    monitor : can.BusABC
        Where copies go (e.g. ``SocketcandHub.local_bus(listen=False)``).
    can_filters : can.typechecking.CanFilters or None
        Filters for this bus's ``recv``; the monitor still sees every frame.
    **kwargs : Any
        Passed to :class:`can.BusABC`.

    Attributes
    ----------
    monitor_errors : int
        Frames the monitor refused (never raised to the caller).
    """

    def __init__(
        self,
        primary: can.BusABC,
        monitor: can.BusABC,
        *,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        self.primary = primary
        self.monitor = monitor
        self.monitor_errors = 0
        self.channel: str = str(getattr(primary, "channel", primary.channel_info))
        self.channel_info = f"{primary.channel_info} (tapped to {monitor.channel_info})"
        self._can_protocol = primary.protocol
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    def _copy(self, msg: can.Message) -> None:
        try:
            self.monitor.send(msg)
        except can.CanError:
            self.monitor_errors += 1

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the primary bus, then copy to the monitor (only if the primary took it)."""
        self.primary.send(msg, timeout)
        self._copy(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self.primary.recv(timeout)
        if msg is not None:
            self._copy(msg)
        return msg, False

    def fileno(self) -> int:
        """The primary bus's file descriptor."""
        return self.primary.fileno()

    def shutdown(self) -> None:
        """Shut down the monitor and the primary bus."""
        if self._is_shutdown:
            return
        super().shutdown()
        self.monitor.shutdown()
        self.primary.shutdown()
