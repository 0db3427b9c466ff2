"""``python -m firmware_sim``: the drive emulator as its own process; see firmware_sim.cli."""

from __future__ import annotations

import sys

from firmware_sim.cli import add_arguments, main, make_plant_factory, run

__all__ = ["add_arguments", "main", "make_plant_factory", "run"]

if __name__ == "__main__":
    sys.exit(main())
