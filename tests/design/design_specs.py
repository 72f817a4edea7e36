"""A small, cheap MOI spec shared by the design tests (linear inequalities only)."""

from __future__ import annotations

from typing import Any

SMALL: dict[str, Any] = {
    "design": {"kind": "hinf_moi", "structure": "ndi"},
    "weights": {
        "Wp": [{"Ms": 2.0, "wb_rad_s": 5.0, "A": 1e-3}, {"Ms": 2.0, "wb_rad_s": 3.0, "A": 1e-3}],
        "Wu": [{"hf": 0.05, "lf": 0.005, "wc_rad_s": 5.0}] * 2,
        "Wn": [{"hf": 0.01, "lf": 1e-5, "wc_rad_s": 10.0}] * 2,
        "M": [{"T_s": 0.3}, {"T_s": 0.4}],
    },
    "variable": [
        {"name": "T_pitch", "paths": ["M.0.T_s"], "min": 0.1, "max": 0.6, "start": 0.5},
        {"name": "wu", "paths": ["Wu.0.hf", "Wu.1.hf"], "min": 0.01, "max": 1.0, "start": 0.5},
    ],
    "inequality": [
        {"metric": "gamma", "bound": 1.0},
        {"metric": "linear.pitch.settling_time_s", "bound": 1.5},
        {"metric": "linear.yaw.settling_time_s", "bound": 2.5},
    ],
    "search": {
        "method": "de",
        "seed": 3,
        "max_evaluations": 16,
        "popsize": 3,
        "workers": 1,
        "target": 0.9,
    },
}
