"""Behaviour shared by every ``hil`` subcommand: bounded inputs, closed pipes, no tracebacks."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import EXIT_CONFIG, main

ROOT = Path(__file__).resolve().parents[1]


def test_oversized_design_request_is_refused_not_computed(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """r = n = 400 would take minutes of exact-integer work; it is an input error instead."""
    code = main(["design", "limiting-zeros", "--relative-degree", "400", "--n", "400"])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert "1..30" in err


def test_reader_closing_the_pipe_is_not_a_traceback() -> None:
    """``hil sim ... --json | head -0``: the reader is gone before the summary is written."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "sim", str(ROOT / "examples" / "dd_motor_mracs.toml"),
         "--json", "--duration", "0.2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None
    proc.stdout.close()  # the reader exits before the (simulated, then printed) summary
    assert proc.stderr is not None
    err = proc.stderr.read()
    proc.wait(timeout=60)
    assert b"Traceback" not in err
    assert b"BrokenPipeError" not in err
    assert proc.returncode == 0
