"""Reading a TOML file with one-line errors; shared by every loader of the project
(parameters, scenarios, rig and service configs, design specs).

The reader is :func:`sim.validate.read_toml` (size, depth and number limits); this module
keeps its historical import path.
"""

from __future__ import annotations

from sim.validate import read_toml

__all__ = ["read_toml"]
