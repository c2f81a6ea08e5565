"""The emulated STM32 firmware, torque sensor and emulator core, driven through real frames."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np
import pytest

from exolink import can_codec as cc
from exolink.config import MotorEmulConfig
from exolink.errors import ConfigError
from services.motor_emul.actuator import ActuatorParams
from services.motor_emul.core import ClockError, MotorEmulatorCore
from services.motor_emul.firmware import (
    ENCODER_BITS,
    TRANSITIONS,
    FirmwareConfig,
    FirmwareMode,
    MitFirmware,
)
from services.motor_emul.physics import ActuatorPhysics
from services.motor_emul.torque_sensor import TorqueSensor, TorqueSensorSpec

R = cc.AK80_9_V1
NOMINAL = ActuatorParams.from_table3()
QUIET = TorqueSensorSpec(noise_std_nm=0.0)


def _core(params: ActuatorParams = NOMINAL, **kwargs) -> MotorEmulatorCore:  # noqa: ANN003
    kwargs.setdefault("sensor_spec", QUIET)
    return MotorEmulatorCore({"right": 1, "left": 2}, params, **kwargs)


def _cmd(
    t_ff: float = 0.0, p: float = 0.0, v: float = 0.0, kp: float = 0.0, kd: float = 0.0
) -> bytes:
    return cc.encode_command(cc.MitCommand(p, v, kp, kd, t_ff), R)


def _reply(frames: list[tuple[int, bytes]]) -> cc.MitReply:
    (reply_id, reply_data), _ = frames
    assert reply_id == cc.REPLY_ARBITRATION_ID
    return cc.decode_reply(reply_data, R)


def _sensor(frames: list[tuple[int, bytes]]) -> cc.TorqueSensorReading:
    _, (sensor_id, sensor_data) = frames
    reading = cc.classify_frame(sensor_id, sensor_data, R)
    assert isinstance(reading, cc.TorqueSensorReading)
    return reading


def _hold(
    core: MotorEmulatorCore, motor_id: int, t0: float, t1: float, data: bytes, period: float = 0.005
) -> list[tuple[int, bytes]]:
    """Send the same command every ``period`` from t0 to t1 (keeps the watchdog fed)."""
    frames: list[tuple[int, bytes]] = []
    for k in range(math.floor((t1 - t0) / period + 1e-9) + 1):
        frames = core.handle_frame(t0 + k * period, motor_id, data)
    return frames


# ----------------------------------------------------------------------------- modes


def test_transition_table_is_complete_and_right() -> None:
    assert set(TRANSITIONS) == {(m, s) for m in FirmwareMode for s in cc.SpecialCommand}
    for mode in FirmwareMode:
        assert TRANSITIONS[(mode, cc.SpecialCommand.ENTER_MOTOR_MODE)] is FirmwareMode.MOTOR
        assert TRANSITIONS[(mode, cc.SpecialCommand.EXIT_MOTOR_MODE)] is FirmwareMode.REST
        assert TRANSITIONS[(mode, cc.SpecialCommand.SET_ZERO)] is mode


def test_replies_to_every_frame_and_ignores_commands_outside_motor_mode() -> None:
    core = _core()
    frames = core.handle_frame(0.001, 1, _cmd(t_ff=5.0))
    assert [frame_id for frame_id, _ in frames] == [0x000, 0x101]
    assert _reply(frames).motor_id == 1
    assert core.motor(1).firmware.commands_ignored == 1
    core.advance_to(0.02)
    assert core.motor(1).current_a == 0.0
    assert core.motor(1).mode is FirmwareMode.REST
    frames = core.handle_frame(0.021, 2, cc.SET_ZERO)
    assert _reply(frames).motor_id == 2 and core.motor(2).mode is FirmwareMode.REST


def test_constant_torque_command_is_tracked_and_reported() -> None:
    core = _core()
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    frames = _hold(core, 1, 0.001, 0.1, _cmd(t_ff=5.0))
    motor = core.motor(1)
    assert motor.tau_a_nm(core.time_s) == pytest.approx(5.0, abs=0.02)
    assert motor.current_a == pytest.approx(5.0 / (NOMINAL.k_t * NOMINAL.gear_ratio), rel=0.01)
    reply = _reply(frames)
    assert reply.torque == pytest.approx(5.0, abs=0.03)
    assert reply.error is cc.MitError.NONE
    assert _sensor(frames).torque_nm == pytest.approx(5.0, abs=0.05)
    # With the knee still, the exo deflects the coupling spring: θ_2 = τ/k_c.
    assert reply.position == pytest.approx(5.0 / NOMINAL.k_c, abs=0.002)
    # The other motor was never enabled.
    assert core.motor(2).current_a == 0.0


def test_current_is_clamped_at_i_max() -> None:
    core = _core()
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    frames = _hold(core, 1, 0.001, 0.1, _cmd(t_ff=18.0))
    assert core.motor(1).current_a == pytest.approx(NOMINAL.i_max_a, rel=1e-3)
    assert _reply(frames).torque == pytest.approx(NOMINAL.torque_limit_nm, abs=0.02)


def test_watchdog_zeroes_current_but_stays_in_motor_mode() -> None:
    core = _core()
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    core.handle_frame(0.010, 1, _cmd(t_ff=6.0))
    i_ref = 6.0 / (NOMINAL.k_t * NOMINAL.gear_ratio)
    motor = core.motor(1)
    core.advance_to(0.0595)
    assert not motor.firmware.watchdog_tripped
    assert motor.current_a == pytest.approx(i_ref, rel=0.01)
    core.advance_to(0.064)
    assert motor.firmware.watchdog_tripped
    # Held near zero (the loop still fights the back-EMF of the unwinding spring).
    assert abs(motor.current_a) < 0.02 * i_ref
    assert motor.mode is FirmwareMode.MOTOR
    # The next command brings torque back.
    _hold(core, 1, 0.065, 0.1, _cmd(t_ff=6.0))
    assert motor.current_a == pytest.approx(i_ref, rel=0.01)
    assert not motor.firmware.watchdog_tripped


def test_exit_motor_mode_opens_the_winding() -> None:
    core = _core()
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    _hold(core, 1, 0.001, 0.05, _cmd(t_ff=5.0))
    core.handle_frame(0.051, 1, cc.EXIT_MOTOR_MODE)
    core.advance_to(0.0512)
    assert core.motor(1).current_a == 0.0
    assert core.motor(1).voltage_v == 0.0
    # The spring unwinds through the free rotor.
    core.advance_to(0.2)
    assert abs(core.motor(1).tau_a_nm(core.time_s)) < 0.01


def test_position_control_and_encoder_quantisation() -> None:
    free = NOMINAL.with_coupling(k_c=0.0)
    core = _core(free)
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    frames = _hold(core, 1, 0.001, 0.5, _cmd(p=0.5, kp=40.0, kd=1.0))
    reply = _reply(frames)
    assert reply.position == pytest.approx(0.5, abs=0.003)
    measured, _ = core.motor(1).firmware.measured_position_velocity(core.motor(1).plant)
    output_lsb = 2 * math.pi / (1 << ENCODER_BITS) / NOMINAL.gear_ratio
    assert measured / output_lsb == pytest.approx(round(measured / output_lsb), abs=1e-6)
    assert abs(measured - core.motor(1).plant.theta_out) < output_lsb


def test_set_zero_makes_the_current_position_zero() -> None:
    free = NOMINAL.with_coupling(k_c=0.0)
    core = _core(free)
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    _hold(core, 1, 0.001, 0.3, _cmd(p=1.0, kp=40.0, kd=1.0))
    frames = core.handle_frame(0.301, 1, cc.SET_ZERO)
    assert abs(_reply(frames).position) <= R.lsb("p")
    assert core.motor(1).mode is FirmwareMode.MOTOR
    # Commands are now relative to the new zero: p_des 0.2 moves 0.2 further.
    before = core.motor(1).plant.theta_out
    _hold(core, 1, 0.302, 0.6, _cmd(p=0.2, kp=40.0, kd=1.0))
    assert core.motor(1).plant.theta_out - before == pytest.approx(0.2, abs=0.003)


def test_voltage_saturation_with_anti_windup() -> None:
    # Table 3's large b_m keeps a free rotor below 170 rad/s (back-EMF < 7 V), so 48 V never
    # saturates in steady state; an 8 V supply does.
    free = dataclasses.replace(NOMINAL.with_coupling(k_c=0.0), v_max=8.0)
    core = _core(free)
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    motor = core.motor(1)
    _hold(core, 1, 0.001, 0.2, _cmd(t_ff=14.0))
    assert motor.voltage_v == pytest.approx(free.v_max)
    # Saturated: current is what 8 V can push against the back-EMF, not the 7 A asked for.
    stalled = free.v_max / (free.r_ohm + free.k_b * free.k_t / free.b_m)
    assert motor.current_a == pytest.approx(stalled, rel=0.01)
    assert abs(motor.firmware._integral_v) < 1.5 * free.v_max
    # Zero torque: without windup, current follows within a couple of loop time constants.
    core.handle_frame(0.201, 1, _cmd(t_ff=0.0))
    core.advance_to(0.2035)
    assert abs(motor.current_a) < 0.1


def test_thermal_model_and_automatic_over_temperature() -> None:
    # A small thermal mass so that the test runs in seconds of simulated time.
    config = FirmwareConfig(
        thermal_capacitance_j_per_k=0.5, over_temperature_c=60.0, over_temperature_hysteresis_c=5.0
    )
    core = _core(firmware_config=config)
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    motor = core.motor(1)
    i = 4.0
    t_ff = i * NOMINAL.k_t * NOMINAL.gear_ratio
    frames = _hold(core, 1, 0.001, 0.3, _cmd(t_ff=t_ff), period=0.01)
    steady = 25.0 + i * i * NOMINAL.r_ohm * config.thermal_resistance_k_per_w  # 47.6 °C
    tau_th = config.thermal_resistance_k_per_w * config.thermal_capacitance_j_per_k
    expected = steady + (25.0 - steady) * math.exp(-0.3 / tau_th)
    assert motor.temperature_c == pytest.approx(expected, abs=0.5)
    assert _reply(frames).temperature_c == round(motor.temperature_c)
    # Twice the current: the steady state (≈115 °C) is far above the 60 °C threshold.
    frames = _hold(core, 1, 0.31, 1.5, _cmd(t_ff=2 * t_ff), period=0.01)
    assert motor.error is cc.MitError.OVER_TEMPERATURE
    assert _reply(frames).error is cc.MitError.OVER_TEMPERATURE
    assert motor.current_a == 0.0  # gate off while faulted
    # It cools, clears itself below 55 °C, and the loop resumes.
    _hold(core, 1, 1.51, 4.0, _cmd(t_ff=0.0), period=0.01)
    assert motor.temperature_c < 55.0
    assert motor.error is cc.MitError.NONE
    frames = _hold(core, 1, 4.01, 4.1, _cmd(t_ff=t_ff), period=0.01)
    assert _reply(frames).torque == pytest.approx(t_ff, abs=0.05)


@pytest.mark.parametrize("code", [cc.MitError.OVER_CURRENT, cc.MitError.ENCODER])
def test_injected_faults_disable_output_until_cleared(code: cc.MitError) -> None:
    core = _core()
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    _hold(core, 1, 0.001, 0.05, _cmd(t_ff=5.0))
    motor = core.motor(1)
    motor.firmware.inject_fault(code, motor.plant)
    frozen = _reply(core.handle_frame(0.0505, 1, _cmd(t_ff=5.0))).position
    frames = _hold(core, 1, 0.051, 0.15, _cmd(t_ff=5.0))
    assert _reply(frames).error is code
    assert motor.current_a == 0.0
    if code is cc.MitError.ENCODER:
        assert _reply(frames).position == frozen  # a dead encoder reports no motion
        assert motor.plant.theta_out != pytest.approx(frozen, abs=1e-3)
    motor.firmware.clear_fault()
    frames = _hold(core, 1, 0.151, 0.25, _cmd(t_ff=5.0))
    assert _reply(frames).error is cc.MitError.NONE
    assert _reply(frames).torque == pytest.approx(5.0, abs=0.03)
    with pytest.raises(ConfigError):
        motor.firmware.inject_fault(cc.MitError.NONE)


def test_fused_control_loop_equals_plain_stepping() -> None:
    # The firmware inlines the plant update for speed; a straightforward reference loop
    # built on ActuatorPhysics.step_driven must give bit-identical states.
    params = NOMINAL.with_coupling(b_c=0.03)
    config = FirmwareConfig()
    firmware = MitFirmware(1, params, config)
    plant = ActuatorPhysics(params, 50e-6)
    reference = ActuatorPhysics(params, 50e-6)
    firmware.receive(0.0, cc.MotorSpecialFrame(1, cc.SpecialCommand.ENTER_MOTOR_MODE), plant)
    command = cc.MitCommand(0.2, 0.0, 30.0, 0.4, 1.5)
    firmware.receive(0.0, cc.MotorCommandFrame(1, command), plant)
    steps, theta_h, theta_h_dot = 400, 0.05, 0.3
    firmware.run(plant, 0.0, steps, theta_h, theta_h_dot)

    w_c = 2 * math.pi * config.current_loop_bandwidth_hz
    kp_i, ki_dt = params.l_h * w_c, params.r_ohm * w_c * 50e-6
    integral = 0.0
    counts = (1 << ENCODER_BITS) / (2 * math.pi)
    n = params.gear_ratio
    for k in range(steps):
        position = math.floor(reference.theta_m * counts) / counts * (1.0 / n)
        tau = 30.0 * (command.p_des - position) + 0.4 * (0.0 - reference.omega_m * (1.0 / n)) + 1.5
        i_ref = max(-params.i_max_a, min(params.i_max_a, tau / (params.k_t * n)))
        error = i_ref - reference.current_a
        voltage = kp_i * error + integral
        assert abs(voltage) < params.v_max  # this scenario never saturates
        integral += ki_dt * error
        age = (k + 0.5) * 50e-6
        reference.step_driven(voltage, theta_h + theta_h_dot * age, theta_h_dot)
    assert (plant.current_a, plant.omega_m, plant.theta_m) == pytest.approx(
        (reference.current_a, reference.omega_m, reference.theta_m), rel=1e-12, abs=1e-15
    )


def test_torque_mode_bandwidth_is_near_40_hz() -> None:
    def gain(frequency_hz: float, rate_hz: float = 4000.0, cycles: int = 5) -> float:
        core = MotorEmulatorCore({"right": 1}, NOMINAL, sensor_spec=QUIET)
        core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
        motor = core.motor(1)
        times, commanded, measured = [], [], []
        for k in range(1, int(cycles / frequency_hz * rate_hz) + 1):
            t = k / rate_hz
            tau = 4.0 * math.sin(2 * math.pi * frequency_hz * t)
            core.handle_frame(t, 1, _cmd(t_ff=tau))
            times.append(t)
            commanded.append(tau)
            measured.append(motor.tau_a_nm(core.time_s))
        t_arr = np.array(times)
        keep = t_arr > t_arr[-1] / 2
        phasor = np.exp(-2j * math.pi * frequency_hz * t_arr[keep])
        return abs((np.array(measured)[keep] * phasor).sum()) / abs(
            (np.array(commanded)[keep] * phasor).sum()
        )

    assert gain(5.0) == pytest.approx(1.0, abs=0.01)
    assert gain(36.0) > 1 / math.sqrt(2) > gain(46.0)


# ----------------------------------------------------------------------------- torque sensor


def test_torque_sensor_quantises_saturates_and_counts() -> None:
    sensor = TorqueSensor(1, QUIET)
    assert sensor.read(3.14).torque_nm == pytest.approx(3.1)
    assert sensor.read(-3.16).torque_nm == pytest.approx(-3.2)
    high = sensor.read(55.0)
    assert high.saturated and high.torque_nm == pytest.approx(40.0)
    low = sensor.read(-40.0)
    assert low.saturated and low.torque_nm == pytest.approx(-40.0)
    assert not sensor.read(39.9).saturated
    assert [sensor.read(0.0).counter for _ in range(3)] == [5, 6, 7]
    sensor.counter = 0xFFFF
    assert sensor.read(0.0).counter == 0xFFFF and sensor.read(0.0).counter == 0
    sensor.fault = True
    decoded = cc.decode_torque_sensor(sensor.frame(1.0))
    assert decoded.fault and decoded.sensor_id == 1
    with pytest.raises(ConfigError):
        TorqueSensorSpec(resolution_nm=0.001)
    with pytest.raises(ConfigError):
        TorqueSensorSpec(noise_std_nm=-1.0)


def test_torque_sensor_noise_is_seeded_gaussian() -> None:
    spec = TorqueSensorSpec(noise_std_nm=0.02)

    def stream(seed: int) -> list[float]:
        sensor = TorqueSensor(1, spec, seed=seed)
        return [sensor.read(1.05).torque_nm for _ in range(50)]

    # Same seed, same readings; another seed, another stream.
    assert stream(7) == stream(7)
    assert stream(7) != stream(8)
    # Statistics: exactly between two codes, noise splits the readings about evenly; at a
    # code centre only |noise| > 0.05 N·m (2.5 σ, 1.2 %) moves the reading.
    sensor = TorqueSensor(1, spec, seed=3)
    between = Counter(round(sensor.read(1.05).torque_nm, 1) for _ in range(4000))
    assert set(between) == {1.0, 1.1}
    assert 0.45 < between[1.0] / 4000 < 0.55
    centre = Counter(round(sensor.read(1.0).torque_nm, 1) for _ in range(20000))
    assert 0.006 < 1 - centre[1.0] / 20000 < 0.02


# ----------------------------------------------------------------------------- core


@pytest.mark.parametrize(
    ("arbitration_id", "data", "kwargs"),
    [
        (1, cc.ENTER_MOTOR_MODE[:7], {}),
        (1, cc.ENTER_MOTOR_MODE, {"is_extended_id": True}),
        (1, cc.ENTER_MOTOR_MODE, {"is_remote_frame": True}),
        (0x300, cc.ENTER_MOTOR_MODE, {}),
        (0x000, bytes(8), {}),
    ],
)
def test_malformed_frames_are_counted_and_never_acted_on(
    arbitration_id: int, data: bytes, kwargs: dict
) -> None:
    core = _core()
    assert core.handle_frame(0.001, arbitration_id, data, **kwargs) == []
    assert core.malformed == 1 and core.handled == 0
    assert core.last_malformed
    assert core.motor(1).mode is FirmwareMode.REST


def test_frames_for_others_are_ignored() -> None:
    core = _core()
    assert core.handle_frame(0.001, 5, cc.ENTER_MOTOR_MODE) == []
    reply = cc.encode_reply(cc.MitReply(1, 0.0, 0.0, 0.0, 25.0), R)
    assert core.handle_frame(0.002, 0x000, reply) == []
    sensor = cc.encode_torque_sensor(cc.TorqueSensorReading(1, 0.0))
    assert core.handle_frame(0.003, 0x101, sensor) == []
    assert (core.ignored, core.malformed, core.handled) == (3, 0, 0)
    assert all(m.mode is FirmwareMode.REST for m in core.motors.values())


def test_core_time_is_monotonic_and_in_whole_steps() -> None:
    core = _core(t0_s=100.0)
    core.advance_to(100.012345)
    assert core.time_s == pytest.approx(100.01230, abs=1e-9)
    core.advance_to(100.012345)
    with pytest.raises(ClockError):
        core.advance_to(100.01)


def test_human_knee_backdrives_an_unpowered_motor() -> None:
    core = _core()
    w = 2 * math.pi
    torques = []
    for k in range(1, 1001):
        t = k * 0.001
        core.advance_to(t)
        core.set_human_knee("right", 0.5 * math.sin(w * t), 0.5 * w * math.cos(w * t))
        frames = core.handle_frame(t, 1, cc.EXIT_MOTOR_MODE)
        torques.append(_sensor(frames).torque_nm)
    # Open winding: the wearer drags the reflected rotor, τ ≈ −n²b_m·θ̇_h (≈ 2.5 N·m peak).
    peak = NOMINAL.output_damping * 0.5 * w
    assert max(torques[200:]) == pytest.approx(peak, abs=0.3)
    assert min(torques[200:]) == pytest.approx(-peak, abs=0.3)
    assert core.motor("left").tau_a_nm(core.time_s) == 0.0
    with pytest.raises(ConfigError):
        core.set_human_knee("center", 0.0, 0.0)
    with pytest.raises(ConfigError):
        core.set_human_knee(1, math.nan, 0.0)


def test_knee_extrapolation_is_bounded() -> None:
    core = _core()
    core.set_human_knee(1, 0.1, 2.0)
    motor = core.motor(1)
    assert motor.human_at(0.010)[0] == pytest.approx(0.12)
    horizon = motor.firmware.config.human_extrapolation_s
    assert motor.human_at(5.0)[0] == pytest.approx(0.1 + 2.0 * horizon)


def test_core_from_config_and_telemetry(tmp_path) -> None:  # noqa: ANN001
    path = tmp_path / "actuator.json"
    NOMINAL.to_json(path)
    config = MotorEmulConfig(
        motor_ids={"right": 3},
        actuator_file=str(path),
        k_c_nm_per_rad=250.0,
        physics_dt_s=100e-6,
        watchdog_s=0.02,
        torque_noise_std_nm=0.0,
    )
    core = MotorEmulatorCore.from_config(config, cc.AK80_9_V2, t0_s=1.0)
    motor = core.motor("right")
    assert motor.motor_id == 3 and motor.params.k_c == 250.0
    assert motor.plant.dt_s == 100e-6 and motor.firmware.config.watchdog_s == 0.02
    frames = core.handle_frame(1.001, 3, cc.ENTER_MOTOR_MODE)
    assert cc.decode_reply(frames[0][1], cc.AK80_9_V2).motor_id == 3
    telemetry = core.telemetry()[3]
    assert set(telemetry) == {
        "current_a",
        "voltage_v",
        "tau_a_nm",
        "temperature_c",
        "mode",
        "error",
        "current_bias_a",
    }
    assert telemetry["mode"] == "motor" and telemetry["error"] == "NONE"
    with pytest.raises(ConfigError):
        MotorEmulatorCore({"right": 1, "left": 1})
    with pytest.raises(ConfigError):
        MotorEmulatorCore({"right": 200})


def test_first_knee_sample_straps_the_exo_on_relaxed() -> None:
    core = _core()
    core.set_human_knee("right", 0.6, 0.0)
    motor = core.motor("right")
    assert motor.plant.theta_out == pytest.approx(0.6)
    assert motor.tau_a_nm(core.time_s) == pytest.approx(0.0, abs=1e-9)
    # Later samples move only the wearer; the coupling then carries torque.
    core.set_human_knee("right", 0.62, 0.0)
    assert motor.plant.theta_out == pytest.approx(0.6)
    assert motor.tau_a_nm(core.time_s) == pytest.approx(-NOMINAL.k_c * 0.02)


def _reference_torque_mode(
    params: ActuatorParams,
    config: FirmwareConfig,
    t_ff: float,
    steps: int,
    theta_h: float,
    theta_h_dot: float,
    plant: ActuatorPhysics,
) -> None:
    """Step-by-step torque mode with the PI clamp and conditional integration."""
    w_c = 2 * math.pi * config.current_loop_bandwidth_hz
    kp_i, ki_dt = params.l_h * w_c, params.r_ohm * w_c * plant.dt_s
    i_ref = max(-params.i_max_a, min(params.i_max_a, t_ff / (params.k_t * params.gear_ratio)))
    integral = 0.0
    for k in range(steps):
        error = i_ref - plant.current_a
        voltage = kp_i * error + integral
        if voltage > params.v_max:
            voltage = params.v_max
            integral += ki_dt * error if error < 0 else 0.0
        elif voltage < -params.v_max:
            voltage = -params.v_max
            integral += ki_dt * error if error > 0 else 0.0
        else:
            integral += ki_dt * error
        plant.step_driven(voltage, theta_h + theta_h_dot * (k + 0.5) * plant.dt_s, theta_h_dot)


@pytest.mark.parametrize("t_ff, theta_h_dot", [(1.5, 0.3), (-4.0, 6.0), (30.0, -8.0)])
def test_torque_mode_blocks_equal_step_by_step(t_ff, theta_h_dot) -> None:
    """Torque mode takes exact multi-step blocks while the PI is unclamped (the last case
    saturates the voltage at first and steps one by one there)."""
    params = NOMINAL.with_coupling(b_c=0.03)
    config = FirmwareConfig(human_extrapolation_s=1.0)
    firmware = MitFirmware(1, params, config)
    plant = ActuatorPhysics(params, 50e-6)
    reference = ActuatorPhysics(params, 50e-6)
    firmware.receive(0.0, cc.MotorSpecialFrame(1, cc.SpecialCommand.ENTER_MOTOR_MODE), plant)
    firmware.receive(0.0, cc.MotorCommandFrame(1, cc.MitCommand(0.0, 0.0, 0.0, 0.0, t_ff)), plant)
    steps, theta_h = 300, 0.05
    firmware.run(plant, 0.0, steps, theta_h, theta_h_dot)
    _reference_torque_mode(params, config, t_ff, steps, theta_h, theta_h_dot, reference)
    assert (plant.current_a, plant.omega_m, plant.theta_m) == pytest.approx(
        (reference.current_a, reference.omega_m, reference.theta_m), rel=1e-9, abs=1e-12
    )
