"""Error hierarchy of trms_hil.

Every error meant for a user carries a one-line message; the command line prints it as
``trms-hil: error: <message>`` and exits with :attr:`TrmsError.exit_code`.
"""

from __future__ import annotations

from firmware_iface.errors import LinkError
from sim.errors import ConfigError as _SimConfigError

__all__ = ["ArtifactError", "ConfigError", "LinkError", "TrmsError"]


class TrmsError(Exception):
    """Base class of user-facing errors of trms_hil."""

    exit_code: int = 2


class ConfigError(TrmsError, _SimConfigError):
    """A configuration, scenario, spec or artifact file is malformed or inconsistent."""


class ArtifactError(ConfigError):
    """A controller artifact is unreadable, of an unknown schema, or unsafe to run."""


# LinkError (a link could not be opened or failed while running; exit code 3) is the wire
# layer's own, firmware_iface.errors.LinkError, re-exported here: the links raise it.
