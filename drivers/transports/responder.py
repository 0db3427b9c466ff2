"""Serve an emulated adapter from its own process with a pluggable responder.

Used by the cross-process tests and ``tools/bench_transport.py``; the drive emulator can be
plugged in the same way. A *responder* is a function ``responder(bus, stop)`` that works on
the device-side bus until the :class:`threading.Event` ``stop`` is set.

Run as::

    python -m drivers.transports.responder --transport slcan
    python -m drivers.transports.responder --transport socketcand --responder pkg.mod:func

The process prints one JSON line describing the endpoint (``{"transport": "slcan",
"channel": "/dev/pts/3"}`` or ``{"transport": "socketcand", "host": ..., "port": ...,
"channel": "vcan0"}``), then serves until its standard input reaches end of file.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import threading
from collections.abc import Callable, Sequence

import can

from drivers.transports.errors import TransportClosed, TransportConfigError

__all__ = ["Responder", "echo_responder", "load_responder", "main", "serve"]

#: ``responder(bus, stop)``: serve ``bus`` until ``stop`` is set.
Responder = Callable[[can.BusABC, threading.Event], None]


def echo_responder(bus: can.BusABC, stop: threading.Event) -> None:
    """Send every received frame straight back, unchanged, until ``stop`` is set.

    Parameters
    ----------
    bus : can.BusABC
        The device-side bus.
    stop : threading.Event
        Set to end the loop (checked at least every 50 ms).
    """
    while not stop.is_set():
        try:
            msg = bus.recv(0.05)
        except TransportClosed:
            return
        if msg is None:
            continue
        reply = can.Message(
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_fd=msg.is_fd,
            bitrate_switch=msg.bitrate_switch,
            dlc=msg.dlc,
            data=msg.data,
            check=False,
        )
        try:
            bus.send(reply)
        except TransportClosed:
            return
        except can.CanError:  # host not reading: the reply is lost, as on a real bus
            continue


def load_responder(spec: str) -> Responder:
    """Import a responder named ``"package.module:function"``.

    Raises
    ------
    TransportConfigError
        If the spec is malformed or does not name a callable.
    """
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise TransportConfigError(f"responder must be 'module:function', got {spec!r}")
    func = getattr(importlib.import_module(module_name), attr, None)
    if not callable(func):
        raise TransportConfigError(f"{spec!r} is not a callable")
    return func


def serve(transport: str, responder: Responder, *, stop: threading.Event) -> None:
    """Open a device-side endpoint, print how to reach it, run ``responder`` until ``stop``.

    Parameters
    ----------
    transport : {"slcan", "socketcand"}
        Which emulated adapter to open.
    responder : Responder
        The device-side behaviour.
    stop : threading.Event
        Ends the responder; the endpoint is then shut down.
    """
    if transport == "slcan":
        from drivers.transports.slcan_pty import SlcanPtyEndpoint

        endpoint = SlcanPtyEndpoint()
        try:
            print(json.dumps({"transport": "slcan", "channel": endpoint.channel}), flush=True)
            responder(endpoint, stop)
        finally:
            endpoint.shutdown()
    elif transport == "socketcand":
        from drivers.transports.socketcand_hub import SocketcandHub

        with SocketcandHub() as hub:
            host, port = hub.address
            info = {"transport": "socketcand", "host": host, "port": port, "channel": hub.channel}
            bus = hub.local_bus()
            try:
                print(json.dumps(info), flush=True)
                responder(bus, stop)
            finally:
                bus.shutdown()
    else:
        raise TransportConfigError(f"unknown transport {transport!r}")


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry: serve until standard input closes. Returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m drivers.transports.responder")
    parser.add_argument("--transport", choices=("slcan", "socketcand"), required=True)
    parser.add_argument(
        "--responder",
        default="drivers.transports.responder:echo_responder",
        help="module:function taking (bus, stop_event)",
    )
    args = parser.parse_args(argv)
    try:
        responder = load_responder(args.responder)
    except (TransportConfigError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _watch_stdin() -> None:
        sys.stdin.buffer.read()  # returns at end of file
        stop.set()

    threading.Thread(target=_watch_stdin, name="stdin-eof", daemon=True).start()
    serve(args.transport, responder, stop=stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
