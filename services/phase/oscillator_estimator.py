"""The oscillator baseline as a leg estimator: thigh IMU → thigh angle → phase portrait."""

from __future__ import annotations

from collections.abc import Sequence

from services.phase.oscillator import OscillatorParams, PhaseOscillator, PhaseOutput
from services.phase.thigh_angle_filter import InvalidImuSampleError, ThighAngleFilter


class OscillatorEstimator:
    required_segments = ("thigh",)

    def __init__(self, params: OscillatorParams | None = None, cutoff_hz: float = 0.1) -> None:
        self._filter = ThighAngleFilter(cutoff_hz=cutoff_hz)
        self._oscillator = PhaseOscillator(params)
        self._last_t: float | None = None
        self.rejected = 0

    def update(
        self, t_s: float, segment: str, gyro: Sequence[float], accel: Sequence[float]
    ) -> PhaseOutput | None:
        if segment != "thigh":
            return None
        dt = 0.0 if self._last_t is None else t_s - self._last_t
        try:
            angle = self._filter.update(dt if dt > 0 else 1e-3, gyro, accel)
        except InvalidImuSampleError:
            # A faulty sample must not move the estimate; the oscillator holds its
            # phase with confidence 0 so the torque service fades assistance.
            self.rejected += 1
            return self._oscillator.update(t_s, float("nan"), float("nan"))
        self._last_t = t_s
        return self._oscillator.update(t_s, angle, float(gyro[2]))
