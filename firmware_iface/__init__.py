"""The TRMS wire contract: everything both ends of the link must agree on.

``firmware_iface`` imports neither :mod:`trms_hil` nor :mod:`sim`. It holds

- :mod:`firmware_iface.frames`: the frames in SI units shared by both wires;
- :mod:`firmware_iface.units`: wire units (µrad, mV, ...) <-> SI, with range checks;
- :mod:`firmware_iface.mavlink`: the MAVLink 2 dialect ``trms.xml``, its generated module and
  :class:`~firmware_iface.mavlink.codec.MavlinkCodec`;
- :mod:`firmware_iface.can`: ``trms.dbc`` and :class:`~firmware_iface.can.codec.CanCodec`;
- :mod:`firmware_iface.transport`: byte endpoints (UDP, TCP, serial), python-can buses and
  the link URL parser.

See ``firmware_iface/README.md`` for the wire tables.
"""
