"""The ``hil`` command line.

Each subcommand lives in its own module ``hil.cli.<name>`` exposing
``register(subparsers) -> None``; the parser calls ``args.func(args) -> int``.

Exit codes (shared by every subcommand):

- ``0`` success
- ``1`` a fault or runtime failure (drive fault, lost bus, divergence)
- ``2`` bad input: usage, configuration or design inputs
- ``130`` interrupted by Ctrl-C (after torque-off and flushing data)

One BLAS thread: every command's matrices are small (designs, ``expm``, 4-parameter fits),
where a threaded OpenBLAS only contends for the cores; on a loaded machine it made ``hil tune
pid --from`` 5.6x slower (31.9 s against 5.7 s). A command starts with
``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS`` set to 1 unless the environment sets them
(its child processes inherit them; ``hil sweep``'s workers pin themselves anyway).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import re
import sys
from collections.abc import Iterable, Sequence
from typing import Any

from drivers.errors import HilError

__all__ = [
    "EXIT_CONFIG",
    "EXIT_FAULT",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "build_parser",
    "command_help",
    "main",
    "plain_text",
]

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_CONFIG = 2
EXIT_INTERRUPTED = 130

#: Subcommand name -> (module, one-line help). A module is imported only when its command
#: runs or its own --help is asked for: ``hil --help`` lists the commands from this table
#: without importing scipy and the rest (issue 20: ``hil --help`` as fast as ``--version``).
_COMMANDS: dict[str, tuple[str, str]] = {
    "design": ("hil.cli.design", "control design: limiting zeros, n-delay models, zero relocation"),
    "sim": ("hil.cli.sim", "simulate a configuration offline (no bus)"),
    "emulate": ("hil.cli.emulate",
                "run the drive emulator (firmware + motor) on a pty, socketcand or CAN interface"),
    "run": ("hil.cli.run", "run a controller against a drive on a CAN bus"),
    "demo": ("hil.cli.demo",
             "run the adaptive controller against the drive emulator (saves demo.rrd)"),
    "sweep": ("hil.cli.sweep",
              "run a sweep of simulations (grids, Monte Carlo) batched, locally or on Dask"),
    "replay": ("hil.cli.replay",
               "replay a --log-can trace through the controller and compare the Setpoints"),
    "tune": ("hil.cli.tune", "tune a baseline controller (PID) for a plant set"),
    "ctl": ("hil.cli.ctl", "change parameters of a running hil run / demo, or stop it"),
    "identify": ("hil.cli.identify",
                 "identify the plant (inertia, friction, load torque, lag) from a run"),
}

_ROLE = re.compile(r":(?:mod|class|func|meth|attr|data|exc|obj|ref|doc|py:\w+):`([^`]+)`")


def _plain_role(m: re.Match[str]) -> str:
    target = m.group(1)
    title = re.match(r"(.+?)\s*<[^>]+>$", target)
    if title:
        return title.group(1)
    if target.startswith("~"):
        return target[1:].rsplit(".", 1)[-1]
    return target


def plain_text(text: str) -> str:
    """Help text without reStructuredText markup: ``code`` and :role:`target` as plain words
    (the docstrings that serve as descriptions are written for Sphinx)."""
    text = _ROLE.sub(_plain_role, text)
    return re.sub(r"``([^`]+)``", r"\1", text)


def command_help(name: str) -> str:
    """The one-line help of subcommand ``name`` (its ``register`` uses it: one source)."""
    return _COMMANDS[name][1]


class _PlainFormatter(argparse.HelpFormatter):
    """Removes the markup before argparse wraps the lines (so they wrap evenly)."""

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain_text(text))

    def _expand_help(self, action: argparse.Action) -> str:
        return plain_text(super()._expand_help(action))


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line and exit with :data:`EXIT_CONFIG`, and
    whose help is plain text."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _PlainFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_CONFIG, f"{self.prog}: error: {message}\n")

    def format_help(self) -> str:
        return plain_text(super().format_help())

    def format_usage(self) -> str:
        return plain_text(super().format_usage())


def _version() -> str:
    """The installed distribution's version (the package's own when run from a checkout)."""
    from importlib import metadata

    try:
        return metadata.version("hil")
    except metadata.PackageNotFoundError:
        from hil import __version__

        return __version__


def build_parser(only: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """Build the top-level parser.

    Parameters
    ----------
    only : iterable of str, optional
        The subcommands to register in full (their modules imported); the others get a
        placeholder with their one-line help, enough for ``hil --help`` and for argparse to
        recognise the name. None: every installed subcommand in full.
    """
    parser = _Parser(
        prog="hil",
        description="hil: adaptive servo control over CAN, hardware in the loop.",
        epilog="Exit codes: 0 success, 1 fault or runtime failure, 2 bad input, 130 stopped "
        "by Ctrl-C or SIGTERM. 'hil COMMAND --help' describes a command.",
    )
    parser.add_argument("--version", action="version", version=f"hil {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    full = set(_COMMANDS) if only is None else set(only)
    for name, (module_name, help_text) in _COMMANDS.items():
        if name not in full:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        if importlib.util.find_spec(module_name) is None:
            continue
        module = importlib.import_module(module_name)
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``hil`` command line; returns the process exit code.

    Ctrl-C at any moment (while the command's modules import, too) is exit 130 with one
    line on stderr, never a traceback.
    """
    try:
        return _main(argv)
    except KeyboardInterrupt:
        args_in = sys.argv[1:] if argv is None else list(argv)
        command = next((a for a in args_in if not a.startswith("-")), "")
        print(f"hil {command}: interrupted".replace("  ", " "), file=sys.stderr)
        return EXIT_INTERRUPTED


#: The BLAS libraries' thread settings (read when numpy loads them; see the module docstring).
_BLAS_THREADS_ENV = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _main(argv: Sequence[str] | None) -> int:
    args_in = sys.argv[1:] if argv is None else list(argv)
    for var in _BLAS_THREADS_ENV:  # before numpy is imported by any command
        os.environ.setdefault(var, "1")
    if args_in == ["--version"]:  # answered without importing every subcommand (scipy...)
        print(f"hil {_version()}")
        return EXIT_OK
    # Only the command that runs is imported (the first word that names one).
    command = next((a for a in args_in if not a.startswith("-")), None)
    parser = build_parser(only=[command] if command in _COMMANDS else [])
    if not args_in:
        # Bare `hil`: say what it can do (usage and commands), as for any usage error.
        parser.print_help(sys.stderr)
        return EXIT_CONFIG
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
        sys.stdout.flush()
    except KeyboardInterrupt:
        # Ctrl-C: one line and exit 130, never a traceback (the commands that keep partial
        # results or turn the torque off do so in their own handlers, before this).
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except HilError as err:
        # Every deliberate error is one line, never a traceback.
        print(f"hil {args.command}: error: {err}", file=sys.stderr)
        return EXIT_CONFIG if isinstance(err, ValueError) else EXIT_FAULT
    except BrokenPipeError:
        # `hil ... --json | head`: the reader left; not an error of ours.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
