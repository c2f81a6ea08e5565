"""Thigh pitch from one thigh IMU: a complementary filter (pure, clock-injected).

The gyro integrates well over short times but drifts; the accelerometer's tilt is
drift-free but corrupted by the leg's own accelerations during walking. Blending a
high-passed gyro integral with a low-passed accelerometer tilt (crossover
``cutoff_hz``) keeps the best of each.

Choosing the cutoff: the estimate's error is the accelerometer's tilt error
low-passed at ``cutoff_hz`` plus a constant offset of gyro_bias·τ (τ = 1/(2π·f_c)).
For an IMU 0.2 m below the hip on a thigh swinging ±25° at 1 stride/s the swing's
own acceleration gives a peak error of about 9.4° at 0.5 Hz, 2.3° at 0.1 Hz and
1.3° at 0.05 Hz, while 1 °/s of gyro bias costs 0.3°, 1.6° and 3.2° of constant
offset. A constant offset is harmless to the phase oscillator (its centre adapts);
a swing-synchronous error distorts its portrait, so the phase node is better
served by 0.05–0.1 Hz than by the 0.5 Hz default.

Frame (project convention, thigh IMU): x anterior, y along the thigh pointing
proximal, z to the subject's right. Hence ``gyro_z = dθ_t/dt`` and, at rest,
``accel = g·(sin θ_t, cos θ_t, 0)``, so the accelerometer tilt is ``atan2(a_x, a_y)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from exolink.errors import ConfigError, DecodeError

# Well above any MEMS gyro's range (±2000 °/s ≈ 35 rad/s): a larger rate is a corrupt sample.
MAX_GYRO_RAD_S = 100.0


class InvalidImuSampleError(DecodeError):
    """An IMU sample (or its time step) cannot be used: non-finite or non-positive dt."""


def _wrap_pi(angle: float) -> float:
    """Wrap an angle into [-π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class ThighAngleFilter:
    """Complementary filter estimating thigh pitch θ_t [rad].

    ``update`` raises :class:`InvalidImuSampleError` for a non-finite sample or a
    non-positive/non-finite ``dt_s`` and leaves the state untouched, so one bad
    packet never corrupts the estimate and the caller must decide what to do.
    """

    def __init__(self, cutoff_hz: float = 0.5, max_gyro_rad_s: float = MAX_GYRO_RAD_S) -> None:
        if not (math.isfinite(cutoff_hz) and cutoff_hz > 0.0):
            raise ConfigError(f"cutoff_hz must be finite and > 0, got {cutoff_hz!r}")
        if not (math.isfinite(max_gyro_rad_s) and max_gyro_rad_s > 0.0):
            raise ConfigError(f"max_gyro_rad_s must be finite and > 0, got {max_gyro_rad_s!r}")
        self._max_gyro_rad_s = max_gyro_rad_s
        self._tau_s = 1.0 / (2.0 * math.pi * cutoff_hz)
        self._angle_rad: float | None = None
        self._last_gyro_z = 0.0

    @property
    def cutoff_hz(self) -> float:
        return 1.0 / (2.0 * math.pi * self._tau_s)

    @property
    def angle_rad(self) -> float | None:
        """The current estimate, or None before the first sample."""
        return self._angle_rad

    def reset(self) -> None:
        """Forget the estimate; the next sample re-initialises from the accelerometer."""
        self._angle_rad = None

    def update(self, dt_s: float, gyro: Sequence[float], accel: Sequence[float]) -> float:
        """Fold in one sample (gyro [rad/s], accel [m/s²], sensor frame) and return θ_t [rad].

        ``dt_s`` is the time since the previous sample; it is ignored on the first
        sample, which initialises the estimate from the accelerometer tilt alone.
        """
        if len(gyro) != 3 or len(accel) != 3:
            raise InvalidImuSampleError("gyro and accel must each have 3 components")
        gyro_z = float(gyro[2])
        a_x, a_y = float(accel[0]), float(accel[1])
        if not all(math.isfinite(v) for v in (gyro_z, a_x, a_y)):
            raise InvalidImuSampleError(f"non-finite IMU sample: gyro={gyro!r} accel={accel!r}")
        if abs(gyro_z) > self._max_gyro_rad_s:
            raise InvalidImuSampleError(f"implausible thigh rate {gyro_z!r} rad/s")
        accel_tilt = math.atan2(a_x, a_y)

        if self._angle_rad is None:
            self._angle_rad = accel_tilt
            self._last_gyro_z = gyro_z
            return accel_tilt

        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise InvalidImuSampleError(f"dt_s must be finite and > 0, got {dt_s!r}")
        # Trapezoidal integration: rectangle rule would lead the angle by half a sample.
        predicted = _wrap_pi(self._angle_rad + 0.5 * (self._last_gyro_z + gyro_z) * dt_s)
        # Exact first-order weight, so a long gap simply trusts the accelerometer more.
        accel_weight = 1.0 - math.exp(-dt_s / self._tau_s)
        # Blend on the wrapped innovation so the estimate never jumps across ±π.
        angle = predicted + accel_weight * _wrap_pi(accel_tilt - predicted)
        self._angle_rad = _wrap_pi(angle)
        self._last_gyro_z = gyro_z
        return self._angle_rad
