"""hil: hardware-in-the-loop adaptive servo control over CAN.

Subpackages: :mod:`hil.design` (pure control-design math), :mod:`hil.adaptive`
(estimators and control laws), and the loop, simulation, telemetry and CLI modules.
"""

__version__ = "0.1.0"
