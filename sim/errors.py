"""Errors raised by the simulation package."""

from __future__ import annotations


class ConfigError(ValueError):
    """A parameter, scenario or configuration file is malformed.

    The message is one line and names the offending field, e.g.
    ``params.toml: field 'I1': not a finite number (nan)``.
    """
