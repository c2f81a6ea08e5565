"""The STM32 motor-driver firmware (MIT mini-cheetah protocol) as a pure, clock-injected object.

What it does, per physics step (the real firmware runs its loop at 40 kHz; we run it at the
physics step, 20 kHz by default):

* MIT law on the output side: τ_cmd = kp(p_des − p) + kd(v_des − v) + t_ff, then the
  current reference I_ref = τ_cmd / (k_t·n), clamped to ±I_max.
* PI current loop, voltage clamped to ±V_max, conditional-integration anti-windup. Gains
  by pole–zero cancellation for a chosen loop bandwidth ω_c: Kp = L·ω_c, Ki = R·ω_c.
* Position from a 14-bit encoder on the motor shaft (multi-turn), divided by n, relative
  to the last SET_ZERO. Velocity is the model's ω_m / n (the real firmware differentiates
  and filters the encoder; the 12-bit reply field dominates the difference).

Protocol behaviour (as in the mini-cheetah firmware, ``main.cpp``): special frames are
checked before commands; commands are only taken in motor mode; SET_ZERO works in any
mode; **every frame addressed to the motor gets a reply, in any mode**. Outside motor
mode the gate driver is off: the winding is open (I ≡ 0), the wearer backdrives the rotor.

Additions we document rather than copy:

* Watchdog: in motor mode, no valid command for ``watchdog_s`` ⇒ I_ref = 0 (the loop
  still runs, actively holding zero current) until the next command. Entering motor
  mode starts the watchdog with a zero command.
* Faults (injectable over-current / encoder / any code; automatic over-temperature above
  ``over_temperature_c``) turn the gate off and are reported in every reply. Injected
  faults stay until :meth:`MitFirmware.clear_fault`; over-temperature clears itself once
  the winding cools ``over_temperature_hysteresis_c`` below the threshold.
* Hardware faults set by the fault injector (services/motor_emul/faults.py):
  ``current_bias_a`` is added to the measured current (loop and reply), and
  ``heating_c_per_s`` heats the winding on top of I²R; ``freeze_encoder`` holds the
  reported position until the injector latches ENCODER.
* Temperature: one thermal RC, C·dT/dt = I²R − (T − T_amb)/R_th, starting at T_amb.
  R_th = 1.5 K/W and C = 60 J/K (time constant 90 s) are assumptions, not paper values:
  nominal current (τ_m 1.22 N·m ⇒ 5.3 A) settles at ≈ 64 °C, I_max (7 A) at ≈ 94 °C.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import Enum

from exolink.can_codec import (
    MitCommand,
    MitError,
    MitReply,
    MotorCommandFrame,
    MotorSpecialFrame,
    SpecialCommand,
)
from exolink.errors import ConfigError
from services.motor_emul.actuator import ActuatorParams
from services.motor_emul.driven_blocks import DrivenBlocks
from services.motor_emul.physics import OPEN_MACRO_STEPS, ActuatorPhysics

# Block updates are exact only while the PI voltage is unclamped; this margin keeps
# every step inside a block (where it is not checked) away from the clamp.
BLOCK_VOLTAGE_MARGIN = 0.75

ENCODER_BITS = 14


class FirmwareMode(Enum):
    REST = "rest"  # gate driver off, winding open
    MOTOR = "motor"  # MIT law + current loop running


# Mode transitions as data. Every (mode, special) pair is listed: the real firmware accepts
# any special frame in any mode, so there is no illegal transition to refuse.
TRANSITIONS: dict[tuple[FirmwareMode, SpecialCommand], FirmwareMode] = {
    (FirmwareMode.REST, SpecialCommand.ENTER_MOTOR_MODE): FirmwareMode.MOTOR,
    (FirmwareMode.MOTOR, SpecialCommand.ENTER_MOTOR_MODE): FirmwareMode.MOTOR,
    (FirmwareMode.REST, SpecialCommand.EXIT_MOTOR_MODE): FirmwareMode.REST,
    (FirmwareMode.MOTOR, SpecialCommand.EXIT_MOTOR_MODE): FirmwareMode.REST,
    (FirmwareMode.REST, SpecialCommand.SET_ZERO): FirmwareMode.REST,
    (FirmwareMode.MOTOR, SpecialCommand.SET_ZERO): FirmwareMode.MOTOR,
}

_ZERO_COMMAND = MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class FirmwareConfig:
    watchdog_s: float = 0.050
    current_loop_bandwidth_hz: float = 1000.0
    ambient_c: float = 25.0
    thermal_resistance_k_per_w: float = 1.5
    thermal_capacitance_j_per_k: float = 60.0
    over_temperature_c: float = 100.0
    over_temperature_hysteresis_c: float = 10.0
    # How long a human-knee sample is extrapolated with its velocity before it is held.
    human_extrapolation_s: float = 0.020

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"firmware setting {f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"firmware setting {f.name} must be finite, got {value}")
            if f.name not in ("ambient_c", "human_extrapolation_s") and value <= 0:
                raise ConfigError(f"firmware setting {f.name} must be > 0, got {value}")
        if self.human_extrapolation_s < 0:
            raise ConfigError("human_extrapolation_s must be >= 0")
        if self.over_temperature_c <= self.ambient_c:
            raise ConfigError("over_temperature_c must exceed ambient_c")


class MitFirmware:
    """Driver firmware of one motor. Time is passed in; nothing here reads a clock."""

    def __init__(
        self,
        motor_id: int,
        params: ActuatorParams,
        config: FirmwareConfig | None = None,
        t0_s: float = 0.0,
    ) -> None:
        self.motor_id = motor_id
        self.params = params
        self.config = config or FirmwareConfig()
        self.mode = FirmwareMode.REST
        self.command = _ZERO_COMMAND
        self.last_command_s = t0_s
        self.watchdog_tripped = False
        self.zero_offset_rad = 0.0
        self.temperature_c = self.config.ambient_c
        self.injected_fault = MitError.NONE
        self.over_temperature = False
        self.voltage_v = 0.0
        self.current_ref_a = 0.0
        self.commands_ignored = 0
        self.watchdog_trips = 0
        # When each trip zeroed the current (this firmware's clock): the kill matrix
        # times the watchdog from a dead controller's last command (docs/safety.md).
        self.watchdog_trip_times_s: list[float] = []
        self._integral_v = 0.0
        self._frozen_position: float | None = None
        # Injected hardware faults (0 = healthy); see services/motor_emul/faults.py.
        self.current_bias_a = 0.0
        self.heating_c_per_s = 0.0
        w_c = 2.0 * math.pi * self.config.current_loop_bandwidth_hz
        self._kp_i = params.l_h * w_c
        self._ki_i = params.r_ohm * w_c
        self._counts_per_rad = (1 << ENCODER_BITS) / (2.0 * math.pi)
        self._amps_per_nm = 1.0 / (params.k_t * params.gear_ratio)
        # (key, blocks, the matrices they were built from, kept alive so the id holds)
        self._blocks_cache: tuple[tuple, DrivenBlocks, object] | None = None

    # ------------------------------------------------------------------ protocol side

    def receive(
        self, t_s: float, frame: MotorCommandFrame | MotorSpecialFrame, plant: ActuatorPhysics
    ) -> None:
        """Act on one decoded frame addressed to this motor (the caller then sends a reply).

        ``plant`` is read for the encoder (SET_ZERO) only; it is not advanced.
        """
        if frame.motor_id != self.motor_id:
            raise ConfigError(f"frame for motor {frame.motor_id} given to motor {self.motor_id}")
        if isinstance(frame, MotorSpecialFrame):
            self._apply_special(t_s, frame.special, plant)
        elif self.mode is FirmwareMode.MOTOR:
            self.command = frame.command
            self.last_command_s = t_s
            self.watchdog_tripped = False
        else:
            self.commands_ignored += 1

    def _apply_special(self, t_s: float, special: SpecialCommand, plant: ActuatorPhysics) -> None:
        new_mode = TRANSITIONS[(self.mode, special)]
        if special is SpecialCommand.SET_ZERO:
            self.set_zero(plant.theta_m)
        if new_mode is not self.mode or special is SpecialCommand.ENTER_MOTOR_MODE:
            # Entry actions: start from a clean zero command and an empty integrator.
            self.command = _ZERO_COMMAND
            self._integral_v = 0.0
            self.last_command_s = t_s
            self.watchdog_tripped = False
        self.mode = new_mode

    def set_zero(self, theta_m: float) -> None:
        """Make the current encoder reading the output zero."""
        self.zero_offset_rad = self._quantised_output(theta_m)

    def reply(self, plant: ActuatorPhysics) -> MitReply:
        """The firmware's reply: encoder position, velocity, k_t·n·I, temperature, error."""
        position, velocity = self.measured_position_velocity(plant)
        return MitReply(
            motor_id=self.motor_id,
            position=position,
            velocity=velocity,
            # What the current sensor reads, so a biased sensor shows up here.
            torque=self.params.k_t
            * self.params.gear_ratio
            * (plant.current_a + self.current_bias_a),
            temperature_c=self.temperature_c,
            error=self.error,
        )

    def measured_position_velocity(self, plant: ActuatorPhysics) -> tuple[float, float]:
        if self._frozen_position is not None:
            return self._frozen_position, 0.0
        return (
            self._quantised_output(plant.theta_m) - self.zero_offset_rad,
            plant.omega_m / self.params.gear_ratio,
        )

    def _quantised_output(self, theta_m: float) -> float:
        counts = math.floor(theta_m * self._counts_per_rad)
        return counts / self._counts_per_rad / self.params.gear_ratio

    # ------------------------------------------------------------------ faults

    @property
    def error(self) -> MitError:
        if self.injected_fault is not MitError.NONE:
            return self.injected_fault
        if self.over_temperature:
            return MitError.OVER_TEMPERATURE
        return MitError.NONE

    @property
    def gate_enabled(self) -> bool:
        return self.mode is FirmwareMode.MOTOR and self.error is MitError.NONE

    def inject_fault(self, code: MitError, plant: ActuatorPhysics | None = None) -> None:
        """Latch a fault (e.g. OVER_CURRENT, ENCODER) until :meth:`clear_fault`."""
        code = MitError(code)
        if code is MitError.NONE:
            raise ConfigError("inject a real fault code; use clear_fault() to clear")
        self.injected_fault = code
        if code is MitError.ENCODER and plant is not None:
            # A dead encoder leaves the last good position in the replies.
            self._frozen_position = self.measured_position_velocity(plant)[0]

    def freeze_encoder(self, plant: ActuatorPhysics) -> None:
        """The encoder stops updating: replies carry the last reading and zero velocity."""
        if self._frozen_position is None:
            self._frozen_position = self.measured_position_velocity(plant)[0]

    def release_encoder(self) -> None:
        """The encoder reads again (unless an ENCODER fault has been latched meanwhile)."""
        if self.injected_fault is not MitError.ENCODER:
            self._frozen_position = None

    def clear_fault(self) -> None:
        self.injected_fault = MitError.NONE
        self._frozen_position = None
        self._integral_v = 0.0

    # ------------------------------------------------------------------ control side

    def run(
        self,
        plant: ActuatorPhysics,
        t_s: float,
        steps: int,
        theta_h: float,
        theta_h_dot: float,
        theta_h_age_s: float = 0.0,
    ) -> None:
        """Drive ``plant`` through ``steps`` physics steps starting at time ``t_s``.

        The human knee angle is ``theta_h`` (measured ``theta_h_age_s`` before ``t_s``)
        extrapolated with ``theta_h_dot`` for at most ``human_extrapolation_s``.
        """
        if steps <= 0:
            return
        dt = plant.dt_s
        horizon = self.config.human_extrapolation_s
        energy_j = 0.0
        done = 0
        while done < steps:
            # Split the interval where the watchdog trips, so the trip time is exact.
            segment = steps - done
            watchdog_live = (
                self.mode is FirmwareMode.MOTOR
                and not self.watchdog_tripped
                and self.error is MitError.NONE
            )
            if watchdog_live:
                deadline = self.last_command_s + self.config.watchdog_s
                until = math.ceil((deadline - (t_s + done * dt)) / dt - 1e-9)
                if until <= 0:
                    self.watchdog_tripped = True
                    self.watchdog_trips += 1
                    if len(self.watchdog_trip_times_s) < 100:
                        self.watchdog_trip_times_s.append(deadline)
                    continue
                segment = min(segment, until)
            age0 = theta_h_age_s + (done + 0.5) * dt
            human = (theta_h, theta_h_dot, age0, horizon)
            if self.gate_enabled:
                energy_j += self._run_driven(plant, segment, dt, *human)
            else:
                self._run_open(plant, segment, dt, *human)
            done += segment
        self._update_thermal(energy_j, steps * dt)

    def _run_open(
        self,
        plant: ActuatorPhysics,
        steps: int,
        dt: float,
        theta_h: float,
        theta_h_dot: float,
        age0: float,
        horizon: float,
    ) -> None:
        self.voltage_v = 0.0
        self.current_ref_a = 0.0
        self._integral_v = 0.0
        macro, rest = divmod(steps, OPEN_MACRO_STEPS)
        macro_dt = OPEN_MACRO_STEPS * dt
        # age0 is the first step's midpoint; a macro-step's midpoint is 4.5 steps later.
        first_mid = age0 + 0.5 * (OPEN_MACRO_STEPS - 1) * dt
        for k in range(macro):
            age = first_mid + k * macro_dt
            plant.step_open_macro(
                theta_h + theta_h_dot * (age if age < horizon else horizon), theta_h_dot
            )
        age_rest = age0 + macro * macro_dt
        for k in range(rest):
            age = age_rest + k * dt
            th_h = theta_h + theta_h_dot * (age if age < horizon else horizon)
            plant.step_open(th_h, theta_h_dot)

    def _run_driven(
        self,
        plant: ActuatorPhysics,
        steps: int,
        dt: float,
        theta_h: float,
        theta_h_dot: float,
        age0: float,
        horizon: float,
    ) -> float:
        """Closed-loop steps; returns the winding's I²R energy over them (J).

        In torque mode the steps go in exact blocks (services/motor_emul/driven_blocks.py)
        while the PI voltage stays well inside its clamp. Otherwise the plant update is
        inlined (same arithmetic as ActuatorPhysics.step_driven, in the same order, so
        results are bit-identical) because this loop runs 20 000 times per second per
        motor and Python method calls would dominate its cost.
        """
        p = self.params
        cmd = _ZERO_COMMAND if self.watchdog_tripped else self.command
        i_max = p.i_max_a
        v_max = p.v_max
        kp_i, ki_dt = self._kp_i, self._ki_i * dt
        amps_per_nm = self._amps_per_nm
        bias = self.current_bias_a
        integral = self._integral_v
        position_loop = cmd.kp != 0.0 or cmd.kd != 0.0
        kp, kd, p_des, v_des, t_ff = cmd.kp, cmd.kd, cmd.p_des, cmd.v_des, cmd.t_ff
        i_ref = t_ff * amps_per_nm
        i_ref = i_max if i_ref > i_max else -i_max if i_ref < -i_max else i_ref
        counts_per_rad = self._counts_per_rad
        inv_n = 1.0 / p.gear_ratio
        zero = self.zero_offset_rad
        floor = math.floor
        blocks = self._driven_blocks(plant, kp_i, ki_dt, dt)
        a00, a01, a02, a10, a11, a12, a20, a21, a22, b00, b01, b02, b10, b11, b12, b20, b21, b22 = (
            blocks.coefficients
        )
        i, w, th_m = plant.current_a, plant.omega_m, plant.theta_m
        i_squared_sum = 0.0
        v = self.voltage_v
        start = 0
        if not position_loop and age0 + steps * dt < horizon:
            # Torque mode: whole blocks of steps at once while the PI stays unclamped.
            r = i_ref - bias
            th_h0 = theta_h + theta_h_dot * age0
            state = (i, w, th_m, integral, th_h0)
            v_limit = BLOCK_VOLTAGE_MARGIN * v_max
            apply = blocks.apply
            for n, coefficients in blocks.blocks:
                while steps - start >= n:
                    if abs(kp_i * (r - state[0]) + state[3]) > v_limit:
                        break
                    after = apply(coefficients, state, r, theta_h_dot)
                    if abs(kp_i * (r - after[0]) + after[3]) > v_limit:
                        break
                    # The I²R energy by the trapezoid over the block (the thermal time
                    # constant is 90 s; the winding current is smooth within 0.8 ms).
                    i_squared_sum += 0.5 * n * (state[0] * state[0] + after[0] * after[0])
                    state = after
                    start += n
            i, w, th_m, integral = state[0], state[1], state[2], state[3]
            v = kp_i * (r - i) + integral
        for k in range(start, steps):
            if position_loop:
                position = floor(th_m * counts_per_rad) / counts_per_rad * inv_n
                tau = kp * (p_des - (position - zero)) + kd * (v_des - w * inv_n) + t_ff
                i_ref = tau * amps_per_nm
                i_ref = i_max if i_ref > i_max else -i_max if i_ref < -i_max else i_ref
            e = i_ref - (i + bias)
            v = kp_i * e + integral
            # Conditional integration: while clamped, integrate only errors that unwind.
            if v > v_max:
                v = v_max
                if e < 0.0:
                    integral += ki_dt * e
            elif v < -v_max:
                v = -v_max
                if e > 0.0:
                    integral += ki_dt * e
            else:
                integral += ki_dt * e
            age = age0 + k * dt
            th_h = theta_h + theta_h_dot * (age if age < horizon else horizon)
            i_squared_sum += i * i
            i, w, th_m = (
                a00 * i + a01 * w + a02 * th_m + b00 * v + b01 * th_h + b02 * theta_h_dot,
                a10 * i + a11 * w + a12 * th_m + b10 * v + b11 * th_h + b12 * theta_h_dot,
                a20 * i + a21 * w + a22 * th_m + b20 * v + b21 * th_h + b22 * theta_h_dot,
            )
        plant.current_a, plant.omega_m, plant.theta_m = i, w, th_m
        self._integral_v = integral
        self.voltage_v = v
        self.current_ref_a = i_ref
        return i_squared_sum * p.r_ohm * dt

    def _driven_blocks(
        self, plant: ActuatorPhysics, kp_i: float, ki_dt: float, dt: float
    ) -> DrivenBlocks:
        # The plant's matrices are replaced, never mutated, when its parameters change.
        key = (id(plant.driven_matrices), kp_i, ki_dt, dt)
        cached = self._blocks_cache
        if cached is None or cached[0] != key:
            blocks = DrivenBlocks(plant.driven_coefficients(), kp_i, ki_dt, dt)
            cached = self._blocks_cache = (key, blocks, plant.driven_matrices)
        return cached[1]

    def _update_thermal(self, energy_j: float, duration_s: float) -> None:
        c = self.config
        power_w = energy_j / duration_s
        steady_c = c.ambient_c + power_w * c.thermal_resistance_k_per_w
        tau_s = c.thermal_resistance_k_per_w * c.thermal_capacitance_j_per_k
        self.temperature_c = (
            steady_c
            + (self.temperature_c - steady_c) * math.exp(-duration_s / tau_s)
            + self.heating_c_per_s * duration_s
        )
        if self.temperature_c > c.over_temperature_c:
            self.over_temperature = True
        elif self.temperature_c < c.over_temperature_c - c.over_temperature_hysteresis_c:
            self.over_temperature = False
