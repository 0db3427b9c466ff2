"""Render a resolved configuration as TOML text for the recording's config document.

The standard library reads TOML (``tomllib``) but does not write it; the configuration is
a tree of tables, strings, numbers, booleans and arrays, which is all this emits. Values
TOML cannot express (``None``) are left out; unknown objects are written as their ``str``.
``tomllib.loads(to_toml(cfg)) == cfg`` for every such tree (tested).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["to_toml"]

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(key: object) -> str:
    text = str(key)
    return text if _BARE_KEY.match(text) else json.dumps(text, ensure_ascii=False)


def _value(value: Any) -> str:
    if hasattr(value, "item") and callable(value.item) and not isinstance(value, Mapping):
        try:  # numpy scalars (and 0-d arrays) to their Python value
            value = value.item()
        except (TypeError, ValueError):
            value = value.tolist()
    if hasattr(value, "tolist") and callable(value.tolist):  # numpy arrays
        value = value.tolist()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, Mapping):
        items = [f"{_key(k)} = {_value(v)}" for k, v in value.items() if v is not None]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    if isinstance(value, Sequence | set | frozenset):
        return "[" + ", ".join(_value(v) for v in value if v is not None) + "]"
    return json.dumps(str(value), ensure_ascii=False)


def _table(lines: list[str], prefix: tuple[str, ...], table: Mapping[Any, Any]) -> None:
    scalars = [(k, v) for k, v in table.items() if v is not None and not isinstance(v, Mapping)]
    subtables = [(k, v) for k, v in table.items() if isinstance(v, Mapping)]
    if prefix and (scalars or not subtables):
        if lines:
            lines.append("")
        lines.append("[" + ".".join(prefix) + "]")
    for key, value in scalars:
        lines.append(f"{_key(key)} = {_value(value)}")
    for key, value in subtables:
        _table(lines, (*prefix, _key(key)), value)


def to_toml(config: Mapping[str, Any]) -> str:
    """Serialize a nested mapping as a TOML document.

    Parameters
    ----------
    config : Mapping
        Tables are mappings; leaves are str, int, float (incl. inf/nan), bool, sequences
        of those (inline), numpy scalars/arrays. ``None`` values are omitted.

    Returns
    -------
    str
        TOML text ending in a newline.
    """
    lines: list[str] = []
    _table(lines, (), config)
    return "\n".join(lines) + "\n"
