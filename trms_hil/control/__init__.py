"""Runtime control: discrete state space, NDI/decoupling, PID, saturation/anti-windup,
the controller artifact, the runtime controller and the in-process closed loop.

numpy/scipy only: never imports ``control``, ``slycot`` or ``trms_hil.design``.
"""
