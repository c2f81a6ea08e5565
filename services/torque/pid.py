"""PID controller with clamping anti-windup (pure, clock-injected).

The mid-level torque loop of the paper (§2): the reference τ_r is tracked on the
torque sensor's τ_a. Choices, each for a reason:

* **Derivative on the measurement**, not the error, so a step in the set-point
  (the profile has steep flanks) does not kick the output.
* **Optional first-order filter** on the derivative (``derivative_filter_hz``),
  because the torque sensor's 0.1 N·m quantisation differentiates into spikes.
* **Conditional integration** (clamping anti-windup): the integrator does not
  move in the direction that would push a saturated output further into
  saturation, and the integral term alone never leaves the output range (widened
  to include 0, where it starts).
  After a long saturation the loop therefore recovers at once instead of first
  unwinding a huge integral.
* **Bounded arithmetic**: every term is saturated at ±1e12 before summing, so no
  finite input, however absurd, can overflow into inf or NaN.
"""

from __future__ import annotations

import math

from exolink.errors import ConfigError, SafetyError

_TERM_LIMIT = 1e12  # far beyond any torque; only there to keep arithmetic finite


def _bounded(value: float) -> float:
    return min(max(value, -_TERM_LIMIT), _TERM_LIMIT)


class PidController:
    """Discrete PID: ``u = clamp(ff + kp·e + I - kd·dy/dt, output_min, output_max)``."""

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        output_min: float,
        output_max: float,
        derivative_filter_hz: float | None = None,
    ) -> None:
        for name, value in (("kp", kp), ("ki", ki), ("kd", kd)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(output_min) and math.isfinite(output_max)):
            raise ConfigError("output limits must be finite")
        if not output_min < output_max:
            raise ConfigError(f"need output_min < output_max, got {output_min}, {output_max}")
        if derivative_filter_hz is not None and not (
            math.isfinite(derivative_filter_hz) and derivative_filter_hz > 0.0
        ):
            raise ConfigError(f"derivative_filter_hz must be > 0, got {derivative_filter_hz!r}")
        self.kp = kp
        self.ki = ki
        self.kd = kd
        self.output_min = output_min
        self.output_max = output_max
        # The integral alone may span the output range (and 0, where it starts).
        self._integral_min = min(output_min, 0.0)
        self._integral_max = max(output_max, 0.0)
        self._derivative_tau_s = (
            None if derivative_filter_hz is None else 1.0 / (2.0 * math.pi * derivative_filter_hz)
        )
        self.reset()

    def reset(self) -> None:
        """Forget the integral and derivative history (e.g. when assistance restarts)."""
        self._integral = 0.0
        self._last_measurement: float | None = None
        self._derivative = 0.0
        self._last_output = 0.0

    @property
    def integral(self) -> float:
        """The integral term's current contribution to the output (ki already applied)."""
        return self._integral

    @property
    def last_output(self) -> float:
        return self._last_output

    def update(
        self, dt_s: float, setpoint: float, measurement: float, feedforward: float = 0.0
    ) -> float:
        """Advance by ``dt_s`` and return the clamped output.

        Raises :class:`SafetyError` (state untouched) for a non-finite input or a
        non-positive ``dt_s``: a controller that silently ran on NaN would be worse.
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise SafetyError(f"PID dt_s must be finite and > 0, got {dt_s!r}")
        if not all(math.isfinite(v) for v in (setpoint, measurement, feedforward)):
            raise SafetyError(
                f"non-finite PID input: setpoint={setpoint!r} measurement={measurement!r} "
                f"feedforward={feedforward!r}"
            )
        error = _bounded(setpoint - measurement)
        proportional = _bounded(self.kp * error)

        if self._last_measurement is None or self.kd == 0.0:
            derivative = 0.0
        else:
            rate = _bounded(_bounded(measurement - self._last_measurement) / dt_s)
            raw = _bounded(-self.kd * rate)
            if self._derivative_tau_s is None:
                derivative = raw
            else:
                alpha = 1.0 - math.exp(-dt_s / self._derivative_tau_s)
                derivative = self._derivative + alpha * (raw - self._derivative)

        base = _bounded(feedforward) + proportional + derivative
        candidate = _bounded(self._integral + _bounded(self.ki * error * dt_s))
        candidate = min(max(candidate, self._integral_min), self._integral_max)
        unsaturated = base + candidate
        # Integrate only if doing so does not drive the output further past a limit.
        winding_up = (unsaturated > self.output_max and candidate > self._integral) or (
            unsaturated < self.output_min and candidate < self._integral
        )
        if not winding_up:
            self._integral = candidate

        output = min(max(base + self._integral, self.output_min), self.output_max)
        self._last_measurement = measurement
        self._derivative = derivative
        self._last_output = output
        return output
