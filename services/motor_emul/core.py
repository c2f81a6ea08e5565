"""The motor emulator core: firmware + physics + torque sensor per motor, frames in, frames out.

Pure and clock-injected: the caller passes the time with every call and sends the frames
this returns. ``handle_frame`` first integrates the physics up to the frame's time, then
lets the addressed motor's firmware act on it, and returns that motor's MIT reply and
its torque-sensor frame (the sensor is a separate node on the real bus; here it reports
right after each reply so the host always pairs a command with a fresh τ_a).

Injected faults (:class:`~services.motor_emul.faults.FaultInjector`, times relative to
``t0_s``) act here: a lost or silenced frame is never seen by the firmware and gets no
reply; a delayed reply is held and returned by a later ``handle_frame``/``poll`` call once
due; hardware faults are applied to the firmware at every ``advance_to``.

Frames that are malformed are counted in ``malformed`` and dropped, never acted on.
Well-formed frames that are not for us (other motor ids, other nodes' replies or sensor
frames) are counted in ``ignored``.
"""

from __future__ import annotations

import heapq
from collections.abc import Mapping
from dataclasses import dataclass

from exolink.can_codec import (
    AK80_9_V1,
    REPLY_ARBITRATION_ID,
    MitError,
    MitRanges,
    MotorCommandFrame,
    MotorSpecialFrame,
    classify_frame,
    encode_reply,
    torque_sensor_arbitration_id,
)
from exolink.config import MotorEmulConfig
from exolink.errors import CanProtocolError, ConfigError, ExoError
from services.motor_emul.actuator import ActuatorParams, actuator_from_config
from services.motor_emul.faults import CanFault, FaultInjector
from services.motor_emul.firmware import FirmwareConfig, FirmwareMode, MitFirmware
from services.motor_emul.physics import ActuatorPhysics
from services.motor_emul.torque_sensor import TorqueSensor, TorqueSensorSpec


class ClockError(ExoError, ValueError):
    """The emulator was asked to go back in time (a caller bug: time must be monotonic)."""


@dataclass
class HumanKnee:
    """Latest knee angle of the wearer and the emulator time it was given at."""

    theta_rad: float = 0.0
    theta_dot_rad_s: float = 0.0
    t_s: float = 0.0


class EmulatedMotor:
    """One actuator: its firmware, plant, torque sensor and the wearer's knee."""

    def __init__(
        self,
        motor_id: int,
        side: str | None,
        params: ActuatorParams,
        firmware_config: FirmwareConfig,
        sensor_spec: TorqueSensorSpec,
        dt_s: float,
        t0_s: float,
        seed: int,
    ) -> None:
        self.motor_id = motor_id
        self.side = side
        self.params = params
        self.plant = ActuatorPhysics(params, dt_s)
        self.firmware = MitFirmware(motor_id, params, firmware_config, t0_s=t0_s)
        self.sensor = TorqueSensor(motor_id, sensor_spec, seed=seed)
        self.human = HumanKnee(t_s=t0_s)
        # False until the first knee sample: the exo is then aligned with the knee.
        self.strapped = False

    def human_at(self, t_s: float) -> tuple[float, float]:
        """(θ_h, θ̇_h) at ``t_s``, extrapolated as the firmware's physics loop does."""
        horizon = self.firmware.config.human_extrapolation_s
        age = min(max(t_s - self.human.t_s, 0.0), horizon)
        return self.human.theta_rad + self.human.theta_dot_rad_s * age, self.human.theta_dot_rad_s

    # Telemetry (truth, not what the firmware reports).
    @property
    def current_a(self) -> float:
        return self.plant.current_a

    @property
    def voltage_v(self) -> float:
        return self.firmware.voltage_v

    @property
    def temperature_c(self) -> float:
        return self.firmware.temperature_c

    @property
    def mode(self) -> FirmwareMode:
        return self.firmware.mode

    @property
    def error(self) -> MitError:
        return self.firmware.error

    def tau_a_nm(self, t_s: float) -> float:
        theta_h, theta_h_dot = self.human_at(t_s)
        return self.plant.interface_torque(theta_h, theta_h_dot)


class MotorEmulatorCore:
    """All emulated motors on one bus."""

    def __init__(
        self,
        motor_ids: Mapping[str, int],
        params: ActuatorParams | Mapping[int, ActuatorParams] | None = None,
        *,
        ranges: MitRanges = AK80_9_V1,
        firmware_config: FirmwareConfig | None = None,
        sensor_spec: TorqueSensorSpec | None = None,
        dt_s: float = 50e-6,
        t0_s: float = 0.0,
        seed: int = 0,
        faults: FaultInjector | None = None,
    ) -> None:
        if not motor_ids:
            raise ConfigError("the emulator needs at least one motor")
        if len(set(motor_ids.values())) != len(motor_ids):
            raise ConfigError(f"motor ids must be distinct, got {dict(motor_ids)}")
        params = params if params is not None else ActuatorParams.from_table3()
        firmware_config = firmware_config or FirmwareConfig()
        sensor_spec = sensor_spec or TorqueSensorSpec()
        self.ranges = ranges
        self.dt_s = float(dt_s)
        self._t0_s = float(t0_s)
        self._steps_done = 0
        self._last_request_s = float(t0_s)
        self.motors: dict[int, EmulatedMotor] = {}
        self._side_to_id: dict[str, int] = {}
        for index, (side, motor_id) in enumerate(sorted(motor_ids.items(), key=lambda kv: kv[1])):
            if not (isinstance(motor_id, int) and 1 <= motor_id <= 0x7F):
                raise ConfigError(f"motor id for {side} must be 1..127, got {motor_id!r}")
            motor_params = params if isinstance(params, ActuatorParams) else params[motor_id]
            self.motors[motor_id] = EmulatedMotor(
                motor_id,
                side,
                motor_params,
                firmware_config,
                sensor_spec,
                self.dt_s,
                self._t0_s,
                seed=seed * 1000 + index,
            )
            self._side_to_id[side] = motor_id
        self.malformed = 0
        self.ignored = 0
        self.handled = 0
        self.lost = 0  # frames for us that a drop/silence fault kept from the firmware
        self.last_malformed: str | None = None
        self.faults = faults if faults is not None else FaultInjector(seed=seed)
        # Delayed frames: (due time, sequence, arbitration id, data, side).
        self._delayed: list[tuple[float, int, int, bytes, str | None]] = []
        self._delayed_seq = 0

    @classmethod
    def default(cls, t0_s: float = 0.0) -> MotorEmulatorCore:
        """Table 3 actuators on motor ids 1 (right) and 2 (left), default firmware."""
        return cls({"right": 1, "left": 2}, t0_s=t0_s)

    @classmethod
    def from_config(
        cls, config: MotorEmulConfig, ranges: MitRanges, *, t0_s: float = 0.0, seed: int = 0
    ) -> MotorEmulatorCore:
        params = actuator_from_config(config)
        firmware_config = FirmwareConfig(
            watchdog_s=config.watchdog_s,
            current_loop_bandwidth_hz=config.firmware_current_loop_hz(),
            over_temperature_c=config.over_temperature_c,
        )
        return cls(
            config.motor_ids,
            params,
            ranges=ranges,
            firmware_config=firmware_config,
            sensor_spec=TorqueSensorSpec(noise_std_nm=config.torque_noise_std_nm),
            dt_s=config.physics_dt_s,
            t0_s=t0_s,
            seed=seed,
            faults=FaultInjector(
                (CanFault.from_config(f) for f in config.faults),
                encoder_detect_s=config.encoder_fault_detect_s,
                seed=seed,
            ),
        )

    # ------------------------------------------------------------------ time

    @property
    def t0_s(self) -> float:
        """The clock reading fault times are relative to."""
        return self._t0_s

    @property
    def time_s(self) -> float:
        """Time the physics has been integrated to (a whole number of steps)."""
        return self._t0_s + self._steps_done * self.dt_s

    def advance_to(self, t_s: float) -> None:
        """Integrate every motor in fixed steps up to ``t_s`` (to within one step)."""
        if t_s < self._last_request_s:
            raise ClockError(f"time went backwards: {t_s} after {self._last_request_s}")
        self._last_request_s = t_s
        if self.faults:
            self._apply_motor_faults(t_s)
        target_steps = int((t_s - self._t0_s) / self.dt_s + 1e-9)
        steps = target_steps - self._steps_done
        if steps <= 0:
            return
        start = self.time_s
        for motor in self.motors.values():
            human = motor.human
            motor.firmware.run(
                motor.plant,
                start,
                steps,
                human.theta_rad,
                human.theta_dot_rad_s,
                theta_h_age_s=start - human.t_s,
            )
        self._steps_done = target_steps

    def _apply_motor_faults(self, t_s: float) -> None:
        # Applied at each call for the interval that follows (≤ 1 ms in the node).
        rel = t_s - self._t0_s
        for motor in self.motors.values():
            state = self.faults.motor_state(rel, motor.side)
            firmware = motor.firmware
            firmware.current_bias_a = state.current_bias_a
            firmware.heating_c_per_s = state.heating_c_per_s
            if state.encoder_frozen:
                firmware.freeze_encoder(motor.plant)
            else:
                firmware.release_encoder()
            if state.encoder_error and firmware.injected_fault is MitError.NONE:
                firmware.inject_fault(MitError.ENCODER, motor.plant)

    def schedule_fault(self, fault: CanFault) -> None:
        """Add a fault (times relative to ``t0_s``), e.g. from a scenario's can_fault event."""
        self.faults.add(fault)

    def poll(self, t_s: float) -> list[tuple[int, bytes]]:
        """Delayed frames due by ``t_s`` (frames a bus-off driver cannot send are lost)."""
        due: list[tuple[int, bytes]] = []
        while self._delayed and self._delayed[0][0] <= t_s:
            due_s, _, arbitration_id, data, side = heapq.heappop(self._delayed)
            if self.faults.transmits(due_s - self._t0_s, side):
                due.append((arbitration_id, data))
        return due

    @property
    def next_delayed_due_s(self) -> float | None:
        """When the earliest delayed frame is due (None: none is held)."""
        return self._delayed[0][0] if self._delayed else None

    @property
    def pending_frames(self) -> int:
        return len(self._delayed)

    # ------------------------------------------------------------------ inputs

    def motor(self, side_or_motor_id: str | int) -> EmulatedMotor:
        if isinstance(side_or_motor_id, str):
            try:
                return self.motors[self._side_to_id[side_or_motor_id]]
            except KeyError:
                raise ConfigError(f"no emulated motor on side {side_or_motor_id!r}") from None
        try:
            return self.motors[side_or_motor_id]
        except KeyError:
            raise ConfigError(f"no emulated motor with id {side_or_motor_id!r}") from None

    def set_human_knee(
        self, side_or_motor_id: str | int, theta_h_rad: float, theta_h_dot_rad_s: float
    ) -> None:
        """The wearer's knee flexion now (the physics integrated so far is left untouched).

        Sign convention: positive knee flexion is positive motor output angle and torque.
        The first call for a motor also places the exo at that angle (see ``strapped``).
        """
        if not (abs(theta_h_rad) < 10.0 and abs(theta_h_dot_rad_s) < 1000.0):
            raise ConfigError(
                f"implausible knee state {theta_h_rad} rad, {theta_h_dot_rad_s} rad/s"
            )
        motor = self.motor(side_or_motor_id)
        if not motor.strapped:
            # The brace is strapped on at the wearer's angle: the coupling starts relaxed
            # instead of snapping from the exo's zero to the knee with k_c·θ_h of torque.
            n = motor.params.gear_ratio
            motor.plant.set_state(0.0, n * theta_h_dot_rad_s, n * theta_h_rad)
            motor.strapped = True
        motor.human = HumanKnee(float(theta_h_rad), float(theta_h_dot_rad_s), self.time_s)

    def handle_frame(
        self,
        t_s: float,
        arbitration_id: int,
        data: bytes | bytearray,
        *,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_error_frame: bool = False,
    ) -> list[tuple[int, bytes]]:
        """Process one received frame at time ``t_s``; returns the (id, data) frames to send
        now (the replies, after any delayed frames that have fallen due)."""
        self.advance_to(t_s)
        out = self.poll(t_s)
        try:
            frame = classify_frame(
                arbitration_id,
                data,
                self.ranges,
                is_extended_id=is_extended_id,
                is_remote_frame=is_remote_frame,
                is_error_frame=is_error_frame,
            )
        except CanProtocolError as exc:
            self.malformed += 1
            self.last_malformed = str(exc)
            return out
        if not isinstance(frame, MotorCommandFrame | MotorSpecialFrame):
            self.ignored += 1
            return out
        motor = self.motors.get(frame.motor_id)
        if motor is None:
            self.ignored += 1
            return out
        rel = self.time_s - self._t0_s
        if self.faults and not self.faults.receives(rel, motor.side):
            self.lost += 1
            return out
        self.handled += 1
        now = self.time_s
        motor.firmware.receive(now, frame, motor.plant)
        reply = encode_reply(motor.firmware.reply(motor.plant), self.ranges)
        sensor = motor.sensor.frame(motor.tau_a_nm(now))
        replies = [
            (REPLY_ARBITRATION_ID, reply),
            (torque_sensor_arbitration_id(motor.motor_id), sensor),
        ]
        delay = self.faults.reply_delay_s(rel, motor.side) if self.faults else 0.0
        if delay <= 0.0:
            return out + replies
        for arbitration_id, data in replies:
            self._delayed_seq += 1
            heapq.heappush(
                self._delayed, (now + delay, self._delayed_seq, arbitration_id, data, motor.side)
            )
        return out

    # ------------------------------------------------------------------ telemetry

    def telemetry(self) -> dict[int, dict[str, float | str]]:
        now = self.time_s
        return {
            motor_id: {
                "current_a": motor.current_a,
                "voltage_v": motor.voltage_v,
                "tau_a_nm": motor.tau_a_nm(now),
                "temperature_c": motor.temperature_c,
                "mode": motor.mode.value,
                "error": motor.error.name,
                "current_bias_a": motor.firmware.current_bias_a,
            }
            for motor_id, motor in self.motors.items()
        }
