"""Signing is on by default for any link that is not loopback
(:func:`firmware_iface.link.resolve_signing`, ``[link] signing = "auto"``).

Resolution is tested without a socket; the commands that refuse such a link run inside a
private network namespace (``unshare -n``: only a loopback device, down), so nothing can
leave this machine even if a command tried to send."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_iface.errors import SigningKeyError
from firmware_iface.link import resolve_signing
from firmware_iface.mavlink.signing import SigningConfig, write_key

ROOT = Path(__file__).resolve().parents[2]

LOOPBACK = [
    "mavlink:udpin:127.0.0.1:14550",
    "mavlink:udpout:127.0.0.1:14550",
    "mavlink:udpout:127.1.2.3:14550",  # all of 127.0.0.0/8
    "mavlink:udpin:[::1]:14550",
    "mavlink:tcp:localhost:5760",
    "mavlink:tcpin:127.0.0.1:5760",
]
NOT_LOOPBACK = [
    "mavlink:udpin:0.0.0.0:14550",  # every interface
    "mavlink:udpin:[::]:14550",
    "mavlink:udpout:192.168.1.20:14550",
    "mavlink:udpout:10.0.0.7:14550",
    "mavlink:tcp:192.0.2.1:5760",
    "mavlink:udpout:[2001:db8::1]:14550",
    "mavlink:tcp:rig.example.org:5760",  # a name other than localhost
    "mavlink:serial:/dev/ttyUSB0:921600",  # a serial line leaves the machine
]


@pytest.fixture
def key(tmp_path) -> Path:
    p = tmp_path / "k.key"
    write_key(p)
    return p


@pytest.mark.parametrize("url", LOOPBACK)
def test_auto_on_loopback_signs_only_with_a_key(url, key):
    assert resolve_signing(url, "auto", None) is None
    assert isinstance(resolve_signing(url, "auto", str(key)), SigningConfig)


@pytest.mark.parametrize("url", NOT_LOOPBACK)
def test_auto_off_loopback_requires_a_key(url, key):
    with pytest.raises(SigningKeyError, match=r"required \(it is not loopback\)") as info:
        resolve_signing(url, "auto", None)
    assert "\n" not in str(info.value) and 'signing = "off"' in str(info.value)
    with pytest.raises(SigningKeyError):
        resolve_signing(url, "auto", "")  # an empty key path is no key
    signing = resolve_signing(url, "auto", str(key))
    assert isinstance(signing, SigningConfig) and signing.key == key.read_bytes()[:32]


@pytest.mark.parametrize("url", [LOOPBACK[0], NOT_LOOPBACK[0]])
def test_on_always_needs_a_key_and_off_never_signs(url, key):
    with pytest.raises(SigningKeyError, match='signing = "on"'):
        resolve_signing(url, "on", None)
    assert isinstance(resolve_signing(url, "on", str(key)), SigningConfig)
    assert resolve_signing(url, "off", None) is None
    assert resolve_signing(url, "off", str(key)) is None


def test_can_has_no_signing_and_a_bad_mode_is_one_line(key):
    assert resolve_signing("can:virtual:x", "auto", None) is None
    assert resolve_signing("can:socketcan:can0", "on", str(key)) is None
    with pytest.raises(SigningKeyError, match="expected one of auto, on, off"):
        resolve_signing(LOOPBACK[0], "maybe", None)


def _netns_ok() -> bool:
    if shutil.which("unshare") is None:
        return False
    return subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _netns_ok(), reason="no private network namespace here")
@pytest.mark.parametrize(("argv", "url"), [
    (["serve", "--link", "mavlink:udpout:192.0.2.1:14550", "--gcs", ""], "192.0.2.1"),
    (["serve", "--link", "mavlink:udpin:127.0.0.1:0", "--gcs", "mavlink:udpout:192.0.2.1:14550"],
     "192.0.2.1"),
    (["sim", "--link", "mavlink:udpin:0.0.0.0:14551", "--realtime"], "0.0.0.0"),
], ids=["serve-rig-link", "serve-ground-station", "sim"])  # fmt: skip
def test_the_commands_refuse_an_unsigned_link_off_loopback(tmp_path, argv, url):
    """Exit 2 with one line before any socket is opened: in the empty namespace an
    attempt to connect would have failed differently (network unreachable, exit 3)."""
    ctrl = str(ROOT / "trms_hil" / "controllers" / "moi.json")
    extra = ["--controller", ctrl, "--out", str(tmp_path / "run")] if argv[0] == "serve" else []
    proc = subprocess.run(["unshare", "-n", sys.executable, "-m", "trms_hil", *argv, *extra],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert proc.stderr.count("\n") == 1 and url in proc.stderr
    assert "signing is required (it is not loopback)" in proc.stderr
    assert not (tmp_path / "run").exists()
