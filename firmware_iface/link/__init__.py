"""Links: one small protocol for both ends of the wire, backends chosen by URL.

    mavlink:udpin:HOST:PORT   mavlink:udpout:HOST:PORT   mavlink:tcp:HOST:PORT
    mavlink:tcpin:HOST:PORT   mavlink:serial:/dev/ttyUSB0:921600
    can:socketcan:can0        can:virtual:CHANNEL        can:slcan:/dev/pts/N

``open_link(url, role)`` with role ``"host"`` (the HIL service) or ``"rig"`` (the virtual
rig, or firmware written against this package). Backends are imported lazily, so using
one never imports the other's libraries. See :mod:`firmware_iface.link.base` for peer
locking, the read budget and sequence tracking.
"""

from __future__ import annotations

import importlib
from typing import Any

from firmware_iface.errors import LinkUrlError, SigningKeyError
from firmware_iface.link.base import (
    DEFAULT_PEER_TIMEOUT_S,
    Link,
    LinkCounters,
    Peer,
    PeerLock,
    ReadBudget,
    Role,
)
from firmware_iface.link.sequence import SequenceCounters, SequenceTracker

#: scheme -> module implementing ``open(url, role, **options) -> Link``
BACKENDS = {
    "mavlink": "firmware_iface.link.mavlink",
    "can": "firmware_iface.link.can",
}


SIGNING_MODES = ("auto", "on", "off")


def resolve_signing(
    url: str, mode: str, key_file: str | None, *, name: str = "", window_s: float = 5.0
) -> Any:
    """The MAVLink signing a link at ``url`` gets (a ``SigningConfig``, or None).

    ``mode`` "auto" (the default everywhere): signing is on when a key file is given, and
    *required* when the link is not loopback (a network address, ``0.0.0.0``, a serial
    line): without a key that is a one-line error. "on" always requires a key; "off"
    never signs. CAN links have no signing (None).

    Raises
    ------
    SigningKeyError
        Signing is required and no key is given, or the key file is refused.
    """
    from firmware_iface.transport import parse_link_url

    if mode not in SIGNING_MODES:
        raise SigningKeyError(f"signing mode {mode!r}: expected one of {', '.join(SIGNING_MODES)}")
    parsed = parse_link_url(url)
    if parsed.protocol != "mavlink" or mode == "off":
        return None
    if not key_file:
        if mode == "on" or not parsed.is_loopback:
            why = 'signing = "on"' if mode == "on" else "it is not loopback"
            raise SigningKeyError(
                f"link {url}: MAVLink signing is required ({why}); give a 32-byte key file, "
                'or set signing = "off" on a trusted network'
            )
        return None
    from firmware_iface.mavlink.signing import SigningConfig

    return SigningConfig.from_file(key_file, name=name, window_s=window_s)


def open_link(url: str, role: Role | str = Role.HOST, **options: Any) -> Link:
    """Open a link by URL; the backend module is imported only now.

    Raises
    ------
    LinkUrlError
        Unknown scheme or malformed URL (exit code 2).
    LinkError
        The backend could not open its transport (exit code 3).
    """
    scheme = url.split(":", 1)[0] if isinstance(url, str) else ""
    module_name = BACKENDS.get(scheme)
    if module_name is None:
        raise LinkUrlError(f"unknown link {url!r}; use one of: {', '.join(BACKENDS)}")
    module = importlib.import_module(module_name)
    link: Link = module.open(url, role, **options)
    return link


__all__ = [
    "BACKENDS",
    "DEFAULT_PEER_TIMEOUT_S",
    "SIGNING_MODES",
    "Link",
    "LinkCounters",
    "Peer",
    "PeerLock",
    "ReadBudget",
    "Role",
    "SequenceCounters",
    "SequenceTracker",
    "open_link",
    "resolve_signing",
]
