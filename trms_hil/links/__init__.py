"""Links between the service and a rig.

The Link protocol and the MAVLink and CAN backends (host and rig roles, peer locking,
read budget, sequence tracking) are :mod:`firmware_iface.link`; this package opens them
for the service and adds the in-process virtual rig::

    mavlink:udpin:HOST:PORT   mavlink:udpout:HOST:PORT   mavlink:tcp:HOST:PORT
    mavlink:serial:/dev/ttyUSB0:921600
    can:socketcan:can0        can:virtual:CHANNEL        can:slcan:/dev/pts/N
    inproc                    (the virtual rig in this process, lockstep)

Backends are imported lazily, so using one never imports the others' libraries.
"""

from trms_hil.links.base import Link, LinkCounters, open_link

__all__ = ["Link", "LinkCounters", "open_link"]
