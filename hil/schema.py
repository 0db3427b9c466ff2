"""The vocabulary configuration sections are declared in, and the one error format.

A configuration section is a frozen :func:`section` dataclass whose fields carry their type,
default and bounds in one annotation (pydantic v2 validates them)::

    @section
    class TimingConfig:
        overrun_k: Annotated[Int, Field(ge=1)] = 3

The scalar types here are *strict* (TOML ``1`` is not a bool, ``"1"`` is not a number, a
float is not an int) and finite; lists become tuples. Checks that involve several fields of a
section go in a ``check(self)`` method yielding ``(field, message)`` pairs (see
:func:`section_checks`); they run once the section's own fields are valid.

:func:`validate` turns every problem of a document into one line ``dotted.name: message``,
e.g. ``control.period_s: must be > 0 (got -0.1)``, and unknown keys into
``control.tpyo: unknown key``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import fields, is_dataclass
from typing import Annotated, Any, Protocol, TypeVar, cast, dataclass_transform

import pydantic
from pydantic import AfterValidator, ConfigDict, Field, Strict, TypeAdapter
from pydantic.dataclasses import dataclass as _pydantic_dataclass

from hil.errors import ConfigError

__all__ = [
    "Bool",
    "Float",
    "Floats",
    "Int",
    "NonNegFloat",
    "PosFloat",
    "Str",
    "Unbounded",
    "check_stable",
    "section",
    "section_checks",
    "validate",
]

#: A finite number (TOML integer or float; not a bool, not a string).
Float = Annotated[float, Strict(), Field(allow_inf_nan=False)]
#: A finite number > 0 / >= 0.
PosFloat = Annotated[Float, Field(gt=0.0)]
NonNegFloat = Annotated[Float, Field(ge=0.0)]
#: A number that may be ``inf`` (TOML ``inf``), never NaN: an open bound.
Unbounded = Annotated[float, Strict(), AfterValidator(lambda v: _not_nan(v))]
#: An integer (not a float, not a bool).
Int = Annotated[int, Strict()]
#: true or false.
Bool = Annotated[bool, Strict()]
#: A string.
Str = Annotated[str, Strict()]
#: A list of finite numbers (stored as a tuple).
Floats = tuple[Float, ...]

_SECTION_CONFIG = ConfigDict(extra="forbid", revalidate_instances="never")

_T = TypeVar("_T")


def _not_nan(v: float) -> float:
    if math.isnan(v):
        raise ValueError("must be a number, not NaN")
    return v


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, Field))
def section(cls: type[_T]) -> type[_T]:
    """Declare a configuration section: a frozen dataclass, validated, unknown keys refused.

    Built directly (``EstimatorOptions(p0=-1.0)``, ``dataclasses.replace``) a bad field raises
    :class:`hil.errors.ConfigError` naming every bad field, like a file does.
    """
    out = _pydantic_dataclass(frozen=True, config=_SECTION_CONFIG)(cls)
    validated_init = out.__init__

    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        try:
            validated_init(self, *args, **kwargs)
        except pydantic.ValidationError as err:
            lines = errors_of(err, cls.__name__)
            raise ConfigError("; ".join(lines)) from None

    __init__.__doc__ = validated_init.__doc__
    out.__init__ = __init__  # type: ignore[method-assign]
    return cast("type[_T]", out)


def check_stable(name: str, coeffs: tuple[float, ...]) -> str | None:
    """Why the monic polynomial ``coeffs`` (ascending powers of z^-1) is not stable, or None.

    Stable: every root in z of z^k (c_0 + c_1 z^-1 + ... + c_k z^-k) lies strictly inside the
    unit circle.
    """
    import numpy as np

    if len(coeffs) < 2:
        return None
    roots = np.roots(np.asarray(coeffs, dtype=float))
    radius = float(np.max(np.abs(roots)))
    if radius < 1.0:
        return None
    return (
        f"{name} must be stable: its roots in z must lie inside the unit circle "
        f"(largest |root| = {radius:.4g})"
    )


class _Checked(Protocol):
    def check(self) -> Iterator[tuple[str, str]]: ...


def section_checks(obj: Any, prefix: str) -> Iterator[str]:
    """Run ``check()`` of ``obj`` and of every section nested in it; dotted error lines."""
    if not (is_dataclass(obj) and not isinstance(obj, type)):
        return
    for f in fields(obj):
        yield from section_checks(getattr(obj, f.name), f"{prefix}.{f.name}")
    check: Callable[[], Iterator[tuple[str, str]]] | None = getattr(obj, "check", None)
    if check is not None:
        for key, message in check():
            yield f"{prefix}.{key}: {message}" if key else f"{prefix}: {message}"


_OPS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", ">="),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "<="),
}
_KINDS = {
    "float_type": "must be a number",
    "int_type": "must be an integer",
    "bool_type": "must be true or false",
    "string_type": "must be a string",
    "tuple_type": "must be a list",
    "list_type": "must be a list",
    "finite_number": "must be finite",
    "dataclass_type": "must be a table",
    "dict_type": "must be a table",
    "missing": "required",
    "unexpected_keyword_argument": "unknown key",
}


def _got(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _message(err: Mapping[str, Any]) -> str:
    kind = err["type"]
    ctx = err.get("ctx") or {}
    if kind in _OPS:
        key, op = _OPS[kind]
        return f"must be {op} {ctx[key]:g} (got {_got(err['input'])})"
    if kind == "literal_error":
        return f"must be one of {ctx['expected']} (got {_got(err['input'])})"
    if kind in ("too_short", "too_long"):
        return f"{err['msg'].lower()}"
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    if kind == "enum":
        return f"must be one of {ctx['expected']} (got {_got(err['input'])})"
    text = _KINDS.get(kind, err["msg"])
    if kind in ("missing", "unexpected_keyword_argument"):
        return text
    return f"{text} (got {_got(err['input'])})"


def _dotted(loc: tuple[Any, ...]) -> str:
    """``('control', 'a_star', 2)`` -> ``control.a_star[2]``; union member tags dropped."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif isinstance(part, str) and part.isidentifier():
            out += f".{part}" if out else part
        # else: the tag pydantic gives a member of a union ('tuple[float, ...]'): no field
    return out


def errors_of(err: pydantic.ValidationError, prefix: str = "") -> list[str]:
    """One ``dotted.name: message`` line per problem (a union's alternatives joined by 'or')."""
    merged: dict[str, list[str]] = {}
    for e in err.errors():
        name = _dotted(tuple(e["loc"]))
        if prefix:
            name = f"{prefix}.{name}" if name else prefix
        msgs = merged.setdefault(name, [])
        m = _message(e)
        if m not in msgs:
            msgs.append(m)
    for name in [n for n in merged if n]:
        deeper = any(o.startswith((name + "[", name + ".")) for o in merged)
        if deeper and all(m.startswith("must be a") for m in merged[name]):
            del merged[name]  # a union: the list member's own errors say more
    return [f"{name}: {_either(m)}" if name else _either(m) for name, m in merged.items()]


def _either(messages: list[str]) -> str:
    """Join a union's messages: 'must be a number or a list (got x)'."""
    if len(messages) == 1:
        return messages[0]
    tails = {m[m.rfind(" (got ") :] for m in messages if " (got " in m}
    if len(tails) == 1 and all(m.startswith("must be ") and " (got " in m for m in messages):
        (tail,) = tails
        parts = [m[len("must be ") : m.rfind(" (got ")] for m in messages]
        return "must be " + " or ".join(parts) + tail
    return " or ".join(messages)


_ADAPTERS: dict[type, TypeAdapter[Any]] = {}


def validate(cls: type[_T], data: Any, prefix: str = "") -> tuple[_T | None, list[str], set[str]]:
    """Validate ``data`` as ``cls``: (the object or None, the error lines, the bad keys).

    When some keys are bad (unknown, or a bad value), the object is also built without them
    (their defaults instead), so that the caller can still run the section's checks on the
    rest; the errors are returned all the same, and the bad keys: a check message that names
    one of them judged its default, not the file, and is to be dropped.
    """
    adapter = _ADAPTERS.get(cls)
    if adapter is None:
        adapter = _ADAPTERS[cls] = TypeAdapter(cls)
    try:
        return adapter.validate_python(data), [], set()
    except pydantic.ValidationError as err:
        lines = errors_of(err, prefix)
        bad = {e["loc"][0] for e in err.errors() if e["loc"] and isinstance(e["loc"][0], str)}
    if not isinstance(data, Mapping) or not bad:
        return None, lines, bad
    try:
        return adapter.validate_python({k: v for k, v in data.items() if k not in bad}), lines, bad
    except pydantic.ValidationError:
        return None, lines, bad
