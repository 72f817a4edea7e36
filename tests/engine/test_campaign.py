"""Campaigns: the same rows in process and on a real dask LocalCluster on 127.0.0.1 (also
reached through --scheduler), the Parquet table, the summary and histograms, and the worst
plant replayed through ``trms-hil demo`` (inproc and the MAVLink rig process)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from sim.scenario import load_scenario
from trms_hil.cli import main
from trms_hil.control.artifact import load_artifact
from trms_hil.engine.campaign import CampaignSpec, run_campaign, write_outputs
from trms_hil.engine.dist import chunks, open_executor
from trms_hil.runtime.session import DEFAULT_CONTROLLER

SHORT = """
[scenario]
name = "camp"
duration_s = 9.0
seed = 2
plant_variant = 7
[reference.pitch]
times_s = [1.0, 5.0]
values_rad = [0.2, 0.0]
[reference.yaw]
times_s = [3.0, 7.0]
values_rad = [0.4, 0.0]
[sensors]
noise_std_rad = [0.0003, 0.0003]
rate_noise_std_rad_s = [0.003, 0.003]
rotor_speed_noise_std_rad_s = 0.5
"""


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    p = tmp_path_factory.mktemp("camp") / "camp.toml"
    p.write_text(SHORT)
    return p


@pytest.fixture(scope="module")
def cluster():
    with open_executor(workers=2) as ex:
        yield ex


def test_chunks_are_batches_not_runs():
    assert [len(r) for r in chunks(1000, 2)] == [125] * 8
    assert [len(r) for r in chunks(1000, 2, per_worker=2)] == [250] * 4
    assert [len(r) for r in chunks(30, 4)] == [30]
    assert sum(len(r) for r in chunks(1234, 3)) == 1234


def test_campaign_rows_equal_in_process_and_on_a_local_cluster(short, cluster, tmp_path):
    moi = load_artifact(DEFAULT_CONTROLLER)
    pid = load_artifact(DEFAULT_CONTROLLER.with_name("pid.json"))
    spec = CampaignSpec(load_scenario(short), plants=3, corners=2, seed=4)
    here = run_campaign([moi, pid], ["moi", "pid"], spec)
    assert cluster.client is not None and cluster.workers == 2
    assert cluster.client.scheduler.address.startswith("tcp://127.0.0.1:")
    seen = []
    there = run_campaign([moi, pid], ["moi", "pid"], spec, cluster,
                         lambda done, total: seen.append((done, total)))  # fmt: skip
    assert seen[0] == (0, 12) and seen[-1] == (12, 12)
    assert len(here.rows) == len(there.rows) == 12  # 6 plants (nominal + 2 corners + 3) x 2
    for a, b in zip(here.rows, there.rows):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == b[k] or (isinstance(a[k], float) and math.isnan(a[k])
                                    and math.isnan(b[k])), k  # fmt: skip
    files = write_outputs(there, tmp_path)
    table = pq.read_table(files["table"])
    assert table.num_rows == 12
    assert {"plant", "label", "controller", "factor.k1", "pitch.settling_time_s",
            "yaw.overshoot_pct", "pitch.u_cmd_peak_v", "stable", "meets_spec"} <= set(
        table.column_names)  # fmt: skip
    doc = json.loads((tmp_path / "summary.json").read_text())
    s = doc["controllers"]["moi"]
    assert 0.0 <= s["fraction_meeting_spec"] <= s["fraction_stable"] <= 1.0
    assert s["figures"]["pitch.settling_time_s"]["median"] > 0
    assert s["peak_u_cmd_v"] >= s["peak_u_v"] > 0
    assert (tmp_path / "histograms.png").stat().st_size > 10_000


def test_cli_on_a_scheduler_address_and_the_worst_plant_replays_through_the_demo(
    short, cluster, tmp_path, capsys
):
    addr = cluster.client.scheduler.address
    out = tmp_path / "c"
    argv = ["campaign", "--controller", str(DEFAULT_CONTROLLER), "--plants", "2",
            "--corners", "2", "--scenario", str(short), "--scheduler", addr, "--out",
            str(out), "--json"]  # fmt: skip
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["plants"] == 5 and doc["corners"] == 2 and doc["variant"] == 7
    worst = doc["controllers"]["moi"]["worst_plant"]
    row = next(r for r in pq.read_table(out / "plants.parquet").to_pylist()
               if r["plant"] == worst["plant"])  # fmt: skip
    for link in ("inproc", "mavlink"):
        run_dir = tmp_path / f"replay-{link}"
        proc = subprocess.run(
            [sys.executable, "-m", "trms_hil", "demo", "--link", link, "--scenario",
             worst["replay_scenario"], "--out", str(run_dir), "--no-rerun", "--json"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert proc.returncode in (0, 1), proc.stderr[-2000:]
        m = json.loads(proc.stdout)["metrics"]
        # inproc: the campaign's own harness, the same figures; MAVLink: the measurements
        # cross the wire in its units (1 µrad), a little different from here on
        tol_pct, tol_s = (1e-9, 1e-9) if link == "inproc" else (0.3, 0.1)
        for axis in ("pitch", "yaw"):
            assert m[axis]["worst"]["overshoot_pct"] == pytest.approx(
                row[f"{axis}.overshoot_pct"], abs=tol_pct), (link, axis)
            settled = m[axis]["worst"]["settling_time_s"]
            if settled is not None and row[f"{axis}.n_unsettled"] == 0:
                assert settled == pytest.approx(row[f"{axis}.settling_time_s"], abs=tol_s)


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--corners", "all"], "--corners all: the box varies 22 parameters"),
        (["--vary", "k1,bogus"], "'bogus'"),
        (["--perturbation", "1.5"], "--perturbation"),
        (["--scheduler", "10.0.0.1:8786"], "--scheduler"),
        (["--settling", "2.0"], "--settling"),
        (["--corners", "-1"], "--corners"),
    ],
)
def test_bad_campaign_arguments_are_one_line_exit_2(short, tmp_path, capsys, extra, needle):
    argv = ["campaign", "--controller", str(DEFAULT_CONTROLLER), "--plants", "1",
            "--scenario", str(short), "--out", str(tmp_path / "x"), *extra]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err
