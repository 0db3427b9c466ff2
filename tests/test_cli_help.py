"""``hil --help`` is fast (no subcommand imported), every help text is plain (no Sphinx
markup), and Ctrl-C is exit 130 with one line, never a traceback (issue 20)."""

from __future__ import annotations

import subprocess
import sys

import pytest

import hil.cli.sim
from hil.cli import _COMMANDS, EXIT_INTERRUPTED, main, plain_text
from hil.realtime.demo import DEMO_CONFIG


def test_top_level_help_imports_no_subcommand() -> None:
    """The speed of ``hil --help`` comes from importing nothing heavy: checked as a fact
    (scipy and the subcommand modules stay unimported), not as a wall-clock time."""
    code = ("import sys, contextlib, io\n"
            "from hil.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
            "    try:\n"
            "        main(['--help'])\n"
            "    except SystemExit as e:\n"
            "        assert e.code == 0, e.code\n"
            "assert 'sim ' in out.getvalue() and 'replay' in out.getvalue()\n"
            "heavy = [m for m in ('scipy', 'hil.design', 'hil.cli.sim', 'hil.config.run', 'can')\n"
            "         if m in sys.modules]\n"
            "print(heavy)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


@pytest.mark.parametrize("command", sorted(_COMMANDS))
def test_every_command_help_is_plain_text(command: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert f"hil {command}" in text
    for markup in ("``", ":mod:`", ":class:`", ":func:`", ":meth:`", ":ref:`"):
        assert markup not in text, (command, markup)


def test_plain_text_rules() -> None:
    assert plain_text("see :mod:`hil.offline.replay` and ``hil sim X``") == (
        "see hil.offline.replay and hil sim X")
    assert plain_text(":class:`~drivers.client.DriveClient`") == "DriveClient"
    assert plain_text(":ref:`the timing <timing-model>`") == "the timing"


def test_ctrl_c_is_exit_130_with_one_line(monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(hil.cli.sim, "simulate", interrupted)
    assert main(["sim", str(DEMO_CONFIG)]) == EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert err.strip() == "hil sim: interrupted"
    assert "Traceback" not in err


def test_status_line_stages_and_live_line() -> None:
    """Stages are lines with the time since the start; the live line reads the loop."""
    import io

    from hil.cli._status import StatusLine
    from hil.realtime.loop import RunResult, StopReason

    class Loop:
        result = RunResult(stop_reason=StopReason.COMPLETED, message="", periods=0,
                           fault_code=None)

    buf = io.StringIO()
    with StatusLine(0.002, 2500, stream=buf) as status:
        status.stage("starting the drive emulator")
        status.watch(Loop())
        assert status.line() is None  # before the first period
        Loop.result.periods = 1250
        Loop.result.stats.error_rad.add(1e-5)
        assert status.line() == "period 1250 / 2500 (2.5 s)  RMS 1.0 counts  misses 0  lost 0"
    assert "] starting the drive emulator" in buf.getvalue()
    assert "\r" not in buf.getvalue()  # not a terminal: no rewritten line
