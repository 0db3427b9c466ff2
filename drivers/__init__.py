"""drivers: the wire. Protocol (DBC + codec), opening a python-can bus, the host-side drive client."""
