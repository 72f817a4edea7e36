"""Physics of the twin rotor MIMO system and the virtual rig.

``sim`` imports :mod:`firmware_iface` (for the virtual rig) and never :mod:`trms_hil`.
"""
