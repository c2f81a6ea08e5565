"""Injected emulator faults: the frames the driver shows, and how the torque service reacts.

The closed loop here is the real torque controller core (LegController) fed by the real
emulator core's frames on a simulated 1 kHz clock, with the phase given as a clean
walking estimate so that every tick from calibration on is exercised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from exolink import can_codec as cc
from exolink.config import CanFaultConfig, ExoConfig, MotorEmulConfig
from exolink.errors import ConfigError
from exolink.messages import AssistState, GaitState, PhaseEstimate
from exolink.scenario import Scenario, ScenarioEvent
from services.motor_emul.actuator import ActuatorParams
from services.motor_emul.core import MotorEmulatorCore
from services.motor_emul.faults import CanFault, FaultInjector, ScenarioFaultSchedule
from services.motor_emul.torque_sensor import TorqueSensorSpec
from services.torque.controller import (
    BusAction,
    ControllerParams,
    LegController,
    LegInputs,
    frame_for,
)

R = cc.AK80_9_V1
NOMINAL = ActuatorParams.from_table3()
QUIET = TorqueSensorSpec(noise_std_nm=0.0)
CONFIG = ExoConfig()
DT = 1.0 / CONFIG.torque.rate_hz
SIGN = CONFIG.torque.mounting_sign
REPLY_TIMEOUT = CONFIG.torque.can_reply_timeout_s
FAULT_TIMEOUT = CONFIG.torque.can_fault_timeout_s


def _core(*faults: CanFault, seed: int = 0) -> MotorEmulatorCore:
    return MotorEmulatorCore(
        {"right": 1}, NOMINAL, sensor_spec=QUIET, faults=FaultInjector(faults, seed=seed)
    )


def _cmd(t_ff: float) -> bytes:
    return cc.encode_command(cc.MitCommand(0.0, 0.0, 0.0, 0.0, t_ff), R)


def _decode(frames: list[tuple[int, bytes]]) -> tuple[cc.MitReply | None, float | None]:
    reply = torque = None
    for arbitration_id, data in frames:
        frame = cc.classify_frame(arbitration_id, data, R)
        if isinstance(frame, cc.MitReply):
            reply = frame
        elif isinstance(frame, cc.TorqueSensorReading):
            torque = frame.torque_nm
    return reply, torque


@dataclass
class LoopRun:
    t: np.ndarray
    states: list[AssistState]
    command_nm: np.ndarray
    ref_nm: np.ndarray
    measured_nm: np.ndarray
    errors: list[cc.MitError] = field(default_factory=list)

    def first(self, state: AssistState) -> float:
        return next(t for t, s in zip(self.t, self.states, strict=True) if s == state)

    def tracking_error_pct(self, after_s: float = 1.0) -> float:
        mask = (self.t > after_s) & np.array([s == AssistState.ASSIST for s in self.states])
        rms = float(np.sqrt(np.mean((self.measured_nm[mask] - self.ref_nm[mask]) ** 2)))
        return 100.0 * rms / float(np.max(np.abs(self.ref_nm[mask])))


def _closed_loop(
    core: MotorEmulatorCore, duration_s: float, hook: dict[float, object] | None = None
) -> LoopRun:
    """LegController ↔ emulator core; replies are visible to the controller one tick later."""
    controller = LegController("right", ControllerParams.from_config(CONFIG.torque))
    controller.enable(0.0)
    core.set_human_knee(1, 0.0, 0.0)
    reply = reply_t = sensor = sensor_t = None
    rows, states, errors = [], [], []
    hooks = dict(hook or {})
    for tick in range(1, round(duration_s / DT) + 1):
        t = tick * DT
        for when in [w for w in hooks if w <= t]:
            hooks.pop(when)(core)  # type: ignore[operator]
        # The knee walks at 1 Hz so the coupling sees motion; the phase follows it.
        phase_pct = (t * 100.0) % 100.0
        core.set_human_knee(
            1, 0.3 * (1 - math.cos(2 * math.pi * t)), 0.6 * math.pi * math.sin(2 * math.pi * t)
        )
        phase = PhaseEstimate(side="right", state=GaitState.WALKING, phase_pct=phase_pct)
        out = controller.step(
            t,
            DT,
            LegInputs(
                phase=phase,
                phase_received_s=t,
                sensor_torque_nm=None if sensor is None else SIGN * sensor,
                sensor_received_s=sensor_t,
                reply=reply,
                reply_received_s=reply_t,
            ),
        )
        data = frame_for(out.action, SIGN * out.command_nm, R)
        frames = core.handle_frame(t, 1, data) if data is not None else core.poll(t)
        new_reply, new_torque = _decode(frames)
        if new_reply is not None:
            reply, reply_t = new_reply, t
            errors.append(cc.MitError(new_reply.error))
        if new_torque is not None:
            sensor, sensor_t = new_torque, t
        states.append(out.state)
        rows.append(
            (
                t,
                out.command_nm if out.action == BusAction.COMMAND else 0.0,
                out.ref_nm,
                SIGN * sensor if sensor is not None else 0.0,
            )
        )
    arr = np.array(rows)
    return LoopRun(arr[:, 0], states, arr[:, 1], arr[:, 2], arr[:, 3], errors)


def _assert_faulted_safely(run: LoopRun, fault_s: float, reason_code: cc.MitError) -> None:
    assert reason_code in run.errors
    t_fault = run.first(AssistState.FAULT)
    assert t_fault > fault_s
    after = run.t >= t_fault
    assert np.all(run.command_nm[after] == 0.0)
    assert all(s == AssistState.FAULT for s, a in zip(run.states, after, strict=True) if a)


# ----------------------------------------------------------------------------- baseline


def test_healthy_loop_assists_without_fault() -> None:
    run = _closed_loop(_core(), 3.0)
    assert AssistState.FAULT not in run.states
    assert run.states[-1] == AssistState.ASSIST
    assert run.tracking_error_pct() < 10.0


# ----------------------------------------------------------------------------- driver codes


def test_over_temperature_ramps_the_reported_temperature_then_faults() -> None:
    core = _core(CanFault("over_temperature", start_s=1.0, value=300.0))
    run = _closed_loop(core, 2.0)
    # 25 → 100 °C at 300 °C/s takes 0.25 s: the firmware's own threshold sets the code.
    t_fault = run.first(AssistState.FAULT)
    assert 1.24 < t_fault < 1.28
    _assert_faulted_safely(run, 1.0, cc.MitError.OVER_TEMPERATURE)
    assert core.motor(1).temperature_c > 100.0
    # The gate is off: the winding carries no current any more.
    assert core.motor(1).current_a == 0.0


def test_stuck_encoder_freezes_position_then_reports_encoder_code() -> None:
    core = _core(CanFault("encoder_stuck", start_s=0.5))
    core.set_human_knee(1, 0.0, 0.0)
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    core.set_human_knee(1, 0.1, 2.0)
    before, _ = _decode(core.handle_frame(0.499, 1, _cmd(0.0)))
    frozen, _ = _decode(core.handle_frame(0.5, 1, _cmd(0.0)))
    core.set_human_knee(1, 0.2, 2.0)
    still, _ = _decode(core.handle_frame(0.503, 1, _cmd(0.0)))
    assert before is not None and frozen is not None and still is not None
    assert frozen.error == still.error == cc.MitError.NONE
    # Zero velocity, to the 12-bit field's LSB (0 is not exactly representable).
    assert still.position == frozen.position and abs(still.velocity) < 0.025
    # Detection rule: ENCODER after encoder_detect_s (5 ms) of a frozen reading, latched.
    detected, _ = _decode(core.handle_frame(0.5051, 1, _cmd(0.0)))
    assert detected is not None and detected.error == cc.MitError.ENCODER
    assert detected.position == frozen.position
    run = _closed_loop(_core(CanFault("encoder_stuck", start_s=1.0, duration_s=0.2)), 2.0)
    _assert_faulted_safely(run, 1.0, cc.MitError.ENCODER)
    assert run.first(AssistState.FAULT) < 1.0 + 0.005 + 3 * DT


def test_over_current_code_faults_the_torque_service() -> None:
    core = _core()

    def over_current(c: MotorEmulatorCore) -> None:
        c.motor(1).firmware.inject_fault(cc.MitError.OVER_CURRENT)

    run = _closed_loop(core, 2.0, {1.0: over_current})
    _assert_faulted_safely(run, 1.0, cc.MitError.OVER_CURRENT)
    assert run.first(AssistState.FAULT) <= 1.0 + 2 * DT


def test_current_sensor_bias_shows_as_torque_mismatch() -> None:
    bias = 1.0
    core = _core(CanFault("current_bias", start_s=0.0, value=bias))
    core.set_human_knee(1, 0.0, 0.0)
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    for k in range(1, 201):
        frames = core.handle_frame(k * 1e-3, 1, _cmd(5.0))
    reply, sensor = _decode(frames)
    assert reply is not None and sensor is not None
    # The loop regulates the *measured* current: the reply says 5 N·m, the shaft gives less.
    assert reply.torque == pytest.approx(5.0, abs=0.05)
    expected = 5.0 - NOMINAL.k_t * NOMINAL.gear_ratio * bias
    assert sensor == pytest.approx(expected, abs=0.15)
    assert core.motor(1).current_a == pytest.approx(5.0 / (NOMINAL.k_t * 9) - bias, rel=0.02)


# ----------------------------------------------------------------------------- bus faults


def test_silence_zeroes_torque_within_reply_timeout_and_faults_after_fault_timeout() -> None:
    start = 1.5
    core = _core(CanFault("silence", start_s=start, duration_s=1.0))
    run = _closed_loop(core, 2.5)
    assert run.states[round(start / DT) - 2] == AssistState.ASSIST
    zero_by = start + REPLY_TIMEOUT + 2 * DT
    late = (run.t > zero_by) & (run.t < start + 1.0)
    assert np.all(run.command_nm[late] == 0.0)
    t_fault = run.first(AssistState.FAULT)
    assert start + FAULT_TIMEOUT <= t_fault <= start + FAULT_TIMEOUT + 2 * DT
    assert np.all(run.command_nm[run.t >= t_fault] == 0.0)
    # The driver saw no command either: its watchdog zeroed the current after 50 ms.
    assert core.motor(1).firmware.watchdog_trips >= 1
    assert core.lost > 0 and core.faults.silenced == core.lost


def test_silenced_driver_neither_acts_nor_replies() -> None:
    core = _core(CanFault("silence", start_s=0.1, duration_s=0.1))
    assert core.handle_frame(0.05, 1, cc.ENTER_MOTOR_MODE)
    assert core.handle_frame(0.15, 1, cc.EXIT_MOTOR_MODE) == []
    assert core.motor(1).firmware.mode.value == "motor"
    assert core.handle_frame(0.2, 1, _cmd(1.0))  # bus back: replies again


def test_delayed_replies_are_released_when_due() -> None:
    core = _core(CanFault("delay", start_s=0.0, value=3.0))
    assert core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE) == []
    assert core.poll(0.0029) == []
    frames = core.poll(0.003)
    assert [arb for arb, _ in frames] == [cc.REPLY_ARBITRATION_ID, 0x101]
    assert core.pending_frames == 0
    # A modest delay stays inside the torque service's reply timeout: no fault.
    run = _closed_loop(_core(CanFault("delay", start_s=0.0, value=3.0)), 2.0)
    assert AssistState.FAULT not in run.states and run.states[-1] == AssistState.ASSIST


def test_dropped_frames_at_a_modest_rate_degrade_tracking_but_do_not_fault() -> None:
    baseline = _closed_loop(_core(), 3.0).tracking_error_pct()
    core = _core(CanFault("drop", start_s=0.0, value=0.05), seed=3)
    run = _closed_loop(core, 3.0)
    assert AssistState.FAULT not in run.states
    assert 0.03 < core.faults.dropped / round(3.0 / DT) < 0.07
    degraded = run.tracking_error_pct()
    assert degraded < max(3 * baseline, baseline + 5.0)


def test_drops_are_seeded_and_reproducible() -> None:
    counts = []
    for _ in range(2):
        core = _core(CanFault("drop", start_s=0.0, value=0.3), seed=7)
        core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
        answered = [bool(core.handle_frame(k * 1e-3, 1, _cmd(0.0))) for k in range(1, 500)]
        counts.append(answered)
    assert counts[0] == counts[1] and 0.6 < np.mean(counts[0]) < 0.8


def test_side_selects_the_motor() -> None:
    core = MotorEmulatorCore(
        {"right": 1, "left": 2},
        NOMINAL,
        sensor_spec=QUIET,
        faults=FaultInjector([CanFault("silence", 0.0, side="left")]),
    )
    assert core.handle_frame(0.001, 1, cc.ENTER_MOTOR_MODE)
    assert core.handle_frame(0.002, 2, cc.ENTER_MOTOR_MODE) == []


# ----------------------------------------------------------------------------- configuration


def test_faults_from_config_reach_the_core() -> None:
    config = MotorEmulConfig(
        faults=[
            CanFaultConfig(kind="silence", start_s=0.5, duration_s=0.1),
            CanFaultConfig(kind="current_bias", value=0.5, side="right"),
        ],
        encoder_fault_detect_s=0.01,
    )
    core = MotorEmulatorCore.from_config(config, R, t0_s=100.0)
    assert core.faults.encoder_detect_s == 0.01
    assert core.handle_frame(100.4, 1, cc.ENTER_MOTOR_MODE)
    assert core.handle_frame(100.55, 1, _cmd(0.0)) == []  # relative to t0_s
    assert core.motor("right").firmware.current_bias_a == 0.5


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kind": "drop"},
        {"kind": "drop", "value": 1.5},
        {"kind": "delay", "value": -1.0},
        {"kind": "current_bias"},
        {"kind": "silence", "value": 1.0},
        {"kind": "over_temperature", "value": -5.0},
        {"kind": "melt"},
        {"kind": "silence", "duration_s": 0.0},
    ],
)
def test_invalid_fault_settings_fail_loudly(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        CanFaultConfig(**kwargs)
    with pytest.raises(ConfigError):
        CanFault(kwargs["kind"], 0.0, kwargs.get("duration_s"), kwargs.get("value"))


def test_scenario_can_fault_events_validate_and_release_on_the_simulation_clock() -> None:
    scenario = Scenario(
        name="x",
        description="y",
        events=[
            ScenarioEvent(t=2.0, action="can_fault", fault="silence", duration_s=0.5, side="right"),
            ScenarioEvent(t=5.0, action="can_fault", fault="drop", value=0.1),
            ScenarioEvent(
                t=1.0,
                action="imu_fault",
                side="left",
                segment="thigh",
                fault="dropout",
                duration_s=0.5,
            ),
        ],
    )
    assert [e.t for e in scenario.can_fault_events()] == [2.0, 5.0]
    schedule = ScenarioFaultSchedule.from_scenario(scenario)
    assert schedule.due(1.99, 11.99) == []
    (released,) = schedule.due(2.01, 12.01)  # checked 10 ms late: back-dated
    assert released.kind == "silence" and released.side == "right"
    assert released.start_s == pytest.approx(12.0) and released.duration_s == 0.5
    assert schedule.pending == 1
    for bad in (
        {"fault": "dropout", "duration_s": 1.0},
        {"fault": "drop"},
        {"fault": "silence", "segment": "thigh"},
    ):
        with pytest.raises(ValueError):
            ScenarioEvent(t=0.0, action="can_fault", **bad)
    with pytest.raises(ValueError):
        ScenarioEvent(
            t=0.0, action="imu_fault", side="left", segment="thigh", fault="silence", duration_s=1.0
        )


def test_lockstep_simulation_with_configured_silence_faults() -> None:
    from offline.lockstep import simulate

    config = ExoConfig()
    config.motor_emul.faults = [CanFaultConfig(kind="silence", start_s=1.0, duration_s=1.0)]
    result = simulate(config, "walk-1.0", duration_s=1.5)
    t_fault = next(t for t, s in zip(result.t_s, result.states, strict=True) if s == "FAULT")
    assert 1.0 + FAULT_TIMEOUT <= t_fault <= 1.0 + FAULT_TIMEOUT + 0.005
    assert np.all(result.command_nm[result.t_s >= t_fault] == 0.0)
