"""Errors of the wire layer.

Decoders never raise on input bytes (bad input is counted and dropped); these errors are
raised by encoders (a value that the wire cannot carry), by configuration (a bad key file,
a bad link URL) and by transports (send before a peer is known, closed endpoint).
"""

from __future__ import annotations


class WireError(ValueError):
    """Base class of every error raised by :mod:`firmware_iface`; the message is one line."""


class EncodeRangeError(WireError):
    """A value is not finite or outside the range its wire field can carry."""


class LinkUrlError(WireError):
    """A link URL such as ``mavlink:udpin:127.0.0.1:14560`` is malformed."""


class SigningKeyError(WireError):
    """A MAVLink 2 signing key file is missing or not exactly 32 bytes."""


class TransportError(WireError):
    """A transport cannot do what was asked (no peer yet, closed, unknown interface...)."""


class NoPeerError(TransportError):
    """A ``udpin`` endpoint was asked to send before it heard any peer."""


class LinkError(TransportError):
    """A link could not be opened, or was used after it was closed (exit code 3)."""

    exit_code = 3
