"""Checks that the IMU frames come at the rate the estimators were built for (pure).

Why: a learned estimator's features are built for one IMU rate
(``FeatureSpec.at_input_rate``), and the phase service takes that rate from the config.
A stream at another rate (a recording replayed from a faster IMU, a bridge with its own
config) would give wrong phases with nothing to show for it. The frames' simulation
times say the true rate; a mismatch stops the service with the figure to set, and the
torque service, its phase source gone, leaves assistance.
"""

from __future__ import annotations

import statistics

from exolink.errors import ConfigError


class ImuRateCheck:
    """Compares the spacing of the first ``pairs`` consecutive frames with ``rate_hz``."""

    def __init__(self, rate_hz: float, pairs: int = 20, tolerance: float = 0.05) -> None:
        self.rate_hz = rate_hz
        self._pairs = pairs
        self._tolerance = tolerance
        self._spacings: list[float] = []
        self._last: tuple[int, float] | None = None
        self.confirmed = False

    def observe(self, seq: int, sim_time_s: float) -> None:
        """One frame; raises ConfigError once the stream's rate is known to differ."""
        if self.confirmed:
            return
        last, self._last = self._last, (seq, sim_time_s)
        if last is None or seq != last[0] + 1 or not sim_time_s > last[1]:
            return  # a gap or a restart says nothing about the spacing
        self._spacings.append(sim_time_s - last[1])
        if len(self._spacings) < self._pairs:
            return
        measured_hz = 1.0 / statistics.median(self._spacings)
        if abs(measured_hz - self.rate_hz) > self._tolerance * self.rate_hz:
            raise ConfigError(
                f"IMU frames come at {measured_hz:.1f} Hz but imu_bridge.rate_hz is "
                f"{self.rate_hz:g} Hz; set imu_bridge.rate_hz={measured_hz:.0f}"
            )
        self.confirmed = True
