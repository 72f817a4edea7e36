"""Fixtures of the rig-side tests."""

from __future__ import annotations

import itertools
import os

import pytest

from firmware_iface.frames import Heartbeat, NodeRole, NodeState
from firmware_iface.link import open_link

_ids = itertools.count()


@pytest.fixture
def pair():
    """A host link and the rig's end on a private virtual CAN channel, the host locked."""
    channel = f"pair-{os.getpid()}-{next(_ids)}"
    host = open_link(f"can:virtual:{channel}", "host")
    rig = open_link(f"can:virtual:{channel}", "rig")
    rig.send(Heartbeat(1, 1, NodeRole.RIG, NodeState.ACTIVE, True))
    for _ in range(100):
        if host.peer is not None:
            break
        host.recv(0.01)
    assert host.peer is not None
    yield host, rig
    host.close()
    rig.close()
