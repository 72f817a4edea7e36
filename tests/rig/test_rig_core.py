"""The virtual rig's firmware core: time is passed in, no sockets, no sleeps."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from firmware_iface.frames import (
    AckResult,
    ActuatorFrame,
    ArmCommand,
    ModeFlags,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from sim.errors import ConfigError
from sim.faults import WireFaults, WireFaultSpec, saturate
from sim.rig import RigConfig, RigCore, load_rig_config, parse_rig_config
from sim.scenario import Scenario, parse_scenario

T = 0.01
ENC = 2 * math.pi / 4096


def scenario(**extra: Any) -> Scenario:
    """A 100 Hz scenario without noise; ``extra`` adds TOML tables."""
    data: dict[str, Any] = {
        "scenario": {"name": "t", "duration_s": 10.0, "rate_hz": 100.0, "seed": 3},
        "sensors": {"encoder_resolution_rad": ENC},
    }
    data.update(extra)
    return parse_scenario(data, "test")


def act(seq: int, u1: float, u2: float = 0.0) -> ActuatorFrame:
    return ActuatorFrame(seq, seq, u1, u2, ModeFlags.ARMED | ModeFlags.RUNNING)


def drive(core: RigCore, commands: list[tuple[float, float]]) -> list[SensorFrame | None]:
    """Lockstep by hand: command k is answered by the sample at (k+1)·T."""
    out = [core.sample(0.0)]
    for k, (u1, u2) in enumerate(commands):
        core.on_actuator(act(k, u1, u2), k * T)
        out.append(core.sample((k + 1) * T))
    return out


def test_disarmed_rig_refuses_nonzero_commands() -> None:
    core = RigCore(scenario())
    assert not core.armed
    assert core.on_actuator(act(0, 2.0, 1.0), 0.0) is False
    f = core.sample(T)
    assert f is not None and f.status & StatusFlags.COMMAND_REFUSED
    assert not f.status & StatusFlags.ARMED
    assert core.applied_u_v == (0.0, 0.0)
    for k in range(1, 50):
        core.on_actuator(act(k, 2.0, 1.0), k * T)
        core.sample((k + 1) * T)
    assert core.x[4] == 0.0 and core.x[5] == 0.0  # rotors never moved
    assert core.stats.refused_commands == 50
    # a zero command while disarmed is not a refusal
    core.on_actuator(act(50, 0.0, 0.0), 50 * T)
    f = core.sample(51 * T)
    assert f is not None and not f.status & StatusFlags.COMMAND_REFUSED


def test_arm_disarm_by_command() -> None:
    core = RigCore(scenario(), RigConfig(host_system=255))
    ack = core.on_arm(ArmCommand(True, 1, 1), 0.0)
    assert ack.result is AckResult.ACCEPTED and ack.command == 400 and ack.target_system == 255
    assert core.armed and core.heartbeat().state is NodeState.ACTIVE
    assert core.on_actuator(act(0, 1.0), 0.0)
    f = core.sample(T)
    assert f is not None and f.status & StatusFlags.ARMED
    core.on_arm(ArmCommand(False), T)
    assert not core.armed and core.applied_u_v == (0.0, 0.0)
    assert core.heartbeat().state is NodeState.STANDBY


def test_motor_cut_after_command_timeout() -> None:
    core = RigCore(scenario(), RigConfig(start_armed=True, command_timeout_s=0.1))
    core.on_actuator(act(0, 1.5), 0.0)
    f = core.sample(0.1)
    assert f is not None and not f.status & StatusFlags.MOTOR_CUT_TIMEOUT
    assert core.applied_u_v == (1.5, 0.0)
    f = core.sample(0.11)
    assert f is not None and f.status & StatusFlags.MOTOR_CUT_TIMEOUT
    assert core.applied_u_v == (0.0, 0.0)
    assert core.stats.motor_cuts == 1
    # the plant decays from the cut on: the main rotor state falls
    tau_at_cut = core.x[4]
    core.sample(0.5)
    assert core.x[4] < tau_at_cut
    # Finding: after the service died, any new host's actuator frames (no ARM) spun the
    # main rotor up again. A command after a cut is refused; only a fresh ARM restores.
    core.on_actuator(act(1, 1.5), 0.5)
    f = core.sample(0.51)
    assert f is not None and f.status & StatusFlags.MOTOR_CUT_TIMEOUT
    assert f.status & StatusFlags.COMMAND_REFUSED and core.applied_u_v == (0.0, 0.0)
    core.on_arm(ArmCommand(True), 0.52)
    core.on_actuator(act(2, 1.5), 0.53)
    f = core.sample(0.54)
    assert f is not None and not f.status & (StatusFlags.MOTOR_CUT_TIMEOUT | StatusFlags.COMMAND_REFUSED)
    assert core.applied_u_v == (1.5, 0.0)


def test_a_late_command_finds_the_motors_cut() -> None:
    """The command timeout is judged when a frame arrives, not only at the next sample."""
    core = RigCore(scenario(), RigConfig(start_armed=True, command_timeout_s=0.1))
    core.on_actuator(act(0, 1.5), 0.0)
    assert not core.on_actuator(act(1, 1.5), 0.25)
    assert core.motor_cut and core.applied_u_v == (0.0, 0.0)


# (stale and reordered actuator frames: the rig link's sequence tracking drops them,
# tests/service/test_links.py runs that contract in the rig role)


def test_lockstep_is_deterministic_for_a_seed() -> None:
    noisy = {"sensors": {"noise_std_rad": [0.001, 0.001], "rate_noise_std_rad_s": [0.01, 0.01]}}
    cmds = [(1.0 + 0.5 * math.sin(0.1 * k), -0.5) for k in range(200)]
    a = drive(RigCore(scenario(**noisy), RigConfig(start_armed=True)), cmds)
    b = drive(RigCore(scenario(**noisy), RigConfig(start_armed=True)), cmds)
    assert a == b
    other = scenario(**noisy)
    other = parse_scenario(
        {"scenario": {"name": "t", "duration_s": 10.0, "seed": 4}, **noisy}, "seed4"
    )
    c = drive(RigCore(other, RigConfig(start_armed=True)), cmds)
    assert c != a


def test_encoder_quantization_on_angles() -> None:
    frames = drive(RigCore(scenario(), RigConfig(start_armed=True)), [(2.0, 1.0)] * 150)
    pitches = [f.pitch_rad for f in frames if f is not None]
    assert max(abs(p) for p in pitches) > 10 * ENC  # it moved
    for p in pitches:
        assert abs(p / ENC - round(p / ENC)) < 1e-9


def test_saturation_clips_and_flags() -> None:
    hi = RigCore(scenario(), RigConfig(start_armed=True))
    lim = RigCore(scenario(), RigConfig(start_armed=True))
    fh = drive(hi, [(6.0, -4.0)] * 50)
    fl = drive(lim, [(2.5, -2.5)] * 50)
    assert hi.x == lim.x
    assert fh[-1] is not None and fh[-1].status & StatusFlags.SATURATED
    assert fl[-1] is not None and not fl[-1].status & StatusFlags.SATURATED
    assert saturate(math.nan, 1.0, 2.5).clipped and saturate(math.nan, 1.0, 2.5).u1_v == 0.0


def test_dropout_withholds_frames_and_flags_the_next() -> None:
    core = RigCore(scenario(dropout=[{"start_s": 0.5, "end_s": 0.6}]), RigConfig(start_armed=True))
    out = drive(core, [(1.0, 0.0)] * 80)
    times = [k * T for k, f in enumerate(out) if f is None]
    assert times == pytest.approx([0.5 + i * T for i in range(10)])
    after = out[60]
    assert after is not None and after.status & StatusFlags.SENSOR_DROPOUT
    assert out[61] is not None and not out[61].status & StatusFlags.SENSOR_DROPOUT
    assert type(after.pitch_rate_rad_s) is float
    # sequence numbers stay contiguous over the gap: only sent frames are numbered
    seqs = [f.seq for f in out if f is not None]
    assert seqs == list(range(len(seqs)))
    assert core.stats.withheld_frames == 10


def test_torque_disturbance_moves_the_plant() -> None:
    quiet = RigCore(scenario(), RigConfig(start_armed=True))
    gust = RigCore(
        scenario(disturbance=[{"kind": "torque", "start_s": 0.2, "end_s": 0.6, "pitch": 0.05}]),
        RigConfig(start_armed=True),
    )
    drive(quiet, [(0.0, 0.0)] * 100)
    drive(gust, [(0.0, 0.0)] * 100)
    assert quiet.x[0] == 0.0
    assert gust.x[0] != 0.0 and gust.x[1] != 0.0


def test_input_voltage_disturbance_is_added_after_saturation() -> None:
    a = RigCore(
        scenario(
            disturbance=[{"kind": "input_voltage", "start_s": 0.0, "end_s": 5.0, "pitch": 0.5}]
        ),
        RigConfig(start_armed=True),
    )
    b = RigCore(scenario(), RigConfig(start_armed=True))
    drive(a, [(5.0, 0.0)] * 20)  # saturates to 2.5, +0.5 disturbance = 3.0 V
    b_cfg = scenario(actuators={"saturation_v": 3.0})
    b = RigCore(b_cfg, RigConfig(start_armed=True))
    drive(b, [(3.0, 0.0)] * 20)
    assert a.x == pytest.approx(b.x, rel=1e-12, abs=1e-15)


def test_parameter_perturbation_is_seeded() -> None:
    p1 = RigCore(scenario(perturbation={"relative": 0.1, "seed": 7})).params
    p2 = RigCore(scenario(perturbation={"relative": 0.1, "seed": 7})).params
    p3 = RigCore(scenario(perturbation={"relative": 0.1, "seed": 8})).params
    nominal = RigCore(scenario()).params
    assert p1 == p2 and p1 != p3 and p1 != nominal
    assert abs(p1.I1 / nominal.I1 - 1.0) <= 0.1 + 1e-12


def test_rotor_speed_measured_from_rotor_state() -> None:
    core = RigCore(scenario(), RigConfig(start_armed=True))
    out = drive(core, [(2.0, 2.0)] * 100)
    last = out[-1]
    assert last is not None
    w1, w2 = core.plant.rotor_speeds_rad_s(core.x)
    # measured one sample ago vs now differ little; sign and magnitude follow the state
    assert last.main_rotor_rad_s > 0 and last.tail_rotor_rad_s > 0
    assert last.main_rotor_rad_s == pytest.approx(w1, rel=0.05)
    assert last.tail_rotor_rad_s == pytest.approx(w2, rel=0.05)


def test_out_of_range_state_latches_fault_and_clamps() -> None:
    core = RigCore(scenario(), RigConfig(start_armed=True))
    core.sample(0.0)
    core.x[2] = 9.0  # yaw beyond what the wire (±8.388607 rad) can carry
    f = core.sample(T)
    assert f is not None and f.status & StatusFlags.FAULT
    assert f.yaw_rad == 8.388607
    assert not core.armed
    assert core.on_arm(ArmCommand(True), T).result is AckResult.DENIED
    core.x[2] = 0.0
    assert core.on_arm(ArmCommand(True), 2 * T).result is AckResult.ACCEPTED
    f = core.sample(3 * T)
    assert f is not None and not f.status & StatusFlags.FAULT


def test_plant_advances_to_command_arrival_in_real_time() -> None:
    """A command arriving mid-period is applied from its arrival (sample-and-hold)."""
    early = RigCore(scenario(), RigConfig(start_armed=True))
    late = RigCore(scenario(), RigConfig(start_armed=True))
    for core, t_arrival in ((early, 0.001), (late, 0.009)):
        core.sample(0.0)
        core.on_actuator(act(0, 2.0), t_arrival)
        core.sample(T)
    assert early.x[4] > late.x[4] > 0.0


# ------------------------------------------------------------------ config
def test_rig_config_from_toml(tmp_path: Path) -> None:
    key = tmp_path / "keys" / "rig.key"
    key.parent.mkdir()
    key.write_bytes(bytes(32))
    cfg_file = tmp_path / "rig.toml"
    cfg_file.write_text(
        '[rig]\npacing = "realtime"\nrate_hz = 200\nsystem_id = 7\nhost_system = 255\n'
        'command_timeout_s = 0.05\nsigning_key_file = "keys/rig.key"\n'
        "[faults]\ndrop_probability = 0.1\nseed = 3\n"
    )
    cfg = load_rig_config(cfg_file)
    assert cfg.pacing == "realtime" and cfg.rate_hz == 200.0 and cfg.system_id == 7
    assert cfg.signing_key_file == str(key.resolve())
    assert cfg.faults == WireFaultSpec(drop_probability=0.1, seed=3)
    assert RigCore(scenario(), cfg).period_s == pytest.approx(0.005)


@pytest.mark.parametrize(
    "data,match",
    [
        ({"rig": {"pacing": "fast"}}, "rig.pacing"),
        ({"rig": {"rate": 100}}, "rig: unknown field 'rate'"),
        ({"rig": {"system_id": 0}}, "rig.system_id"),
        ({"rig": {"system_id": 1.5}}, "expected an integer"),
        ({"rig": {"command_timeout_s": -1}}, "command_timeout_s"),
        ({"rig": {"command_timeout_s": "1"}}, "expected a number"),
        ({"rig": {"start_armed": 1}}, "true or false"),
        ({"faults": {"seed": float("inf")}}, "faults.seed: expected an integer"),
        ({"rig": {"heartbeat_timeout_s": 0}}, "heartbeat_timeout_s"),
        ({"faults": {"drop_probability": 2.0}}, "drop_probability"),
        ({"other": {}}, "unknown table"),
    ],
)
def test_rig_config_errors_are_one_line(data: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        parse_rig_config(data, "rig.toml")
    assert "\n" not in str(info.value)


def test_rig_config_file_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig\n")
    with pytest.raises(ConfigError, match="TOML syntax"):
        load_rig_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_rig_config(tmp_path / "missing.toml")


def test_wire_faults_are_seeded_and_counted() -> None:
    spec = WireFaultSpec(drop_probability=0.2, corrupt_probability=0.2, seed=5)
    a, b = WireFaults(spec), WireFaults(spec)
    data = bytes(range(40))
    ra = [a.apply(data) for _ in range(200)]
    rb = [b.apply(data) for _ in range(200)]
    assert ra == rb
    assert a.dropped == sum(r == [] for r in ra) > 0
    assert a.corrupted == sum(r != [] and r != [data] for r in ra) > 0
    assert WireFaults(WireFaultSpec()).apply(data) == [data]


# ---------------------------------------------------------------- lockstep harness
def test_answer_equals_the_sample_and_hold_sequence_by_hand() -> None:
    """``first_sample`` + ``answer`` is the same plant harness as applying each command at
    k·T and sampling at (k+1)·T by hand (the sequence the rig process used to inline)."""
    sc = scenario(sensors={"encoder_resolution_rad": ENC, "noise_std_rad": [0.001, 0.001]})
    cmds = [(1.5 * math.sin(0.1 * k), 0.5) for k in range(60)]
    a = RigCore(sc, RigConfig(start_armed=True))
    by_hand = drive(a, cmds)
    b = RigCore(sc, RigConfig(start_armed=True))
    got = [b.first_sample()]
    for k, (u1, u2) in enumerate(cmds):
        got.append(b.answer(ActuatorFrame(k, got[-1].seq, u1, u2, ModeFlags.ARMED)))  # type: ignore[union-attr]
    assert got == by_hand
    assert b.t_s == pytest.approx(60 * T) and b.x == a.x


def test_answer_refuses_a_frame_that_does_not_echo_the_current_sample() -> None:
    core = RigCore(scenario(), RigConfig(start_armed=True))
    first = core.first_sample()
    assert first is not None
    x_before = list(core.x)
    assert core.answer(ActuatorFrame(0, first.seq + 5, 2.0, 0.0, ModeFlags.ARMED)) is None
    assert core.stats.stale_actuator_frames == 1 and not core.finished
    assert core.current is first and core.t_s == 0.0 and core.x == x_before
    nxt = core.answer(ActuatorFrame(1, first.seq, 2.0, 0.0, ModeFlags.ARMED))
    assert nxt is not None and nxt.seq == first.seq + 1 and nxt.rig_time_us == 10_000


def test_answer_skips_withheld_samples_and_the_rig_clock_jumps() -> None:
    core = RigCore(scenario(dropout=[{"start_s": 0.05, "end_s": 0.08}]), RigConfig())
    f = core.first_sample()
    times = []
    for k in range(8):
        assert f is not None
        f = core.answer(ActuatorFrame(k, f.seq, 0.0, 0.0, ModeFlags.NONE))
        times.append(f.rig_time_us if f is not None else None)
    # samples at 0.05, 0.06, 0.07 are withheld: the frame after 0.04 s is stamped 0.08 s
    assert times[:5] == [10_000, 20_000, 30_000, 40_000, 80_000]
    assert core.stats.withheld_frames == 3


def test_answer_stops_at_the_configured_duration() -> None:
    core = RigCore(scenario(), RigConfig(duration_s=0.03))
    f = core.first_sample()
    n = 0
    while f is not None:
        f = core.answer(ActuatorFrame(n, f.seq, 0.0, 0.0, ModeFlags.NONE))
        n += 1
    assert core.finished and n == 4 and core.t_s == pytest.approx(0.03)
