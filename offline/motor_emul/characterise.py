"""Bench characterisation of the emulated actuator, as the paper measured the real one.

* :func:`eq6_closed_loop` — the paper's torque loop (Fig. 4B) on the emulator physics,
  with Eq. 6 read as V = K(τ_r − τ_a) (k_p·k_i ≡ K·k_t, θ_h = 0, b_c = 0), against its
  transfer function.
* :func:`torque_chirp_bandwidth` — the open-loop torque bandwidth: a 16 N·m t_ff chirp
  through the MIT firmware (frames in, torque sensor truth out), output locked (θ_h = 0).
* :func:`backdrive_rms` — the RMS interface torque of an unpowered actuator (never put in
  motor mode) while the synthetic 1.0 m/s gait drives the wearer's knee.

All are pure: they build their own core and run it on a simulated clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from exolink import can_codec as cc
from exolink.errors import ConfigError
from gaitsim.gait_model import GaitParams
from gaitsim.synthetic_source import SyntheticGaitSource
from services.motor_emul.actuator import ActuatorParams
from services.motor_emul.core import EmulatedMotor, MotorEmulatorCore
from services.motor_emul.firmware import FirmwareConfig
from services.motor_emul.physics import ActuatorPhysics
from services.motor_emul.torque_sensor import TorqueSensorSpec

QUIET = TorqueSensorSpec(noise_std_nm=0.0)


# ----------------------------------------------------------------------------- Eq. 6


def eq6_transfer_function(params: ActuatorParams, gain_v_per_nm: float) -> control.TransferFunction:
    """Eq. 6 with k_p·k_i ≡ K·k_t and L = 0, b_c = 0, θ_h = 0:

    τ_a/τ_r = n·k_t·k_c·K / (n²R·J_m s² + n²(R·b_m + k_b·k_t) s + k_c(R + K·k_t·n)).
    """
    p, k = params, gain_v_per_nm
    n = p.gear_ratio
    return control.tf(
        [n * p.k_t * p.k_c * k],
        [
            n**2 * p.r_ohm * p.j_m,
            n**2 * (p.r_ohm * p.b_m + p.k_b * p.k_t),
            p.k_c * (p.r_ohm + k * p.k_t * n),
        ],
    )


def full_voltage_loop_transfer_function(
    params: ActuatorParams, gain_v_per_nm: float
) -> control.TransferFunction:
    """The same loop on the emulator's full plant (with L and b_c), from its state space."""
    from services.motor_emul.physics import continuous_matrices

    a, b = continuous_matrices(params)
    n = params.gear_ratio
    # τ_a = k_c·θ_m/n + b_c·ω_m/n with θ_h = 0; V = K(τ_r − τ_a).
    c = np.array([[0.0, params.b_c / n, params.k_c / n]])
    bv = b[:, :1]
    closed = control.ss(a - gain_v_per_nm * bv @ c, gain_v_per_nm * bv, c, [[0.0]])
    return control.ss2tf(closed)


@dataclass(frozen=True)
class StepComparison:
    t_s: np.ndarray
    simulated_nm: np.ndarray
    predicted_nm: np.ndarray

    @property
    def max_error_nm(self) -> float:
        return float(np.max(np.abs(self.simulated_nm - self.predicted_nm)))

    @property
    def relative_error(self) -> float:
        """Max |simulated − predicted| over the predicted final value."""
        return self.max_error_nm / abs(float(self.predicted_nm[-1]))


def eq6_closed_loop(
    params: ActuatorParams,
    gain_v_per_nm: float = 1.0,
    step_nm: float = 5.0,
    duration_s: float = 0.02,
    dt_s: float = 5e-6,
    model: str = "eq6",
) -> StepComparison:
    """Step τ_r on the emulator physics under V = K(τ_r − τ_a), output locked.

    ``model`` picks the prediction: "eq6" (L = 0, as the paper) or "full" (with L).
    """
    if model not in ("eq6", "full"):
        raise ConfigError(f"model must be 'eq6' or 'full', got {model!r}")
    plant = ActuatorPhysics(params, dt_s)
    steps = round(duration_s / dt_s)
    t = np.arange(1, steps + 1) * dt_s
    simulated = np.empty(steps)
    v_max = params.v_max
    for k in range(steps):
        # The controller samples τ_a at the start of each step and holds V over it.
        v = gain_v_per_nm * (step_nm - plant.interface_torque(0.0, 0.0))
        v = max(-v_max, min(v_max, v))
        plant.step_driven(v, 0.0, 0.0)
        simulated[k] = plant.interface_torque(0.0, 0.0)
    tf = (
        eq6_transfer_function(params, gain_v_per_nm)
        if model == "eq6"
        else full_voltage_loop_transfer_function(params, gain_v_per_nm)
    )
    _, predicted = control.step_response(tf * step_nm, T=t)
    return StepComparison(t, simulated, np.asarray(predicted).ravel())


# ----------------------------------------------------------------------------- bandwidth


@dataclass(frozen=True)
class BandwidthResult:
    bandwidth_hz: float
    frequencies_hz: np.ndarray
    gain: np.ndarray  # |τ_a/τ_cmd|, normalised to its low-frequency value
    low_frequency_gain: float  # before normalisation (< 1 when the current limit clips)
    amplitude_nm: float
    peak_command_nm: float  # largest torque the firmware actually commanded


def _locked_output_in_motor_mode(
    params: ActuatorParams, firmware_config: FirmwareConfig | None
) -> tuple[MotorEmulatorCore, EmulatedMotor]:
    """One noiseless actuator on the bench: output locked (θ_h = 0), in motor mode."""
    core = MotorEmulatorCore(
        {"right": 1}, params, sensor_spec=QUIET, firmware_config=firmware_config
    )
    core.set_human_knee(1, 0.0, 0.0)
    core.handle_frame(0.0, 1, cc.ENTER_MOTOR_MODE)
    return core, core.motor(1)


def torque_chirp_bandwidth(
    params: ActuatorParams | None = None,
    amplitude_nm: float = 16.0,
    f0_hz: float = 1.0,
    f1_hz: float = 120.0,
    duration_s: float = 6.0,
    command_rate_hz: float = 4000.0,
    firmware_config: FirmwareConfig | None = None,
) -> BandwidthResult:
    """−3 dB bandwidth of τ_a/t_ff from a logarithmic chirp sent as MIT frames (open loop:
    the firmware's current loop only, no torque feedback)."""
    params = params or ActuatorParams.from_table3()
    core, motor = _locked_output_in_motor_mode(params, firmware_config)
    n = round(duration_s * command_rate_hz)
    t = np.arange(1, n + 1) / command_rate_hz
    k = math.log(f1_hz / f0_hz) / duration_s
    command = amplitude_nm * np.sin(2 * math.pi * f0_hz * (np.exp(k * t) - 1.0) / k)
    measured = np.empty(n)
    peak = 0.0
    for i in range(n):
        core.handle_frame(
            float(t[i]),
            1,
            cc.encode_command(cc.MitCommand(0.0, 0.0, 0.0, 0.0, float(command[i])), core.ranges),
        )
        measured[i] = motor.tau_a_nm(core.time_s)
        peak = max(peak, abs(motor.firmware.current_ref_a) * params.k_t * params.gear_ratio)
    return bandwidth_from_chirp(command, measured, command_rate_hz, f0_hz, f1_hz, peak)


def bandwidth_from_chirp(
    command: np.ndarray,
    measured: np.ndarray,
    rate_hz: float,
    f0_hz: float,
    f1_hz: float,
    peak_command_nm: float,
) -> BandwidthResult:
    """−3 dB point of measured/command for a logarithmic chirp from f0 to f1.

    The gain is the ratio of the spectra, averaged in 1/12-octave bands and normalised to
    the bands below 3·f0 (so a clipped amplitude does not shift it).
    """
    n = command.size
    amplitude_nm = float(np.max(np.abs(command)))
    peak = peak_command_nm
    freqs = np.fft.rfftfreq(n, 1.0 / rate_hz)
    ratio = np.fft.rfft(measured) / np.fft.rfft(command)
    edges = f0_hz * 2.0 ** (np.arange(0, 12 * math.log2(f1_hz / f0_hz) + 1) / 12.0)
    centres, gains = [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        band = (freqs >= lo) & (freqs < hi)
        if band.any():
            centres.append(math.sqrt(lo * hi))
            gains.append(float(np.mean(np.abs(ratio[band]))))
    centres_arr, gain_arr = np.array(centres), np.array(gains)
    # The chirp's ends leak; judge the band from 1.5·f0 to f1/1.5.
    inside = (centres_arr > 1.5 * f0_hz) & (centres_arr < f1_hz / 1.5)
    centres_arr, gain_arr = centres_arr[inside], gain_arr[inside]
    low = float(np.mean(gain_arr[centres_arr < 3 * f0_hz]))
    normalised = gain_arr / low
    below = np.nonzero(normalised < 1 / math.sqrt(2))[0]
    if below.size == 0:
        raise ConfigError(f"gain never fell 3 dB below {f1_hz / 1.5:.0f} Hz; raise f1_hz")
    j = int(below[0])
    # Interpolate the crossing in log frequency between the bands around it.
    g0, g1 = normalised[j - 1], normalised[j]
    x0, x1 = math.log(centres_arr[j - 1]), math.log(centres_arr[j])
    target = 1 / math.sqrt(2)
    bandwidth = math.exp(x0 + (x1 - x0) * (g0 - target) / (g0 - g1))
    return BandwidthResult(bandwidth, centres_arr, normalised, low, amplitude_nm, peak)


# ----------------------------------------------------------------------------- backdrive


@dataclass(frozen=True)
class BackdriveResult:
    rms_nm: float
    peak_nm: float
    strides: int
    duration_s: float
    knee_velocity_rms_rad_s: float


def backdrive_rms(
    params: ActuatorParams | None = None,
    speed_mps: float = 1.0,
    strides: int = 10,
    rate_hz: float = 500.0,
    seed: int = 0,
) -> BackdriveResult:
    """RMS τ_a over ``strides`` full strides (heel strike to heel strike) of the right knee,
    motor never in motor mode (winding open), after one stride of settling."""
    params = params or ActuatorParams.from_table3()
    core = MotorEmulatorCore({"right": 1}, params, sensor_spec=QUIET)
    source = SyntheticGaitSource(GaitParams(speed_mps=speed_mps), rate_hz=rate_hz, seed=seed)
    torques: list[float] = []
    velocities: list[float] = []
    strikes = 0
    t_start = math.nan
    t_end = math.nan
    max_samples = round(60.0 * rate_hz)
    for _ in range(max_samples):
        sample = source.step()
        truth = sample.truth["right"]
        core.advance_to(sample.t_s)
        core.set_human_knee(1, truth.knee_angle_rad, truth.knee_velocity_rad_s)
        if truth.heel_strike:
            strikes += 1
            if strikes == 2:
                t_start = sample.t_s
            if strikes == strides + 2:
                t_end = sample.t_s
                break
        if strikes >= 2:
            torques.append(core.motor(1).tau_a_nm(core.time_s))
            velocities.append(truth.knee_velocity_rad_s)
    if not math.isfinite(t_end):
        raise ConfigError(f"fewer than {strides + 1} heel strikes in 60 s at {speed_mps} m/s")
    tau = np.array(torques)
    return BackdriveResult(
        rms_nm=float(np.sqrt(np.mean(tau**2))),
        peak_nm=float(np.max(np.abs(tau))),
        strides=strides,
        duration_s=t_end - t_start,
        knee_velocity_rms_rad_s=float(np.sqrt(np.mean(np.square(velocities)))),
    )


# ----------------------------------------------------------------------------- step


def torque_step_rise_time(
    params: ActuatorParams | None = None,
    amplitude_nm: float = 5.0,
    duration_s: float = 0.1,
    command_rate_hz: float = 4000.0,
    firmware_config: FirmwareConfig | None = None,
) -> float:
    """10–90 % rise time (s) of τ_a after a t_ff step of ``amplitude_nm`` sent as MIT
    frames, output locked (θ_h = 0): the actuator in torque mode, no torque feedback.
    The final value is τ_a's mean over the last fifth of ``duration_s``."""
    params = params or ActuatorParams.from_table3()
    core, motor = _locked_output_in_motor_mode(params, firmware_config)
    frame = cc.encode_command(cc.MitCommand(0.0, 0.0, 0.0, 0.0, amplitude_nm), core.ranges)
    n = round(duration_s * command_rate_hz)
    t = np.arange(1, n + 1) / command_rate_hz
    measured = np.empty(n)
    for i in range(n):
        core.handle_frame(float(t[i]), 1, frame)
        measured[i] = motor.tau_a_nm(core.time_s)
    final = float(np.mean(measured[-max(1, n // 5) :]))
    if not abs(final) > 1e-9:
        raise ConfigError("the torque step produced no output torque")
    normalised = measured / final
    rise_10 = float(np.interp(0.1, *_first_crossing(normalised, t, 0.1)))
    rise_90 = float(np.interp(0.9, *_first_crossing(normalised, t, 0.9)))
    return rise_90 - rise_10


def _first_crossing(values: np.ndarray, t: np.ndarray, level: float) -> tuple[list, list]:
    # The two samples around the first crossing of ``level``, as np.interp's (xp, fp).
    above = np.nonzero(values >= level)[0]
    if above.size == 0:
        raise ConfigError(f"the torque step never reached {level:.0%} of its final value")
    j = int(above[0])
    if j == 0:
        return [values[0] - 1e-12, values[0]], [t[0], t[0]]
    return [values[j - 1], values[j]], [t[j - 1], t[j]]
