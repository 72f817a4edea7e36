"""The committed generated module equals a fresh mavgen run on trms.xml."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import gen_firmware_c  # noqa: E402

from firmware_iface.mavlink import GENERATED_PY  # noqa: E402


def test_regenerated_python_module_equals_committed(tmp_path: Path) -> None:
    fresh = gen_firmware_c.generate_python(tmp_path / "trms.py")
    assert fresh.read_text() == GENERATED_PY.read_text(), (
        "firmware_iface/mavlink/generated/trms.py is stale: run "
        "`python tools/gen_firmware_c.py --python` and commit it"
    )


def test_dialect_ids_and_crc_extras_are_pinned() -> None:
    """A change of the TRMS messages' layout changes the CRC extra: firmware must follow.

    Golden values: printed by the generated module for trms.xml as committed.
    """
    from firmware_iface.mavlink.codec import MAV

    assert MAV.MAVLINK_MSG_ID_TRMS_SENSOR == 42100
    assert MAV.MAVLINK_MSG_ID_TRMS_ACTUATOR == 42101
    assert MAV.MAVLink_trms_sensor_message.crc_extra == 21
    assert MAV.MAVLink_trms_actuator_message.unpacker.format == "<IIhhBBB"
