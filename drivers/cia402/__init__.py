"""CiA 402 servo drives over CANopen (cyclic synchronous torque), on the ``canopen`` library.

See ``drivers/CIA402.md`` for the timing contract. :class:`Cia402Client` presents the
interface of :class:`drivers.client.DriveClient` that the controller loop uses.
"""

from drivers.cia402.client import Cia402Client, Cia402Counters, Cia402Fault
from drivers.cia402.objects import DEFAULT_EDS, PowerState

__all__ = ["DEFAULT_EDS", "Cia402Client", "Cia402Counters", "Cia402Fault", "PowerState"]
