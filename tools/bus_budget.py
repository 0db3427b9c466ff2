"""Print how many axes fit on one bus for each protocol and n (the table of docs/multi_axis.md).

Every figure comes from :mod:`hil.realtime.busload` (worst-case bit stuffing, the 80 % limit).

Usage::

    .venv/bin/python tools/bus_budget.py                          # T = 2 ms, 1 Mbit/s, n = 1..4
    .venv/bin/python tools/bus_budget.py --period-s 0.001 --bitrate 500000 --n 1 2 8
    .venv/bin/python tools/bus_budget.py --json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass

from drivers.cia402.objects import interpolation_period
from hil.errors import ParameterError
from hil.realtime.busload import LOAD_LIMIT, PROTOCOLS, bus_load, max_axes


def cia402_cycle_problem(period_s: float, n: int) -> str | None:
    """Why CiA 402 cannot run T/n (not a whole µs 0x1006 and 0x60C2 express), or None."""
    cycle_us = period_s * 1e6 / n
    if abs(cycle_us - round(cycle_us)) > 1e-6:
        return f"T/n = {cycle_us:.2f} µs is not a whole µs"
    try:
        interpolation_period(round(cycle_us))
    except ValueError as err:
        return str(err)
    return None


@dataclass(frozen=True)
class Row:
    """The figures of one protocol and n: one axis, and the most axes that fit."""

    protocol: str
    n: int
    frames_per_period_per_axis: float
    shared_frames_per_period: float
    load_one_axis: float
    axes_fit: int
    load_at_fit: float | None
    needs_fd: bool
    note: str | None


def rows(period_s: float, bitrate_bps: int, ns: list[int]) -> list[Row]:
    """One row per protocol and n."""
    out: list[Row] = []
    for protocol in PROTOCOLS:
        for n in ns:
            one = bus_load(1, protocol, n, period_s, bitrate_bps)
            two = bus_load(2, protocol, n, period_s, bitrate_bps)  # a group: its shared frames
            fit = max_axes(protocol, n, period_s, bitrate_bps)
            full = bus_load(fit, protocol, n, period_s, bitrate_bps) if fit else None
            out.append(Row(
                protocol, n, float(one.frames_per_period_per_axis),
                float(two.frames_per_period - 2 * two.frames_per_period_per_axis),
                float(one.load),
                fit, float(full.load) if full else None, one.needs_fd,
                cia402_cycle_problem(period_s, n) if protocol == "cia402" else None))
    return out


def markdown(table: list[Row], period_s: float, bitrate_bps: int) -> str:
    """The table as markdown (what docs/multi_axis.md shows)."""
    lines = [
        f"T = {period_s * 1e3:g} ms, {bitrate_bps / 1e6:g} Mbit/s, worst-case stuffing, "
        f"limit {float(LOAD_LIMIT) * 100:g} %:",
        "",
        "| protocol | n | frames/period per axis | shared frames/period | load of 1 axis | "
        "axes that fit | load with them | note |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in table:
        notes = []
        if r.needs_fd:
            notes.append("CAN FD bus (SetpointFD)")
        if r.note:
            notes.append(f"refused by the configuration: {r.note}")
        at_fit = "—" if r.load_at_fit is None else f"{r.load_at_fit * 100:.1f} %"
        lines.append(
            f"| {r.protocol} | {r.n} | {r.frames_per_period_per_axis:.2f} | "
            f"{r.shared_frames_per_period:.2f} | {r.load_one_axis * 100:.1f} % | {r.axes_fit} | "
            f"{at_fit} | {'; '.join(notes)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--period-s", type=float, default=0.002, help="control period T (2 ms)")
    ap.add_argument("--bitrate", type=int, default=1_000_000, help="nominal bitrate, bit/s")
    ap.add_argument("--n", type=int, nargs="+", default=[1, 2, 3, 4], help="sub-periods")
    ap.add_argument("--json", action="store_true", help="the rows as JSON")
    args = ap.parse_args(argv)
    try:
        table = rows(args.period_s, args.bitrate, args.n)
    except ParameterError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps([asdict(r) for r in table], indent=1))
    else:
        print(markdown(table, args.period_s, args.bitrate))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
