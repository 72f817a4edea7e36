"""Opening a link for the service (the host role).

The Link protocol and its MAVLink and CAN backends live in :mod:`firmware_iface.link`
(shared with the virtual rig and firmware); this module adds the service's in-process
backend (``inproc``) and the service's options: file paths for the raw traffic logs and
the signing key, turned into the objects the backends take.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from firmware_iface.errors import WireError
from firmware_iface.link import Link, LinkCounters, Role
from firmware_iface.link import open_link as _open_wire_link
from trms_hil.core.errors import ConfigError, LinkError

__all__ = ["BACKENDS", "Link", "LinkCounters", "Role", "check_options", "open_link"]

#: scheme -> module (firmware_iface's backends, and the in-process rig)
BACKENDS = {
    "mavlink": "firmware_iface.link.mavlink",
    "can": "firmware_iface.link.can",
    "inproc": "trms_hil.links.inproc",
}

_MAVLINK_OPTIONS = {"system_id", "component_id", "rig_system_id", "signing_key", "signing", "tlog", "tap_time",
                    "budget", "peer_timeout_s", "track_sequence"}  # fmt: skip
_CAN_OPTIONS = {"node_id", "rig_node_id", "candump", "tap_time", "bus_options", "budget", "peer_timeout_s",
                "track_sequence"}  # fmt: skip


def check_options(backend: str, options: dict[str, Any], known: set[str]) -> None:
    """Refuse backend options the backend does not know (one-line ConfigError)."""
    unknown = set(options) - known
    if unknown:
        raise ConfigError(f"{backend} link: unknown option {sorted(unknown)[0]!r}")


def open_link(url: str, **options: Any) -> Link:
    """Open the service's (host) end of a link by URL; backends are imported only now.

    Options: MAVLink ``system_id``, ``component_id``, ``rig_system_id`` (the rig's system
    id, default 1), ``signing_key`` (key file path), ``tlog`` (path of a .tlog of all
    traffic; ``tap_time="rig"`` stamps it with the rig's clock, for lockstep runs); CAN ``node_id``, ``rig_node_id``, ``candump`` (path), ``bus_options``; both
    ``budget``, ``peer_timeout_s``, ``track_sequence``. ``inproc``: ``scenario``,
    ``rig_config``, ``params``.

    Raises
    ------
    ConfigError
        Unknown scheme or option.
    firmware_iface.errors.LinkUrlError
        Malformed URL.
    LinkError
        The backend could not open its transport.
    """
    scheme = url.split(":", 1)[0] if isinstance(url, str) else ""
    if scheme not in BACKENDS:
        raise ConfigError(f"unknown link {url!r}; use one of: {', '.join(BACKENDS)}")
    if scheme == "inproc":
        module = importlib.import_module(BACKENDS["inproc"])
        link: Link = module.open(url, **options)
        return link
    opts = dict(options)
    if scheme == "mavlink":
        check_options("mavlink", opts, _MAVLINK_OPTIONS)
        if "rig_system_id" in opts:
            opts["peer_system"] = opts.pop("rig_system_id")
        key = opts.pop("signing_key", None)
        if key is not None:
            from firmware_iface.mavlink.signing import SigningConfig

            try:
                opts["signing"] = SigningConfig.from_file(key, name="host")
            except WireError as exc:
                raise ConfigError(f"{url}: {exc}") from None
        tlog = opts.pop("tlog", None)
        if tlog is not None:
            from trms_hil.telemetry.rawlog import BackgroundWriter, TlogWriter

            # the file I/O runs on its own thread; the loop only appends to a queue
            opts["tap"] = BackgroundWriter(TlogWriter(Path(tlog)))
    else:
        check_options("can", opts, _CAN_OPTIONS)
        if "rig_node_id" in opts:
            opts["peer_node"] = opts.pop("rig_node_id")
        candump = opts.pop("candump", None)
        if candump is not None:
            from firmware_iface.transport import parse_link_url
            from trms_hil.telemetry.rawlog import BackgroundWriter, CandumpWriter

            channel = parse_link_url(url).device or "can0"
            opts["tap"] = BackgroundWriter(CandumpWriter(Path(candump), channel))
    try:
        return _open_wire_link(url, Role.HOST, **opts)
    except LinkError:
        tap = opts.get("tap")
        if tap is not None:
            tap.close()
        raise
