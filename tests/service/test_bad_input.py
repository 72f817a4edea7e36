"""Hostile files through the command line: every one is a single line on stderr and exit 2
(the one validation layer, sim.validate), never a traceback, and none takes long. The
commands run in this process (trms_hil.cli.main); nothing is started before the refusal."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from trms_hil.cli import main

DEEP_TOML = "a = " + "[" * 20000 + "]" * 20000 + "\n"
HUGE_INT_TOML = "[loop]\nrate_hz = " + "9" * 5000 + "\n"


def run_cli(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    err = capsys.readouterr().err
    return code, err


def one_line(err: str) -> bool:
    return err.count("\n") == 1 and err.startswith("trms-hil: error: ") and "Traceback" not in err


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (DEEP_TOML, "nested deeper than 32"),
        (HUGE_INT_TOML, "value the parser refuses"),
        ("[safety]\nsensor_timeout_periods = 9223372036854775807\n", "sensor_timeout_periods"),
        ("[safety]\npitch_limit_rad = 1e300\n", "pitch_limit_rad: must be in"),
        ("[safety]\nrotor_limit_rad_s = 1e300\n", "rotor_limit_rad_s"),
        ("[actuators]\nsaturation_v = 9.0\n", "saturation_v: must be in (0, 8.191]"),
        ("[link]\nsigning_key = \"/dev/zero\"\n", "not a regular file"),
        ("[loop]\nrate_hz = nan\n", "not a finite number"),
        ("[gcs]\nground_station_ids = []\n", "ground_station_ids"),
    ],
)
def test_service_config_findings_are_one_line(tmp_path, capsys, servo_artifact, text, match):
    """Findings: the config file accepted sensor_timeout_periods = 2^63-1 and limits of
    1e300 (failsafes off), a saturation_v above the wire's 8.191 V, and gave tracebacks on
    TOML nested 20000 deep, a 5000-digit integer, signing_key = "/dev/zero"."""
    cfg = tmp_path / "service.toml"
    cfg.write_text(text)
    code, err = run_cli(capsys, "serve", "--link", "mavlink:udpin:127.0.0.1:0", "--controller",
                        str(servo_artifact), "--config", str(cfg), "--gcs", "",
                        "--out", str(tmp_path / "run"))  # fmt: skip
    assert code == 2, err
    assert one_line(err) and match in err, err


def test_the_1_s_sensor_timeout_is_judged_at_the_rate_the_run_uses(tmp_path):
    """1000 periods is 10 s at the configuration's default 100 Hz (refused), but 1 s at a
    1 kHz scenario's rate, which is the rate a demo runs at (accepted): the bench's 1 kHz
    real-time run was refused before."""
    from trms_hil.core.errors import ConfigError
    from trms_hil.runtime.service import load_service_config

    cfg = tmp_path / "service.toml"
    cfg.write_text("[safety]\nsensor_timeout_periods = 1000\n")
    with pytest.raises(ConfigError, match="more than 1 s at 100 Hz"):
        load_service_config(cfg)
    assert load_service_config(cfg, rate_hz=1000.0).safety.sensor_timeout_periods == 1000
    with pytest.raises(ConfigError, match="more than 1 s at 500 Hz"):
        load_service_config(cfg, rate_hz=500.0)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (DEEP_TOML, "nested deeper than 32"),
        ("[faults]\nseed = inf\n", "faults.seed: expected an integer"),
        ("[rig]\nheartbeat_timeout_s = 0\n", "heartbeat_timeout_s"),
        ("[rig]\nsystem_id = " + "9" * 5000 + "\n", "value the parser refuses"),
    ],
)
def test_rig_config_findings_are_one_line(tmp_path, capsys, text, match):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(text)
    code, err = run_cli(capsys, "sim", "--link", "mavlink:udpout:127.0.0.1:9", "--config", str(cfg))
    assert code == 2 and one_line(err) and match in err, err


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (DEEP_TOML, "nested deeper than 32"),
        ("[scenario]\nseed = inf\n", "seed: expected an integer"),
        ("[actuators]\nsaturation_v = 12.0\n", "saturation_v: must be in (0, 8.191]"),
    ],
)
def test_scenario_findings_are_one_line(tmp_path, capsys, text, match):
    sc = tmp_path / "sc.toml"
    sc.write_text(text)
    code, err = run_cli(capsys, "sim", "--link", "mavlink:udpout:127.0.0.1:9", "--scenario", str(sc))
    assert code == 2 and one_line(err) and match in err, err


def test_design_spec_with_a_huge_number_is_one_line(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    base = Path(__file__).resolve().parents[2] / "trms_hil" / "controllers" / "moi.toml"
    text = base.read_text().replace("metric = \"gamma\"\nbound = 1.0", "metric = \"gamma\"\nbound = " + "9" * 4000, 1)
    assert "9" * 4000 in text
    spec.write_text(text)
    code, err = run_cli(capsys, "design", "--spec", str(spec), "--out", str(tmp_path / "c.json"))
    assert code == 2 and one_line(err), err


def _artifact(servo_artifact: Path) -> dict:
    return json.loads(servo_artifact.read_text())


def test_artifact_findings_are_one_line_and_fast(tmp_path, capsys, servo_artifact):
    """Findings: JSON nested 20000 deep was a traceback; a 1516-state controller was
    accepted after 82 s. A controller over 64 states is refused before any computation
    (and one of 1516 states is over the 4 MiB file limit anyway)."""
    cases = []
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 20000 + "]" * 20000)
    cases.append((deep, "nested deeper than 32"))
    huge = tmp_path / "huge.json"
    huge.write_text('{"schema": 1, "Ts": ' + "9" * 5000 + "}")
    cases.append((huge, "value the parser refuses"))
    big = _artifact(servo_artifact)
    n = 80
    big["A"] = [[0.5 if i == j else 0.0 for j in range(n)] for i in range(n)]
    order = tmp_path / "order.json"
    order.write_text(json.dumps(big))
    cases.append((order, "80 states, at most 64"))
    wide = tmp_path / "wide.json"
    wide.write_text('{"schema": 1, "A": [' + ",".join(["[0.0]"] * 1516) + "]}")
    cases.append((wide, "missing field"))  # refused on its content, before the matrices
    for path, match in cases:
        code, err = run_cli(capsys, "serve", "--link", "mavlink:udpin:127.0.0.1:0",
                            "--controller", str(path), "--gcs", "",
                            "--out", str(tmp_path / f"run-{path.stem}"))  # fmt: skip
        assert code == 2 and one_line(err) and match in err, (path.name, err)


def test_a_1516_state_file_is_refused_by_its_size(tmp_path, capsys):
    """The finding's controller as a file: 1516 x 1516 numbers are ~46 MB of JSON."""
    from sim.validate import MAX_FILE_BYTES

    path = tmp_path / "c1516.json"
    row = "[" + ",".join(["0.0001"] * 1516) + "]"
    with open(path, "w") as fh:
        fh.write('{"schema": 1, "kind": "lqi", "Ts": 0.01, "A": [')
        fh.write(",".join([row] * 1516))
        fh.write("]}")
    assert path.stat().st_size > MAX_FILE_BYTES
    code, err = run_cli(capsys, "serve", "--link", "mavlink:udpin:127.0.0.1:0", "--controller",
                        str(path), "--gcs", "", "--out", str(tmp_path / "run"))  # fmt: skip
    assert code == 2 and one_line(err) and "larger than" in err, err


def test_the_configuration_tables_in_docs_are_the_specs():
    """docs/service.md shows each section's table as the field specs print it
    (tools/gen_service_doc.py writes them)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    check = subprocess.run([sys.executable, str(root / "tools" / "gen_service_doc.py"), "--check"],
                           capture_output=True, text=True)  # fmt: skip
    assert check.returncode == 0, check.stderr


def test_a_parameter_file_with_a_huge_number_is_one_line(tmp_path):
    import dataclasses

    from sim.errors import ConfigError
    from sim.model import TRMSParams, load_params

    names = [f.name for f in dataclasses.fields(TRMSParams)]
    lines = ["[params]"] + [f"{n} = {'9' * 4000 if n == 'I1' else getattr(TRMSParams(), n)!r}"
                            for n in names]  # fmt: skip
    path = tmp_path / "params.toml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert "I1" in str(info.value) and "\n" not in str(info.value)
