"""Reading a demo run's ``summary.json`` in the tests."""

from __future__ import annotations

from typing import Any


def reached_running(summary: dict[str, Any]) -> bool:
    """Whether the run ever reached RUNNING (the rig armed and the loop controlled)."""
    return any(t["to"] == "RUNNING" for t in summary["transitions"])


def assert_never_armed(code: int, summary: dict[str, Any], context: object = "") -> None:
    """A run that never reached RUNNING must say so: exit 1 and no accepted arm
    (``demo``'s "the rig was never armed: <why>")."""
    assert code == 1, context
    assert not any(a["accepted"] for a in summary["arm_results"]), context
