"""What the real-time loop needs from a drive client, whatever protocol is under it.

:class:`drivers.client.DriveClient` (our protocol) and :class:`drivers.cia402.Cia402Client`
(CiA 402 over CANopen) both satisfy :class:`DriveLink`; :class:`hil.realtime.loop.ControlLoop` and
its
telemetry are typed against it, so mypy checks each client against what the loop calls.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from drivers.protocol import Feedback

__all__ = ["DriveLink", "LinkCounters"]


class LinkCounters(Protocol):
    """The bus counters the loop's telemetry logs (cumulative)."""

    tx: int
    rx: int
    crc_errors: int
    bad_frames: int
    stale_feedback: int
    lost_feedback: int


class DriveLink(Protocol):
    """One period's exchange with the drive, and torque-off on every exit path."""

    @property
    def counters(self) -> LinkCounters:
        """Frames sent and seen (see :class:`LinkCounters`)."""
        ...

    @property
    def state(self) -> int | None:
        """Last drive state seen (a :class:`drivers.protocol.DriveState`), None before."""
        ...

    @property
    def position_counts(self) -> int | None:
        """Encoder position of the last accepted Feedback, counts; None before."""
        ...

    @property
    def periods_elapsed(self) -> int:
        """Drive periods from the previously accepted Feedback to the last one: 1 normally,
        k + 1 after k lost (or rejected) Feedbacks. The loop steps the law through the
        missing periods without a measurement
        (:meth:`hil.realtime.controller.Controller.step_missing`)
        so the reference and the delay bookkeeping stay on the drive's period grid."""
        ...

    @property
    def clock_shifts(self) -> int:
        """Times the period grid moved on the host's clock (cumulative): a CiA 402 client
        moves its SYNC schedule when the host stalled instead of bursting SYNCs; the loop
        then re-learns the boundary phase, so the periods after a slip are not counted as
        late. 0 for a drive that is the clock master (our protocol)."""
        ...

    def recv_feedback(self, timeout_s: float) -> Feedback:
        """The next accepted Feedback of the period boundary (raises on timeout or fault)."""
        ...

    def send_setpoint(self, seq: int, torques_nm: Sequence[float]) -> tuple[int, ...]:
        """Send the period's n torques; returns them in the wire's units as sent."""
        ...

    def send_heartbeat(self) -> None:
        """The host's heartbeat (the drive's consumer watchdog)."""
        ...

    def torque_off(self, timeout_s: float = 0.05, attempts: int = 2) -> bool:
        """Remove torque; whether the drive acknowledged. Never raises."""
        ...
