"""What a new user sees first: bare ``hil``, ``--version``, ``hil emulate --help``, number lists.

Every test runs the command line (``main`` or a subprocess) and checks its output and exit code.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from importlib import metadata

import pytest

from firmware_sim import cli as emulator_cli
from firmware_sim.cli import Endpoint, parse_endpoint
from hil.cli import EXIT_CONFIG, build_parser, main

COMMANDS = ("design", "sim", "emulate", "run", "demo")


def test_bare_hil_prints_usage_and_exits_2() -> None:
    proc = subprocess.run([sys.executable, "-m", "hil"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.startswith("usage: hil")
    for command in COMMANDS:
        assert re.search(rf"^\s+{command}\s+\S", proc.stderr, re.M), command
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""


def test_bare_hil_through_main(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == EXIT_CONFIG
    assert "usage: hil" in capsys.readouterr().err


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"hil {metadata.version('hil')}"
    with pytest.raises(SystemExit) as exc:  # also listed in (and parsed by) the full parser
        main(["--version", "sim"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"hil {metadata.version('hil')}"


def _emulate_parser() -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["emulate"]


#: Option-name suffix -> the unit its help text must state.
UNIT_OF_SUFFIX = {"-s": ", s", "-nm": "N·m", "-counts": "counts", "-rate": "0..1",
                  "-periods": "periods", "-port": "port"}


def test_every_emulate_option_has_help_with_its_unit(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["emulate", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    options = [a for a in _emulate_parser()._actions if a.option_strings and a.dest != "help"]
    assert len(options) >= 30
    missing = [a.option_strings[-1] for a in options if not a.help]
    assert not missing, f"options without help: {missing}"
    for action in options:
        name = max(action.option_strings, key=len)
        assert name in text
        for suffix, unit in UNIT_OF_SUFFIX.items():
            if name.endswith(suffix):
                assert unit in str(action.help), f"{name}: help does not state {unit!r}"
    # the ones without a suffix that still carry a unit
    helps = {max(a.option_strings, key=len): str(a.help) for a in options}
    assert "bit/s" in helps["--bitrate"]
    assert "0..1" in helps["--drop-rx"] and "0..1" in helps["--drop-tx"]
    assert "s" in helps["--duration"].split(", ")[1]
    assert "descending powers of s" in helps["--tf-num"]


@pytest.mark.parametrize("den", ["1 0 0", "1,0,0", "1, 0, 0", " 1  0,0 "])
def test_emulator_tf_accepts_commas_and_spaces(den: str, capsys: pytest.CaptureFixture[str]
                                               ) -> None:
    code = emulator_cli.main(["--transport", "virtual", "-c", f"tf-{hash(den)}", "--pace",
                              "lockstep", "--idle-period-s", "0.0001", "--duration", "0.01",
                              "--tf-num", "43.48", "--tf-den", den])
    out = capsys.readouterr().out.splitlines()
    assert code == 0
    assert out[0].startswith("ENDPOINT virtual ")
    assert json.loads(out[-1].removeprefix("COUNTERS "))["periods"] == 6


@pytest.mark.parametrize("bad", ["", "1 x 0", "1,,nan"])
def test_emulator_tf_rejects_non_numbers(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert emulator_cli.main(["--transport", "virtual", "--tf-num", "1", "--tf-den", bad]) == 2
    captured = capsys.readouterr()
    assert "--tf-den" in captured.err and "ENDPOINT" not in captured.out


def test_design_num_den_accept_commas_and_spaces(capsys: pytest.CaptureFixture[str]) -> None:
    outputs = []
    for num, den in (("1 5", "1 10 35 50 24"), ("1,5", "1,10,35,50,24"), ("1, 5", "1 10,35 50,24")):
        assert main(["design", "ndelay", "--num", num, "--den", den, "--period", "0.03",
                     "--n", "3", "--json"]) == 0
        outputs.append(json.loads(capsys.readouterr().out))
    assert outputs[0] == outputs[1] == outputs[2]


@pytest.mark.parametrize(("line", "expected"), [
    ("ENDPOINT slcan /dev/pts/7", Endpoint("slcan", "/dev/pts/7", {"sleep_after_open": 0})),
    ("ENDPOINT socketcand 127.0.0.1 40123 vcan0\n",
     Endpoint("socketcand", "vcan0", {"host": "127.0.0.1", "port": 40123})),
    ("ENDPOINT socketcan can0", Endpoint("socketcan", "can0")),
    ("ENDPOINT virtual drive", Endpoint("virtual", "drive")),
])
def test_endpoint_line_round_trips(line: str, expected: Endpoint) -> None:
    parsed = parse_endpoint(line)
    assert parsed == expected
    assert f"ENDPOINT {parsed.text()}" == line.strip()


def test_monitor_line_and_bad_lines() -> None:
    watch = parse_endpoint("MONITOR socketcand 127.0.0.1 40124 vcan0", "MONITOR")
    assert (watch.host, watch.port, watch.channel) == ("127.0.0.1", 40124, "vcan0")
    for bad in ("", "ENDPOINT", "COUNTERS {}", "ENDPOINT socketcand 127.0.0.1 vcan0",
                "ENDPOINT socketcand 127.0.0.1 port vcan0"):
        with pytest.raises(ValueError):
            parse_endpoint(bad)
