"""Is one IMU still a sensor? Judged per frame from its readings alone (pure).

A lost IMU shows in one of four ways, each caught from the frames themselves:

- **absent**: the frame has no reading of it (a dropout, a dead bus node, a CSV
  column without data);
- **not finite**: a NaN or infinite channel (the IMU messages' fault marker);
- **stuck**: the same six numbers ``stuck_samples`` frames in a row. A worn, working
  IMU never repeats all of gyro and accelerometer exactly: its noise alone moves the
  last bits. 6 frames are 30 ms at 200 Hz, inside the 50 ms a switch may take;
- **impossible**: a channel beyond what the body can make or a MEMS IMU can
  measure (|ω| > 35 rad/s, the 2000 °/s full scale; |a| > 16 g).

A sensor that was lost is trusted again only after ``recover_s`` of good frames: a
loose connector that flickers must not switch estimators back and forth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

Reading = tuple[Sequence[float], Sequence[float]]  # (gyro rad/s, accel m/s²)

GYRO_LIMIT_RAD_S = 35.0
ACCEL_LIMIT_M_S2 = 16.0 * 9.81


class SensorFault(Enum):
    ABSENT = "absent"
    NOT_FINITE = "not_finite"
    STUCK = "stuck"
    IMPOSSIBLE = "impossible"


@dataclass(frozen=True)
class WatchParams:
    stuck_samples: int = 6
    recover_s: float = 0.5

    def __post_init__(self) -> None:
        if self.stuck_samples < 2:
            raise ValueError(f"stuck_samples must be >= 2, got {self.stuck_samples}")
        if not (math.isfinite(self.recover_s) and self.recover_s >= 0):
            raise ValueError(f"recover_s must be finite and >= 0, got {self.recover_s}")


def fault_of(reading: Reading | None) -> SensorFault | None:
    """What is wrong with one reading on its own (stuck needs the history)."""
    if reading is None:
        return SensorFault.ABSENT
    # Unpacked by hand: this runs for every IMU of every frame.
    (gx, gy, gz), (ax, ay, az) = reading
    if not math.isfinite(gx + gy + gz + ax + ay + az):  # NaN and ±inf propagate
        return SensorFault.NOT_FINITE
    if max(abs(gx), abs(gy), abs(gz)) > GYRO_LIMIT_RAD_S:
        return SensorFault.IMPOSSIBLE
    if max(abs(ax), abs(ay), abs(az)) > ACCEL_LIMIT_M_S2:
        return SensorFault.IMPOSSIBLE
    return None


class SensorWatch:
    """One IMU's state across frames: healthy, or lost (with the fault that lost it)."""

    def __init__(self, params: WatchParams | None = None) -> None:
        self.params = params or WatchParams()
        self._last: Reading | None = None
        self._repeats = 0
        self._good_since: float | None = None
        self.lost = False
        self.fault: SensorFault | None = None
        self.losses = 0

    def observe(self, t_s: float, reading: Reading | None) -> bool:
        """Fold in this frame's reading (None: absent); True while the sensor is usable."""
        fault = fault_of(reading)
        if fault is None:
            values = (reading[0], reading[1])  # type: ignore[index]
            self._repeats = self._repeats + 1 if values == self._last else 1
            self._last = values
            if self._repeats >= self.params.stuck_samples:
                fault = SensorFault.STUCK
        else:
            self._last = None
            self._repeats = 0
        if fault is not None:
            if not self.lost:
                self.losses += 1
            self.lost = True
            self.fault = fault
            self._good_since = None
            return False
        if self.lost:
            if self._good_since is None:
                self._good_since = t_s
            if t_s - self._good_since < self.params.recover_s:
                return False
            self.lost = False
            self.fault = None
        return True
