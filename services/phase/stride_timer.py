"""Stride-average timer: the classic exoskeleton baseline (pure, clock-injected).

phase = (time since the last heel strike) / (mean of the last ``strides_averaged`` stride
times). Heel strike is detected on the shank: after a swing (pitch rate above
``swing_rate_rad_s``) the rate falls through zero as the shank stops swinging forward, and
the heel lands ``heel_strike_delay_s`` later (16 ms: the median in the synthetic training
walks, offline/phase/training_data.py; the real recordings were not used for it).

It cannot know a stride is shorter or longer than the average until it ends, and it only
learns of a stop when the expected heel strike is overdue (``stop_factor`` × the mean
stride), which is what the learned estimators improve on.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from exolink.errors import ConfigError
from services.phase.features import sagittal
from services.phase.oscillator import PhaseOutput


@dataclass(frozen=True)
class StrideTimerParams:
    swing_rate_rad_s: float = 2.0
    heel_strike_delay_s: float = 0.016
    strides_averaged: int = 3
    min_stride_s: float = 0.4
    max_stride_s: float = 3.0
    stop_factor: float = 1.3

    def __post_init__(self) -> None:
        if self.swing_rate_rad_s <= 0 or self.heel_strike_delay_s < 0:
            raise ConfigError("swing_rate_rad_s must be > 0 and heel_strike_delay_s >= 0")
        if self.strides_averaged < 1:
            raise ConfigError("strides_averaged must be >= 1")
        if not 0 < self.min_stride_s < self.max_stride_s:
            raise ConfigError("need 0 < min_stride_s < max_stride_s")
        if self.stop_factor <= 1.0:
            raise ConfigError("stop_factor must be > 1")


class StrideTimerEstimator:
    """LegPhaseEstimator on the shank IMU."""

    required_segments = ("shank",)

    def __init__(self, params: StrideTimerParams | None = None) -> None:
        self.params = params if params is not None else StrideTimerParams()
        self._strides: deque[float] = deque(maxlen=self.params.strides_averaged)
        self._armed = False
        self._last_rate: float | None = None
        self._last_t: float | None = None
        self._heel_strike_t: float | None = None
        self._pending_t: float | None = None
        self._phase = 0.0

    def _detect(self, t_s: float, rate: float) -> None:
        p = self.params
        if rate > p.swing_rate_rad_s:
            self._armed = True
        if (
            self._armed
            and self._last_rate is not None
            and self._last_t is not None
            and self._last_rate > 0.0 >= rate
        ):
            # Interpolated zero crossing, then the typical delay to heel contact.
            frac = self._last_rate / (self._last_rate - rate)
            self._pending_t = self._last_t + frac * (t_s - self._last_t) + p.heel_strike_delay_s
            self._armed = False
        if self._pending_t is not None and t_s >= self._pending_t:
            # The previous stride runs on until the (delayed) heel strike itself.
            strike, self._pending_t = self._pending_t, None
            if self._heel_strike_t is not None:
                stride = strike - self._heel_strike_t
                if p.min_stride_s <= stride <= p.max_stride_s:
                    self._strides.append(stride)
                elif stride > p.max_stride_s:
                    self._strides.clear()  # after a stand the old cadence means nothing
            self._heel_strike_t = strike

    def update(
        self, t_s: float, segment: str, gyro: Sequence[float], accel: Sequence[float]
    ) -> PhaseOutput | None:
        if segment != "shank":
            return None
        rate = sagittal("shank", gyro, accel)[0]
        if not (math.isfinite(rate) and math.isfinite(t_s)):
            return PhaseOutput(self._phase, self._standing_at(t_s), 0.0)
        self._detect(t_s, rate)
        self._last_rate, self._last_t = rate, t_s
        if self._standing_at(t_s) or self._heel_strike_t is None:
            return PhaseOutput(self._phase, True, 0.0)
        mean_stride = sum(self._strides) / len(self._strides)
        elapsed = max(t_s - self._heel_strike_t, 0.0)
        self._phase = min(100.0 * elapsed / mean_stride, 99.9)
        confidence = 1.0 if len(self._strides) == self._strides.maxlen else 0.5
        return PhaseOutput(self._phase, False, confidence)

    def _standing_at(self, t_s: float) -> bool:
        if not self._strides or self._heel_strike_t is None:
            return True
        mean_stride = sum(self._strides) / len(self._strides)
        return (t_s - self._heel_strike_t) > self.params.stop_factor * mean_stride
