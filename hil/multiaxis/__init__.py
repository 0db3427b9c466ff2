"""Several axes on one bus (issue 19): multi-axis run files, their simulation, the arm.

:mod:`hil.multiaxis.config` reads a run file with ``[[axis]]`` tables into one ordinary
single-axis configuration per axis plus the coupled plant; docs/multi_axis.md has the design.
"""
