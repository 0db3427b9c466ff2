"""How to look at a recording: the native viewer where there is a display, else the web viewer.

Without a display ``rerun demo.rrd`` cannot open a window; ``rerun --serve-web`` serves the
file to a browser instead. Rerun's CLI listens on 0.0.0.0 unless told otherwise, so the hint
binds it to 127.0.0.1 (docs/architecture.md#safety).
"""

from __future__ import annotations

import os
import shlex
import shutil
import sys
from pathlib import Path

__all__ = ["rerun_command", "view_hint"]


def rerun_command() -> str:
    """How the user runs ``rerun``: bare when it is on PATH, else this environment's copy."""
    if shutil.which("rerun"):
        return "rerun"
    local = Path(sys.executable).parent / "rerun"
    if local.exists():
        rel = os.path.relpath(local)
        return rel if not rel.startswith("..") else str(local)
    return "rerun"


def view_hint(rrd: str, environ: dict[str, str] | None = None) -> str:
    """One line telling the user how to open ``rrd`` on this machine."""
    from hil.telemetry.sinks import LOCALHOST, display_available  # rerun only when needed

    exe, path = rerun_command(), shlex.quote(str(rrd))
    if display_available(environ):
        return f"open it with: {exe} {path}"
    return (f"no display here: serve it to a browser with: {exe} --serve-web --bind {LOCALHOST} "
            f"{path}  (then open the http://{LOCALHOST}:... URL it prints)")
