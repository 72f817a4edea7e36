"""MAVProxy module for the TRMS service: its mode names and its named values.

    mavproxy.py --master udpin:127.0.0.1:14550 --load-module trms_hil.runtime.gcs_mavproxy
    (or, at MAVProxy's prompt: module load trms_hil.runtime.gcs_mavproxy)

pymavlink names a heartbeat's ``custom_mode`` only for the vehicle types it knows
(ArduPilot's); the service is a ``MAV_TYPE_GENERIC`` vehicle whose ``custom_mode`` is its
state (:data:`trms_hil.runtime.gcs.MODE_NAMES`), so MAVProxy shows ``Mode(2)``. Loading
this module registers the names: the prompt, ``status`` and the mode announcements then say
``RUNNING``, ``FAILSAFE``... It also keeps the last NAMED_VALUE_FLOAT of each name and
prints them, with the mode MAVProxy read from the last heartbeat, with the ``trms`` command (graph them with ``graph
NAMED_VALUE_FLOAT[REF_PITCH].value ATTITUDE.pitch``). See docs/ground-station.md.

Nothing here runs in the service; it is imported by MAVProxy only (MAVProxy is a test
dependency of this project, not a runtime one).
"""

from __future__ import annotations

from typing import Any

from MAVProxy.modules.lib import mp_module
from pymavlink import mavutil

from trms_hil.core.types import FailsafeReason, State

#: custom_mode -> name (the same table as trms_hil.runtime.gcs.MODE_NAMES; kept free of
#: the runtime's imports so that MAVProxy loads this module fast)
MODE_NAMES: dict[int, str] = {int(s): s.name for s in State}


def register_mode_names() -> None:
    """Make pymavlink (and so MAVProxy) name the service's modes."""
    mavutil.AP_MAV_TYPE_MODE_MAP[mavutil.mavlink.MAV_TYPE_GENERIC] = dict(MODE_NAMES)


class TrmsModule(mp_module.MPModule):  # type: ignore[misc]
    """Mode names and the ``trms`` command."""

    def __init__(self, mpstate: Any) -> None:
        super().__init__(mpstate, "trms", "TRMS service: mode names and named values")
        register_mode_names()
        self.values: dict[str, float] = {}
        self.add_command("trms", self.cmd_trms, "the TRMS service's state and named values")

    def mavlink_packet(self, m: Any) -> None:
        if m.get_type() == "NAMED_VALUE_FLOAT":
            name = m.name if isinstance(m.name, str) else bytes(m.name).decode("ascii", "replace")
            self.values[name.rstrip("\x00")] = float(m.value)

    def cmd_trms(self, args: list[str]) -> None:
        v = self.values
        if not v:
            print(f"trms: mode {self.mpstate.status.flightmode}, no NAMED_VALUE_FLOAT from the "
                  "service yet")  # fmt: skip
            return
        state = MODE_NAMES.get(int(v.get("STATE", -1)), "?")
        reason = int(v.get("FS_REASON", 0))
        why = FailsafeReason(reason).name if reason in FailsafeReason._value2member_map_ else str(reason)
        values = " ".join(f"{k}={x:.4g}" for k, x in sorted(v.items()))
        mode = self.mpstate.status.flightmode  # MAVProxy's own reading of the heartbeat
        print(f"trms: mode {mode}, state {state}, failsafe reason {why}; {values}")


def init(mpstate: Any) -> TrmsModule:
    """MAVProxy's entry point."""
    return TrmsModule(mpstate)
