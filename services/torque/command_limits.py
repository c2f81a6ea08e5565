"""The one place that bounds what reaches the motor: magnitude and slew-rate limits.

Every torque command passes :meth:`CommandLimiter.apply` immediately before it is
encoded and sent. Rules:

* |τ| ≤ ``max_abs_nm`` always.
* |Δτ| ≤ ``max_rate_nm_per_s``·dt during normal operation, in **both** directions:
  an abrupt drop is as much a jolt to the wearer's knee as an abrupt rise, and the
  controller fading assistance out should do so smoothly.
* Two exceptions drop to 0 N·m at once, bypassing the rate limit, because removing
  torque is always the safe direction when something is wrong:
  a non-finite request (NaN/inf: the upstream computation is broken, so nothing it
  asks for can be trusted, not even "ramp down"), and :meth:`force_zero` (a safety
  stop). After either, the command ramps up from 0 at the rate limit again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from exolink.errors import ConfigError, SafetyError


@dataclass(slots=True)
class LimitedCommand:
    """The torque to send and why it differs from what was asked for."""

    torque_nm: float
    clamped_abs: bool  # the request exceeded max_abs_nm
    clamped_rate: bool  # the slew-rate limit changed the output
    non_finite: bool = False  # the request was NaN/inf and was replaced by 0
    forced_zero: bool = False  # force_zero() dropped the command

    def __post_init__(self) -> None:
        if not math.isfinite(self.torque_nm):
            raise SafetyError(f"torque_nm must be finite, got {self.torque_nm!r}")


class CommandLimiter:
    """Magnitude and slew-rate limiter; see the module docstring for the rules."""

    def __init__(self, max_abs_nm: float, max_rate_nm_per_s: float) -> None:
        if not (math.isfinite(max_abs_nm) and max_abs_nm > 0.0):
            raise ConfigError(f"max_abs_nm must be finite and > 0, got {max_abs_nm!r}")
        if not (math.isfinite(max_rate_nm_per_s) and max_rate_nm_per_s > 0.0):
            raise ConfigError(
                f"max_rate_nm_per_s must be finite and > 0, got {max_rate_nm_per_s!r}"
            )
        self.max_abs_nm = max_abs_nm
        self.max_rate_nm_per_s = max_rate_nm_per_s
        self._last_nm = 0.0

    @property
    def last_nm(self) -> float:
        """The command most recently let through (0 before the first)."""
        return self._last_nm

    def apply(self, dt_s: float, requested_nm: float) -> LimitedCommand:
        """Limit one request; ``dt_s`` is the time since the previous command.

        ``dt_s == 0`` is allowed and permits no change. A negative or non-finite
        ``dt_s`` is a caller bug: :class:`SafetyError` is raised and the state is
        untouched (the caller should then :meth:`force_zero`).
        """
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise SafetyError(f"command dt_s must be finite and >= 0, got {dt_s!r}")
        if not math.isfinite(requested_nm):
            self._last_nm = 0.0
            return LimitedCommand(0.0, clamped_abs=False, clamped_rate=False, non_finite=True)

        target = min(max(requested_nm, -self.max_abs_nm), self.max_abs_nm)
        clamped_abs = target != requested_nm
        max_step = self.max_rate_nm_per_s * dt_s  # finite*finite may be inf: fine for min/max
        lo, hi = self._last_nm - max_step, self._last_nm + max_step
        torque = min(max(target, lo), hi)
        clamped_rate = torque != target
        self._last_nm = torque
        return LimitedCommand(torque, clamped_abs=clamped_abs, clamped_rate=clamped_rate)

    def force_zero(self) -> LimitedCommand:
        """Drop the command to 0 N·m at once (safety stop); the next apply ramps from 0."""
        self._last_nm = 0.0
        return LimitedCommand(0.0, clamped_abs=False, clamped_rate=False, forced_zero=True)
