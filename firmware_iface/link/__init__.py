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

from firmware_iface.errors import LinkUrlError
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
    "Link",
    "LinkCounters",
    "Peer",
    "PeerLock",
    "ReadBudget",
    "Role",
    "SequenceCounters",
    "SequenceTracker",
    "open_link",
]
