"""Error hierarchy of trms_hil.

Every error meant for a user carries a one-line message; the command line prints it as
``trms-hil: error: <message>`` and exits with :attr:`TrmsError.exit_code`.
"""

from __future__ import annotations

from sim.errors import ConfigError as _SimConfigError


class TrmsError(Exception):
    """Base class of user-facing errors of trms_hil."""

    exit_code: int = 2


class ConfigError(TrmsError, _SimConfigError):
    """A configuration, scenario, spec or artifact file is malformed or inconsistent."""


class ArtifactError(ConfigError):
    """A controller artifact is unreadable, of an unknown schema, or unsafe to run."""


class LinkError(TrmsError):
    """A link could not be opened or failed while running."""

    exit_code = 3
