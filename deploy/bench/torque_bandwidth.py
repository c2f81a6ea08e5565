"""Closed-loop torque bandwidth: the torque service's own loop against the emulator.

The output is locked (the wearer's knee held at 0 rad), and the controller core follows
a logarithmic chirp reference of ``amplitude_nm`` through the same path it uses while
walking — reference + PID on the torque-sensor reading + feed-forward, the torque and
rate limits, the MIT codec — at the control rate, with each reply and sensor frame
visible ``reply_delay_ticks`` ticks later (as on the distributed bus). The −3 dB point
of τ_a/τ_ref is read from the ratio of their spectra (services/motor_emul/characterise).

Two limits are set for the bench and reported with the result, because the walking
defaults would otherwise measure themselves rather than the loop:

* the firmware's current limit becomes τ_m,max/k_t (Table 3's 30 N·m peak): the default
  7 A gives only 14.6 N·m at the output, less than the 16 N·m amplitude;
* ``max_torque_nm`` 20 and ``max_rate_nm_per_s`` 20 000. A 16 N·m sine at 40 Hz slews at
  4 000 N·m/s; under the wearing limit of 2 500 N·m/s the loop is slew-limited at
  2500/(2π·16) = 24.9 Hz, which :func:`slew_limited_bandwidth_hz` states.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from exolink.can_codec import MitReply, TorqueSensorReading, classify_frame
from exolink.config import ExoConfig, load_config
from exolink.firmware_variants import ranges_for_firmware
from offline.motor_emul.characterise import BandwidthResult, bandwidth_from_chirp
from services.motor_emul.actuator import actuator_from_config
from services.motor_emul.core import MotorEmulatorCore
from services.motor_emul.firmware import FirmwareConfig
from services.motor_emul.torque_sensor import TorqueSensorSpec
from services.torque.controller import (
    BusAction,
    ControllerParams,
    LegController,
    LegInputs,
    frame_for,
)

BENCH_MAX_TORQUE_NM = 20.0
BENCH_MAX_RATE_NM_PER_S = 20_000.0


@dataclass(frozen=True)
class ClosedLoopBandwidth:
    result: BandwidthResult
    control_rate_hz: float
    reply_delay_ticks: tuple[int, int]
    max_rate_nm_per_s: float
    current_limit_a: float
    rms_error_below_10hz_nm: float

    def to_dict(self) -> dict[str, object]:
        return {
            "bandwidth_hz": self.result.bandwidth_hz,
            "amplitude_nm": self.result.amplitude_nm,
            "peak_command_nm": self.result.peak_command_nm,
            "control_rate_hz": self.control_rate_hz,
            "reply_delay_ticks": list(self.reply_delay_ticks),
            "max_rate_nm_per_s": self.max_rate_nm_per_s,
            "current_limit_a": self.current_limit_a,
            "rms_error_below_10hz_nm": self.rms_error_below_10hz_nm,
            "gain_curve": {
                "frequency_hz": self.result.frequencies_hz.round(3).tolist(),
                "gain": self.result.gain.round(4).tolist(),
            },
            "method": "chirp reference, output locked, lock-step controller core + emulator",
        }


def slew_limited_bandwidth_hz(amplitude_nm: float, max_rate_nm_per_s: float) -> float:
    """The frequency above which a sine of this amplitude outruns the rate limit."""
    return max_rate_nm_per_s / (2.0 * math.pi * amplitude_nm)


def closed_loop_bandwidth(
    config: ExoConfig | None = None,
    *,
    amplitude_nm: float = 16.0,
    f0_hz: float = 1.0,
    f1_hz: float = 150.0,
    duration_s: float = 8.0,
    reply_delay_ticks: tuple[int, int] = (1, 1),
    max_rate_nm_per_s: float = BENCH_MAX_RATE_NM_PER_S,
    seed: int = 0,
) -> ClosedLoopBandwidth:
    config = config or load_config()
    params = dataclasses.replace(
        ControllerParams.from_config(config.torque),
        max_torque_nm=BENCH_MAX_TORQUE_NM,
        max_rate_nm_per_s=max_rate_nm_per_s,
        peak_assist_nm=min(config.torque.peak_assist_nm, BENCH_MAX_TORQUE_NM),
    )
    actuator = actuator_from_config(config.motor_emul)
    actuator = dataclasses.replace(actuator, i_max_a=actuator.tau_m_max_nm / actuator.k_t)
    ranges = ranges_for_firmware(config.can.firmware)
    emulator = MotorEmulatorCore(
        {"right": 1},
        actuator,
        ranges=ranges,
        seed=seed,
        sensor_spec=TorqueSensorSpec(noise_std_nm=config.motor_emul.torque_noise_std_nm),
        firmware_config=FirmwareConfig(
            current_loop_bandwidth_hz=config.motor_emul.firmware_current_loop_hz()
        ),
    )
    emulator.set_human_knee("right", 0.0, 0.0)
    controller = LegController("right", params)
    sign = config.torque.mounting_sign
    rate = config.torque.rate_hz
    dt = 1.0 / rate
    rng = np.random.default_rng(seed)

    reply: tuple[MitReply, float] | None = None
    sensor: tuple[TorqueSensorReading, float] | None = None
    pending: list[tuple[int, int, bytes]] = []
    controller.enable(0.0)
    tick, t = 0, 0.0
    chirp_start: int | None = None
    n = round(duration_s * rate)
    k = math.log(f1_hz / f0_hz) / duration_s
    refs = np.zeros(n)
    measured = np.zeros(n)
    peak = 0.0
    while chirp_start is None or tick - chirp_start < n - 1:
        t += dt
        tick += 1
        for _, arb_id, data in [p for p in pending if p[0] <= tick]:
            frame = classify_frame(arb_id, data, ranges)
            if isinstance(frame, MitReply):
                reply = (frame, t)
            elif isinstance(frame, TorqueSensorReading):
                sensor = (frame, t)
        pending = [p for p in pending if p[0] > tick]
        emulator.advance_to(t)
        if chirp_start is None and controller.state.name == "STANDBY":
            chirp_start = tick
        i = -1 if chirp_start is None else tick - chirp_start
        ref = (
            0.0
            if i < 0
            else amplitude_nm * math.sin(2 * math.pi * f0_hz * (math.exp(k * i * dt) - 1.0) / k)
        )
        inputs = LegInputs(
            sensor_torque_nm=sign * sensor[0].torque_nm if sensor else None,
            sensor_received_s=sensor[1] if sensor else None,
            reply=reply[0] if reply else None,
            reply_received_s=reply[1] if reply else None,
            output_velocity_rad_s=sign * reply[0].velocity if reply else None,
        )
        out = controller.track_reference(t, dt, ref, inputs)
        if out.action == BusAction.NONE and controller.state.name == "FAULT":
            raise RuntimeError(f"the loop faulted: {controller.safety.events[-1].reason}")
        data = frame_for(out.action, sign * out.command_nm, ranges)
        if data is not None:
            due = tick + int(rng.integers(reply_delay_ticks[0], reply_delay_ticks[1] + 1))
            pending.extend((due, a, d) for a, d in emulator.handle_frame(t, 1, data))
        if i >= 0:
            refs[i] = ref
            # The bench reads the true interface torque, not the noisy sensor frame.
            measured[i] = sign * emulator.motor(1).tau_a_nm(emulator.time_s)
            peak = max(peak, abs(out.command_nm))
        if tick > n + 20 * rate:
            raise RuntimeError("the controller never left calibration")
    result = bandwidth_from_chirp(refs, measured, rate, f0_hz, f1_hz, peak)
    low = f0_hz * np.exp(k * np.arange(n) * dt) < 10.0  # the chirp's frequency below 10 Hz
    error = float(np.sqrt(np.mean((measured[low] - refs[low]) ** 2)))
    return ClosedLoopBandwidth(
        result, rate, reply_delay_ticks, max_rate_nm_per_s, actuator.i_max_a, error
    )
