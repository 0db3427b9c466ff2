"""drivers: the wire.

The protocol (DBC and codec), opening a python-can bus, and the host-side drive client.
"""
