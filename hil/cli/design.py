"""``hil design``: the control-design core from the command line.

Sub-commands (``--json`` makes the output machine-readable; polynomial coefficient lists
are ascending powers of z^-1, complex numbers are ``[re, im]`` pairs):

- ``limiting-zeros --relative-degree R --n N [--period T]``: the integers b_ik of
  Mizuno (2007) eq. (15), their zeros and which channels have unstable ones.
- ``ndelay --num "..." --den "..." --period T --n N [--dead-time S]``: the exact n-delay
  model (eqs. 5-8) and its limiting-zero factorization (eqs. 16-19).
- ``relocation-filter --num "..." --den "..." --period T``: Sogo's zero-relocation
  post-filter (eq. 22) and the pulse transfer functions without and with it.

Continuous transfer functions are given in descending powers of s, as scipy takes them.
Bad input exits with status 2 and one line on stderr naming every bad argument
(``--period: must be > 0 (got 0); --n: must be an integer in 1..64 (got '0')``).
"""

from __future__ import annotations

import argparse
import json
import re
import warnings
from collections.abc import Callable, Sequence
from math import factorial
from typing import Any

import numpy as np

from hil.cli import command_help
from hil.design.limiting_zeros import (
    MAX_RELATIVE_DEGREE,
    MAX_SUB_PERIODS,
    limiting_zero_coefficients,
    limiting_zero_model,
    limiting_zero_scale,
)
from hil.design.ndelay import continuous_tf, ndelay_model
from hil.design.poly import ComplexArray, FloatArray, pzeros
from hil.design.relocation import (
    PulseTransferFunction,
    filter_tf,
    filtered_pulse_tf,
    relocation_filter_for_plant,
    zoh_pulse_tf,
)
from hil.errors import DesignError

__all__ = ["register"]

_SPLIT = re.compile(r"[\s,]+")


def _coefficients(text: str) -> list[float]:
    """Parse ``"1 5"`` or ``"1,5"`` into floats."""
    parts = [p for p in _SPLIT.split(text.strip()) if p]
    if not parts:
        raise ValueError("empty coefficient list")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(
            f"cannot parse {text!r} as numbers separated by spaces or commas"
        ) from None
    if not all(np.isfinite(values)):
        raise ValueError(f"coefficients must be finite, got {text!r}")
    return values


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"not a number: {text!r}") from None
    if not np.isfinite(value):
        raise ValueError(f"must be finite, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _finite_float(text)
    if not value > 0.0:
        raise ValueError(f"must be > 0 (got {text})")
    return value


def _nonnegative(text: str) -> float:
    value = _finite_float(text)
    if value < 0.0:
        raise ValueError(f"must be >= 0 (got {text})")
    return value


def _int_in(lo: int, hi: int) -> Callable[[str], int]:
    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = lo - 1
        if not lo <= value <= hi:
            raise ValueError(f"must be an integer in {lo}..{hi} (got {text!r})")
        return value

    return convert


def _checked(args: argparse.Namespace, **converters: Callable[[str], Any]) -> list[str]:
    """Convert every argument named in ``converters`` in place; the problems, one each."""
    problems = []
    for name, convert in converters.items():
        raw = getattr(args, name)
        if raw is None:
            continue
        try:
            setattr(args, name, convert(raw))
        except ValueError as err:
            problems.append(f"--{name.replace('_', '-')}: {err}")
            setattr(args, name, None)
    return problems


def _refuse(problems: list[str]) -> None:
    if problems:
        raise DesignError("; ".join(problems))


def _complex_list(values: ComplexArray) -> list[list[float]]:
    ordered = sorted(np.asarray(values, dtype=np.complex128), key=lambda z: (z.real, z.imag))
    return [[float(z.real), float(z.imag)] for z in ordered]


def _fmt_complex(values: ComplexArray) -> str:
    items = []
    for re_, im in _complex_list(values):
        items.append(f"{re_:.6g}" if abs(im) < 1e-12 else f"{re_:.6g}{im:+.6g}j")
    return ", ".join(items) if items else "(none)"


def _fmt_poly(p: FloatArray) -> str:
    return " ".join(f"{c:.6g}" for c in p)


def _unstable(zeros: ComplexArray) -> bool:
    return bool(np.any(np.abs(zeros) >= 1.0 - 1e-12))


def _emit(payload: dict[str, Any], as_json: bool, lines: Sequence[str]) -> None:
    if as_json:
        print(json.dumps(payload, allow_nan=False))
    else:
        print("\n".join(lines))


def _guarded(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Turn numerical failures (overflow, singular matrices) into a one-line DesignError."""

    def run(args: argparse.Namespace) -> int:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", RuntimeWarning)
                with np.errstate(over="raise", invalid="raise", divide="raise"):
                    return fn(args)
        except (FloatingPointError, RuntimeWarning, np.linalg.LinAlgError, OverflowError) as err:
            raise DesignError(f"numerical failure: {err}") from err
        except (TypeError, ValueError) as err:
            if isinstance(err, DesignError):
                raise
            raise DesignError(str(err)) from err

    return run


def _series_text(r: int) -> str:
    terms = ["b_i0", "b_i1 z^-1"][:r]
    if r == 3:
        terms.append("b_i2 z^-2")
    elif r > 3:
        terms += ["...", f"b_i{r - 1} z^-{r - 1}"]
    return " + ".join(terms)


def _limiting_zeros(args: argparse.Namespace) -> int:
    _refuse(_checked(
        args,
        relative_degree=_int_in(1, MAX_RELATIVE_DEGREE),
        n=_int_in(1, MAX_SUB_PERIODS),
        period=_positive,
    ))
    r, n = args.relative_degree, args.n
    rows = limiting_zero_coefficients(r, n)
    denominator = n**r * factorial(r)
    if args.period is None:
        scale = 1.0 / denominator
        scale_text = f"T^{r}/{denominator}"
    else:
        scale = limiting_zero_scale(r, n, args.period)
        scale_text = f"T^{r}/{denominator} = {scale:.6g} (T = {args.period:g} s)"
    zeros = [pzeros(np.array(row, dtype=np.float64)) for row in rows]
    unstable = [_unstable(z) for z in zeros]
    lines = [
        f"n-delay limiting zeros, relative degree r = {r}, n = {n} (Mizuno 2007, eqs. 14-15)",
        f"B_iL(z^-1) = {scale_text} * ({_series_text(r)})",
    ]
    for i, (row, z, bad) in enumerate(zip(rows, zeros, unstable, strict=True), start=1):
        flag = "UNSTABLE" if bad else "stable"
        lines.append(
            f"  B_{i}L: [{' '.join(str(b) for b in row)}]  zeros: {_fmt_complex(z)}  {flag}"
        )
    bad_channels = [i for i, bad in enumerate(unstable, start=1) if bad]
    lines.append("unstable channels: " + (", ".join(f"u_{i}" for i in bad_channels) or "none"))
    payload = {
        "relative_degree": r,
        "n": n,
        "period_s": args.period,
        "scale": scale,
        "scale_denominator": denominator,
        "coefficients": rows,
        "zeros": [_complex_list(z) for z in zeros],
        "unstable": unstable,
    }
    _emit(payload, args.json, lines)
    return 0


def _plant_args(args: argparse.Namespace) -> list[str]:
    """--num, --den (a strictly proper G(s)) and --period."""
    problems = _checked(args, num=_coefficients, den=_coefficients, period=_positive)
    if args.num is not None and args.den is not None:
        try:
            continuous_tf(args.num, args.den)
        except DesignError as err:
            problems.append(str(err))
    return problems


def _ndelay(args: argparse.Namespace) -> int:
    from hil.config.run import MAX_DELAY_PERIODS

    problems = _plant_args(args)
    problems += _checked(args, n=_int_in(1, MAX_SUB_PERIODS), dead_time=_nonnegative)
    if args.period is not None and args.dead_time is not None:
        if args.dead_time > MAX_DELAY_PERIODS * args.period:
            problems.append(
                f"--dead-time: at most {MAX_DELAY_PERIODS} periods of --period "
                f"({MAX_DELAY_PERIODS * args.period:g} s; got {args.dead_time:g} s)"
            )
    _refuse(problems)
    model = ndelay_model(args.num, args.den, args.period, args.n, dead_time_s=args.dead_time)
    r = model.relative_degree
    if r is None:  # pragma: no cover - ndelay_model always sets it
        raise DesignError("relative degree unknown")
    lz = limiting_zero_model(model, r)
    zeros = model.zeros()
    lines = [
        f"exact {model.n}-delay model, T = {model.period_s:g} s, d = {model.delay_periods}, "
        f"r = {r} (Mizuno 2007, eqs. 5-8; ascending powers of z^-1)",
        f"A(z^-1): {_fmt_poly(model.a)}",
    ]
    for j in range(model.n):
        lines += [
            f"B_{j + 1}(z^-1): {_fmt_poly(model.b[j])}",
            f"  zeros: {_fmt_complex(zeros[j])}{'  UNSTABLE' if _unstable(zeros[j]) else ''}",
            f"  B_{j + 1}N: {_fmt_poly(lz.b_n[j])}   B_{j + 1}L: {_fmt_poly(lz.b_l[j])}",
        ]
    lines.append(f"relative residual ||B_e|| / ||B|| (eq. 18): {lz.relative_residual:.3e}")
    payload = {
        "period_s": model.period_s,
        "n": model.n,
        "delay_periods": model.delay_periods,
        "dead_time_s": args.dead_time,
        "relative_degree": r,
        "a": model.a.tolist(),
        "b": [bj.tolist() for bj in model.b],
        "zeros": [_complex_list(z) for z in zeros],
        "b_n": [p.tolist() for p in lz.b_n],
        "b_l": [p.tolist() for p in lz.b_l],
        "b_e": [p.tolist() for p in lz.b_e],
        "residual": lz.relative_residual,
    }
    _emit(payload, args.json, lines)
    return 0


def _tf_payload(h: PulseTransferFunction) -> dict[str, Any]:
    return {"gain": h.gain, "zeros": _complex_list(h.zeros), "poles": _complex_list(h.poles)}


def _tf_line(label: str, h: PulseTransferFunction) -> str:
    return (
        f"{label}: gain {h.gain:.8g}, zeros {_fmt_complex(h.zeros)}, poles {_fmt_complex(h.poles)}"
    )


def _relocation(args: argparse.Namespace) -> int:
    _refuse(_plant_args(args))
    q, p = relocation_filter_for_plant(args.num, args.den, args.period)
    fn, fd = filter_tf(q, p)
    plain = zoh_pulse_tf(args.num, args.den, args.period)
    filtered = filtered_pulse_tf(args.num, args.den, args.period, q, p)
    lines = [
        f"zero-relocation filter (Sogo eq. 22), tau = {args.period:g} s",
        f"q = {q:.8g}, p = {p:.8g}",
        f"C(s) = (s {-q:+.8g}) / (s {-p:+.8g})",
        _tf_line("H(z) without filter", plain),
        _tf_line("H(z) with filter   ", filtered),
    ]
    payload = {
        "period_s": args.period,
        "q": q,
        "p": p,
        "filter": {"num": fn.tolist(), "den": fd.tolist()},
        "unfiltered": _tf_payload(plain),
        "filtered": _tf_payload(filtered),
    }
    _emit(payload, args.json, lines)
    return 0


def _add_plant_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--num", required=True, help='numerator of G(s), descending powers of s, e.g. "1 5"'
    )
    parser.add_argument(
        "--den",
        required=True,
        help='denominator of G(s), descending powers of s, e.g. "1 10 35 50 24"',
    )
    parser.add_argument("--period", required=True, help="sampling period T, seconds (> 0)")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``hil design`` and its sub-commands to the top-level parser."""
    parser = subparsers.add_parser(
        "design",
        help=command_help("design"),
        description=(
            "Control design from the command line: n-delay limiting zeros (Mizuno 2007 "
            "eq. 15), exact n-delay models (eqs. 5-8) and Sogo's zero-relocation filter "
            "(eq. 22). Polynomials in z^-1 are printed in ascending powers; --json output "
            "writes complex numbers as [re, im]."
        ),
    )
    sub = parser.add_subparsers(dest="design_command", metavar="WHAT")
    sub.required = True

    lz = sub.add_parser("limiting-zeros", help="n-delay limiting zeros b_ik (Mizuno 2007, eq. 15)")
    lz.add_argument("--relative-degree", "-r", required=True, help="r >= 1")
    lz.add_argument("--n", required=True, help="sub-period inputs per period, >= 1")
    lz.add_argument(
        "--period",
        default=None,
        help="T in seconds; if given, 'scale' is (T/n)^r/r!, else the coefficient of T^r",
    )
    lz.add_argument("--json", action="store_true", help="machine-readable output")
    lz.set_defaults(func=_guarded(_limiting_zeros))

    nd = sub.add_parser("ndelay", help="exact n-delay model and its limiting-zero factorization")
    _add_plant_args(nd)
    nd.add_argument("--n", required=True, help="sub-period inputs per period, >= 1")
    nd.add_argument("--dead-time", default="0", help="input dead time, seconds (>= 0)")
    nd.add_argument("--json", action="store_true", help="machine-readable output")
    nd.set_defaults(func=_guarded(_ndelay))

    rf = sub.add_parser(
        "relocation-filter", help="Sogo's zero-relocation post-filter for a 2nd-order plant"
    )
    _add_plant_args(rf)
    rf.add_argument("--json", action="store_true", help="machine-readable output")
    rf.set_defaults(func=_guarded(_relocation))
