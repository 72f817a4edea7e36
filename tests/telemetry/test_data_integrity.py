"""Data never lost or faked: run directories created exclusively and never through a
symlink, write errors surfaced at once while the loop keeps controlling, rows_written
counting what reached the file, and per-batch checksums that the reader checks.

The full disk is real: a file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored: writes past it
fail with EFBIG) in a subprocess, and, where this machine allows a private mount
namespace (``unshare -m``, nothing on the host is touched), a 256 KiB tmpfs; the
read-only file system is a tmpfs mounted read-only in such a namespace."""

from __future__ import annotations

import json
import random
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from trms_hil.cli import main
from trms_hil.telemetry.archive import ArchiveError, ArchiveSink, read_run, run_metadata
from trms_hil.telemetry.recorder import Recorder
from trms_hil.telemetry.rundir import RunDir, RunDirError
from trms_hil.telemetry.schema import LOOP_SCHEMA

ROOT = Path(__file__).resolve().parents[2]

SHORT = """
[scenario]
name = "short"
duration_s = 3.0
rate_hz = 100.0
[reference.pitch]
times_s = [0.5]
values_rad = [0.1]
"""


@pytest.fixture(scope="module")
def short(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("sc") / "short.toml"
    p.write_text(SHORT)
    return p


def demo(capsys, out: Path, scenario: Path, *extra: str) -> tuple[int, dict | None, str]:
    code = main(["demo", "--link", "inproc", "--scenario", str(scenario), "--no-rerun",
                 "--out", str(out), "--json", *extra])  # fmt: skip
    cap = capsys.readouterr()
    return code, (json.loads(cap.out) if cap.out.strip() else None), cap.err


def test_an_existing_run_directory_is_refused_and_force_leaves_nothing_stale(tmp_path, capsys, short):
    """Finding: --out into an existing run directory overwrote it (8001 rows -> 1201,
    stale summary/metrics beside a new archive)."""
    out = tmp_path / "run"
    code, res, _ = demo(capsys, out, short)
    assert code == 0 and read_run(out).n_rows == 301
    first = (out / "metrics.json").read_text()
    code, res, err = demo(capsys, out, short)
    assert code == 2 and err.count("\n") == 1 and "exists" in err and "--force" in err
    assert read_run(out).n_rows == 301 and (out / "metrics.json").read_text() == first
    (out / "notes.txt").write_text("mine")  # not a run file: --force leaves it
    shorter = tmp_path / "shorter.toml"
    shorter.write_text(SHORT.replace("duration_s = 3.0", "duration_s = 1.0"))
    code, res, _ = demo(capsys, out, shorter, "--force")
    assert code == 0
    assert read_run(out).n_rows == 101
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cycles"] == 101
    assert json.loads((out / "metrics.json").read_text()) == res["metrics"]
    assert (out / "notes.txt").read_text() == "mine"


def test_a_symlinked_run_file_is_never_followed(tmp_path, capsys, short):
    """Finding: a symlinked telemetry.arrows was followed and its target overwritten."""
    target = tmp_path / "precious.bin"
    target.write_bytes(b"do not touch")
    out = tmp_path / "run"
    out.mkdir()
    (out / "telemetry.arrows").symlink_to(target)
    code, _, err = demo(capsys, out, short)
    assert code == 2 and "exists" in err
    # a sink handed such a directory refuses the name instead of writing through it
    rd = RunDir.create(tmp_path / "empty")
    (tmp_path / "empty" / "events.arrows").symlink_to(target)
    with pytest.raises(RunDirError, match="exists"):
        ArchiveSink(rd, LOOP_SCHEMA, run_metadata())
    code, _, _ = demo(capsys, out, short, "--force")
    assert code == 0
    assert target.read_bytes() == b"do not touch"
    assert not (out / "telemetry.arrows").is_symlink() and read_run(out).n_rows == 301


def test_a_run_directory_under_a_file_is_one_line(tmp_path, capsys, short):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, _, err = demo(capsys, blocker / "run", short)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err


FILL = textwrap.dedent(
    """
    import json, os, resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    limit = int(sys.argv[3])
    hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    if limit:  # the soft limit only: raised again below to read the result
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    from trms_hil.cli import main
    code = main(["demo", "--link", "inproc", "--scenario", sys.argv[2], "--no-rerun",
                 "--out", sys.argv[1], "--json"])
    resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
    from trms_hil.telemetry.archive import read_run
    run = read_run(sys.argv[1])
    summary = sys.argv[1] + "/summary.json"
    s = json.load(open(summary)) if os.path.exists(summary) else None
    print(json.dumps({"code": code, "rows": run.n_rows, "corrupt": run.corrupt_batches,
                      "monotone": bool((run["t_s"][1:] > run["t_s"][:-1]).all()),
                      "summary": s}))
    """
)


def _check_full_disk(proc: subprocess.CompletedProcess, cycles: int, *, disk_full: bool) -> None:
    """``disk_full``: the file system itself is full (not only the archive's size limit),
    so the summary may not fit either; then the stderr line says so."""
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('{"code"')]
    assert lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    res = json.loads(lines[-1])
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert res["code"] == 4  # telemetry was not written completely: a non-zero exit
    err = [ln for ln in proc.stderr.splitlines() if "telemetry write error" in ln]
    assert err, proc.stderr  # at once, on stderr
    assert res["corrupt"] == 0 and res["monotone"]  # what was stored is a valid stream
    s = res["summary"]
    if s is None:  # written atomically or not at all (never a 0-byte file), and said so
        assert disk_full and "summary.json: cannot write it" in proc.stderr, proc.stderr[-2000:]
        return
    tel = s["counters"]["telemetry"]
    assert s["cycles"] == cycles  # the loop kept controlling to the end
    assert tel["rows_written"] == res["rows"] < cycles  # what reached the file
    assert tel["rows_lost"] == cycles - res["rows"] and s["telemetry_errors"]


def test_a_full_disk_by_file_size_limit(tmp_path, short):
    """Finding: a full disk was silent until the end, then a 0-byte summary and a
    traceback; on /dev/full rows_written equalled the cycle count with 0 rows stored."""
    out = tmp_path / "run"
    sc = tmp_path / "sc.toml"
    sc.write_text(SHORT.replace("duration_s = 3.0", "duration_s = 20.0"))
    proc = subprocess.run([sys.executable, "-c", FILL, str(out), str(sc), "200000"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
    _check_full_disk(proc, 2001, disk_full=False)


def _unshare_ok() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "--propagation", "private", "true"],
                           capture_output=True)  # fmt: skip
    return probe.returncode == 0


needs_mount_ns = pytest.mark.skipif(not _unshare_ok(), reason="no private mount namespace here")


@needs_mount_ns
def test_a_full_tmpfs_in_a_private_mount_namespace(tmp_path, short):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    sc = tmp_path / "sc.toml"
    sc.write_text(SHORT.replace("duration_s = 3.0", "duration_s = 20.0"))
    fill = tmp_path / "fill.py"
    fill.write_text(FILL)
    script = (f"mount -t tmpfs -o size=256k tmpfs {mnt} && "
              f"{sys.executable} {fill} {mnt}/run {sc} 0")  # fmt: skip
    proc = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
    if proc.returncode != 0 and "mount" in proc.stderr and '{"code"' not in proc.stdout:
        pytest.skip(f"tmpfs not mountable here: {proc.stderr.strip()[:200]}")
    _check_full_disk(proc, 2001, disk_full=True)


@needs_mount_ns
def test_a_run_directory_on_a_read_only_file_system_is_one_line(tmp_path, short):
    mnt = tmp_path / "ro"
    mnt.mkdir()
    script = (f"mount -t tmpfs -o size=64k,ro tmpfs {mnt} && "
              f"{sys.executable} -m trms_hil demo --link inproc --scenario {short} "
              f"--no-rerun --out {mnt}/run")  # fmt: skip
    proc = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Read-only file system" in proc.stderr


def _archive(run_dir: Path, n_batches: int = 12, rows: int = 25) -> None:
    rec = Recorder(LOOP_SCHEMA, [ArchiveSink(run_dir, LOOP_SCHEMA, run_metadata(seed=3))],
                   start=False)  # fmt: skip
    rng = np.random.default_rng(0)
    k = 0
    for _ in range(n_batches):
        for _ in range(rows):
            rec.record(LOOP_SCHEMA.make_row(t_s=k * 0.01, pitch_rad=float(rng.normal()),
                                            sensor_seq=k, state=2))  # fmt: skip
            k += 1
        rec.flush()
    rec.close()


def test_single_bit_flips_are_reported_or_harmless(tmp_path):
    """Finding: 295 of 300 single-bit flips in an archive read back as valid. Now every
    flip either leaves the data exactly as written or is reported (a corrupted batch, a
    cut, an unreadable file); no flip changes a value silently."""
    src = tmp_path / "src"
    _archive(src)
    good = read_run(src)
    assert good.corrupt_batches == 0 and good.n_rows == 300
    data = (src / "telemetry.arrows").read_bytes()
    rng = random.Random(11)
    work = tmp_path / "flip"
    work.mkdir()
    path = work / "telemetry.arrows"
    silent = reported = 0
    for _ in range(300):
        bit = rng.randrange(len(data) * 8)
        b = bytearray(data)
        b[bit >> 3] ^= 1 << (bit & 7)
        path.write_bytes(bytes(b))
        try:
            run = read_run(path)
        except ArchiveError:
            reported += 1
            continue
        if run.corrupt_batches or run.truncated or run.notes:
            reported += 1
            assert run.n_rows < good.n_rows or run.truncated or run.notes
            for name in ("t_s", "pitch_rad", "sensor_seq"):  # what is kept is genuine
                kept = set(zip(run["sensor_seq"].tolist(), run[name].tolist()))
                assert kept <= set(zip(good["sensor_seq"].tolist(), good[name].tolist()))
            continue
        same = all(np.array_equal(run[c], good[c], equal_nan=True) for c in good.columns)
        assert same and run.metadata == good.metadata and run.schema == good.schema, bit
        silent += 1
    assert reported > 250  # nearly every bit matters; the rest are padding


LIVE = textwrap.dedent(
    """
    import resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[3]), hard))
    from trms_hil.cli import main
    sys.exit(main(["demo", "--link", "can", "--realtime", "--scenario", sys.argv[2],
                   "--no-rerun", "--quiet", "--gcs", sys.argv[4], "--out", sys.argv[1], "--json"]))
    """
)


def _live_write_error_run(tmp: Path) -> dict:
    """One real-time demo (4 s, CAN rig thread) whose archive hits a 40 KB file-size
    limit; what the ground station heard and when, the stderr and the exit."""
    import socket
    import time

    from firmware_iface.mavlink.codec import MAV

    tmp.mkdir()
    out = tmp / "run"
    sc = tmp / "sc.toml"
    sc.write_text(SHORT.replace("duration_s = 3.0", "duration_s = 4.0"))
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.05)
    url = f"mavlink:udpout:127.0.0.1:{gcs.getsockname()[1]}"
    proc = subprocess.Popen([sys.executable, "-c", LIVE, str(out), str(sc), "40000", url],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
    parser = MAV.MAVLink(None, 255, 190)
    parser.robust_parsing = True
    t_text = None
    try:
        deadline = time.monotonic() + 60
        while t_text is None and proc.poll() is None and time.monotonic() < deadline:
            try:
                data = gcs.recv(65535)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "STATUSTEXT" and "TELEMETRY ERROR" in m.text:
                    t_text = time.monotonic()
        alive_at_text = proc.poll() is None
        line = proc.stderr.readline()  # the first stderr line: the write error
        alive_at_line = proc.poll() is None
        t_line = time.monotonic()
        _stdout, rest = proc.communicate(timeout=60)
        t_exit = time.monotonic()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        gcs.close()
    summary = json.loads((out / "summary.json").read_text())  # the summary exists
    return {"out": out, "t_text": t_text, "alive": alive_at_text and alive_at_line,
            "line": line, "rest": rest, "t_line": t_line, "t_exit": t_exit,
            "code": proc.returncode, "summary": summary}  # fmt: skip


def test_a_write_error_is_reported_while_the_loop_runs(tmp_path, short):
    """Finding: a full disk was silent until the end. In real time (4 s) with a 40 KB
    file-size limit the archive fills within the first second: the stderr line and the
    ground station's STATUSTEXT must come while the service still runs (seconds before
    its exit), the loop must go on controlling every cycle to the end, and the summary
    must say what was lost.

    The precondition is a real-time run that controls to its end; on a heavily loaded
    machine one can fail safe or never arm (a stall of the rig thread), which is not this
    test's subject: such a run is repeated, at most 3 runs, and the test fails when none
    holds."""
    early = []
    for attempt in range(3):
        r = _live_write_error_run(tmp_path / f"a{attempt}")
        s = r["summary"]
        if s["final_state"] == "RUNNING" and s["failsafe_reason"] == "NONE":
            break
        early.append((s["final_state"], s["failsafe_reason"]))
    else:
        pytest.fail(f"no real-time run controlled to its end in 3 runs: {early}")
    out, line, rest, t_text = r["out"], r["line"], r["rest"], r["t_text"]
    assert t_text is not None, "no STATUSTEXT about the write error reached the ground station"
    assert r["alive"], (line, rest[-2000:])
    assert "telemetry write error" in line, (line, rest[-2000:])
    assert r["t_exit"] - t_text > 1.0 and r["t_exit"] - r["t_line"] > 1.0  # at once, not at exit
    assert r["code"] == 4 and "Traceback" not in rest, rest[-3000:]
    tel = s["counters"]["telemetry"]
    run = read_run(out)
    # controlled to the end: every deadline of the 4 s a cycle (or counted as skipped)
    assert s["exit_reason"] == "duration reached" and abs(s["sim_s"] - 4.0) < 0.05
    assert s["cycles"] + s["counters"]["pacing"]["skipped_deadlines"] == 401
    assert tel["rows_written"] == run.n_rows < 200  # the file stopped early in the run
    assert tel["rows_lost"] == s["cycles"] - run.n_rows and s["telemetry_errors"]
    assert run.corrupt_batches == 0
