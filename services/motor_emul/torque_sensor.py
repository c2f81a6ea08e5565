"""The custom torque sensor between actuator and shank frame (paper §2): ±40 N·m, 0.1 N·m.

Reading = quantise(saturate(τ_a + noise)). Noise is Gaussian, seeded (default σ 0.02 N·m),
so a run is reproducible. At or beyond full scale the reading is clamped and the
``saturated`` bit is set. A fault can be injected; the frame then carries the fault bit
and the torque field must not be used by the receiver.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from exolink.can_codec import TorqueSensorReading, encode_torque_sensor
from exolink.errors import ConfigError


@dataclass(frozen=True)
class TorqueSensorSpec:
    full_scale_nm: float = 40.0
    resolution_nm: float = 0.1
    noise_std_nm: float = 0.02

    def __post_init__(self) -> None:
        for name in ("full_scale_nm", "resolution_nm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"torque sensor {name} must be > 0, got {value}")
        if not (math.isfinite(self.noise_std_nm) and self.noise_std_nm >= 0):
            raise ConfigError(f"torque sensor noise_std_nm must be >= 0, got {self.noise_std_nm}")
        if self.resolution_nm < 0.01:
            raise ConfigError("resolution finer than the frame's 0.01 N·m LSB cannot be sent")


class TorqueSensor:
    """One sensor; ``read`` draws noise, so call it once per frame sent."""

    def __init__(self, sensor_id: int, spec: TorqueSensorSpec | None = None, seed: int = 0) -> None:
        self.sensor_id = sensor_id
        self.spec = spec or TorqueSensorSpec()
        self.fault = False
        self.counter = 0
        self._rng = random.Random(seed)

    def read(self, true_torque_nm: float) -> TorqueSensorReading:
        spec = self.spec
        noisy = true_torque_nm
        if spec.noise_std_nm > 0:
            noisy += self._rng.gauss(0.0, spec.noise_std_nm)
        saturated = abs(noisy) >= spec.full_scale_nm
        if saturated:
            noisy = math.copysign(spec.full_scale_nm, noisy)
        quantised = round(noisy / spec.resolution_nm) * spec.resolution_nm
        reading = TorqueSensorReading(
            sensor_id=self.sensor_id,
            torque_nm=quantised,
            saturated=saturated,
            fault=self.fault,
            counter=self.counter,
        )
        self.counter = (self.counter + 1) & 0xFFFF
        return reading

    def frame(self, true_torque_nm: float) -> bytes:
        """Read once and encode the CAN frame data."""
        return encode_torque_sensor(self.read(true_torque_nm))
