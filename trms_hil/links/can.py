"""CAN link: the firmware_iface CAN codec (cantools) on a python-can bus chosen by name.

``can:socketcan:can0`` on a lab PC; ``can:virtual:CHANNEL`` in-process;
``can:slcan:/dev/pts/N`` across processes without kernel CAN. Raw traffic can be logged to
a candump ``.log`` (``candump=PATH``), flushed per line so it survives SIGKILL.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from firmware_iface.can.codec import CanCodec
from firmware_iface.errors import WireError
from firmware_iface.frames import Frame
from firmware_iface.transport import open_can_bus, parse_link_url
from trms_hil.core.errors import LinkError
from trms_hil.links.base import Link, check_options

DEFAULT_NODE_ID = 200
DEFAULT_RIG_NODE_ID = 1


class CanLink(Link):
    """CAN link to a rig.

    Parameters
    ----------
    url : str
        ``can:INTERFACE:CHANNEL``.
    node_id : int
        Our node id.
    rig_node_id : int or None
        Accept heartbeats only from this node.
    candump : path or None
        Log every frame sent and received.
    bus_options : dict
        Extra keywords for ``can.Bus``.
    """

    lockstep_capable = True

    def __init__(
        self,
        url: str,
        *,
        node_id: int = DEFAULT_NODE_ID,
        rig_node_id: int | None = DEFAULT_RIG_NODE_ID,
        candump: str | Path | None = None,
        bus_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(url)
        try:
            parsed = parse_link_url(url)
            self.codec = CanCodec(node_id, peer_node=rig_node_id)
            self.bus = open_can_bus(parsed, **(bus_options or {}))
        except WireError as exc:
            raise LinkError(f"{url}: {exc}") from None
        self._log: Any = None
        if candump is not None:
            from trms_hil.telemetry.rawlog import BackgroundWriter, CandumpWriter

            # the file I/O runs on its own thread; the loop only appends to a queue
            self._log = BackgroundWriter(CandumpWriter(candump, parsed.device or "can0"))

    def _send_frame(self, frame: Frame) -> None:
        import can

        msgs = self.codec.encode(frame)
        self.t_encoded = time.perf_counter()
        for msg in msgs:
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                raise OSError(str(exc)) from None
            if self._log is not None:
                self._log.write(msg.arbitration_id, bytes(msg.data), t_unix_s=time.time())

    def _recv(self, timeout_s: float) -> list[Any]:
        import can

        out: list[Any] = []
        try:
            msg = self.bus.recv(timeout_s)
            while msg is not None:
                if self._log is not None:
                    self._log.write(msg.arbitration_id, bytes(msg.data), t_unix_s=msg.timestamp or time.time())
                frame = self.codec.decode(msg)
                if frame is not None:
                    out.append(frame)
                msg = self.bus.recv(0.0)
        except can.CanError as exc:
            raise OSError(str(exc)) from None
        return out

    def _close(self) -> None:
        self.bus.shutdown()
        if self._log is not None:
            self._log.close()


def open(url: str, **options: Any) -> CanLink:
    check_options("can", options, {"node_id", "rig_node_id", "candump", "bus_options"})
    return CanLink(url, **options)
