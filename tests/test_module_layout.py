"""Layout rules: hil.telemetry imports rerun lazily. (The layering rules are in
tests/test_layering.py; module sizes are a printed warning, tools/module_sizes.py.)"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_loop_and_telemetry_paths_do_not_import_rerun() -> None:
    code = (
        "import sys\n"
        "import hil.realtime.loop, hil.realtime.period_log, hil.telemetry\n"
        "from hil.telemetry import paths\n"
        "assert paths.SERVO_POSITION == 'servo/position'\n"
        "print('rerun' in sys.modules)\n"
        "from hil.telemetry import Telemetry\n"
        "print('rerun' in sys.modules, Telemetry.__module__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True, cwd=ROOT).stdout.split()
    assert out == ["False", "True", "hil.telemetry.recorder"], out


def test_an_unknown_telemetry_name_is_an_attribute_error() -> None:
    import hil.telemetry

    try:
        hil.telemetry.NoSuchThing  # type: ignore[attr-defined]  # noqa: B018
    except AttributeError as err:
        assert "NoSuchThing" in str(err)
    else:
        raise AssertionError("hil.telemetry.NoSuchThing resolved")
