"""CAN wire: ``trms.dbc`` and the cantools-based :class:`~firmware_iface.can.codec.CanCodec`."""

from pathlib import Path

#: The DBC file describing every TRMS CAN frame.
DBC_PATH = Path(__file__).with_name("trms.dbc")
