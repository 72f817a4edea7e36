"""What ``--viewer`` asks for (:class:`ViewerSpec`, :func:`parse_viewer`), apart from
:mod:`trms_hil.telemetry.rerun_sink` (whose package imports numpy), so that reading a
service configuration (which checks ``[telemetry] viewer``) imports neither numpy nor
Rerun; the sink re-exports both."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from urllib.parse import urlparse

from trms_hil.core.errors import ConfigError

DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


@dataclass(frozen=True)
class ViewerSpec:
    """How to show the recording live.

    Attributes
    ----------
    mode : str
        "spawn" (native viewer subprocess, bound to 127.0.0.1), "web" (gRPC server and
        web viewer bound to 127.0.0.1) or "connect" (stream to a running viewer).
    url : str
        gRPC URL for "connect".
    grpc_port, web_port : int
        Ports for "spawn"/"web" (a port held by another program is replaced by a free
        one, see :func:`plan_viewer`).
    """

    mode: str
    url: str = DEFAULT_CONNECT_URL
    grpc_port: int = 9876
    web_port: int = 9090

    def __post_init__(self) -> None:
        if self.mode not in ("spawn", "web", "connect"):
            raise ConfigError(f"viewer: unknown mode {self.mode!r} (spawn, web or connect URL)")
        if not self.url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ConfigError(
                f"viewer: URL {self.url!r} must start with rerun://, rerun+http:// or rerun+https://"
            )
        try:
            port = urlparse(self.url).port
        except ValueError:
            port = -1
        if port is not None and not 0 < port <= 65535:
            raise ConfigError(f"viewer: URL {self.url!r} has no valid port")
        for name in ("grpc_port", "web_port"):
            p = getattr(self, name)
            if not 0 <= p <= 65535:
                raise ConfigError(f"viewer: {name} {p} out of range")



def parse_viewer(words: str | Sequence[str] | None) -> ViewerSpec | None:
    """Parse ``--viewer`` words: ``spawn``, ``web``, ``connect [URL]`` or a bare URL.

    Returns None for None/empty/"none".
    """
    if words is None:
        return None
    parts = words.split() if isinstance(words, str) else list(words)
    if not parts or parts == ["none"]:
        return None
    mode = parts[0]
    if mode.startswith("rerun"):
        parts = ["connect", mode, *parts[1:]]
        mode = "connect"
    if mode == "connect":
        if len(parts) > 2:
            raise ConfigError("viewer: 'connect' takes one URL")
        return ViewerSpec("connect", url=parts[1] if len(parts) == 2 else DEFAULT_CONNECT_URL)
    if len(parts) != 1:
        raise ConfigError(f"viewer: {mode!r} takes no argument")
    return ViewerSpec(mode)
