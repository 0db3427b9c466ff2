"""A run configuration read, validated and built once: what every command loads a run file with.

:mod:`hil.config.run` validates the fields; here the law, the plant and the reference are
also built (:func:`hil.build.law.check_build`, about 50 ms), so their errors are reported when
the file is read, in the same one-error format, and a configuration that loads is one that
runs.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hil.build.law import check_build
from hil.config.run import RunConfig, config_error, load_fields, parse_fields
from hil.config.run import config_problems as field_problems

__all__ = ["config_problems", "load_config", "parse_config"]


def _built(cfg: RunConfig) -> RunConfig:
    errors = check_build(cfg)
    if errors:
        raise config_error(cfg.source, errors)
    return cfg


def config_problems(
    mapping: Mapping[str, Any],
    *,
    source: str = "<mapping>",
    base_dir: str | Path = ".",
    build: bool = True,
) -> tuple[RunConfig | None, list[str]]:
    """:func:`parse_config` without the raise: (the configuration or None, the problems).

    For a caller that reports the problems of several configurations together (a multi-axis
    file, :mod:`hil.multiaxis.config`).
    """
    cfg, errors = field_problems(mapping, source=source, base_dir=base_dir)
    if cfg is None or not build:
        return cfg, errors
    errors = check_build(cfg)
    return (None, errors) if errors else (cfg, [])


def parse_config(
    mapping: Mapping[str, Any],
    *,
    source: str = "<mapping>",
    base_dir: str | Path = ".",
    build: bool = True,
) -> RunConfig:
    """Validate a parsed TOML mapping into a :class:`~hil.config.run.RunConfig` and build it.

    ``build`` False only for a caller that builds the law, the plant and the reference itself
    right after (a batch of many cases) and reports its own errors.

    Raises
    ------
    ConfigError
        Naming every bad field, one per line (``section.key: problem``); when the fields are
        good, every problem found while building.
    """
    cfg = parse_fields(mapping, source=source, base_dir=base_dir)
    return _built(cfg) if build else cfg


def load_config(path: str | Path) -> RunConfig:
    """Read, validate and build a TOML run configuration.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or any field is bad (all of them named).
    """
    return _built(load_fields(path))
