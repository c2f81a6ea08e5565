"""Gyroscope and accelerometer readings of segment-mounted IMUs from sagittal kinematics.

Pure rigid-body kinematics in the sagittal plane (world X forward, Y up, Z right; angles
about +Z). A segment at pitch θ has the unit vectors e = (cos θ, sin θ) (sensor "anterior")
and n = (−sin θ, cos θ) (along the segment, proximal). A sensor at the offset
r = o_e·e + o_n·n from the segment's pivot point P accelerates at

    a = a_P + θ̈·(o_e·n − o_n·e) − θ̇²·r

and reads the specific force f = a − g = a + (0, 9.81) in its own frame:

- thigh / pelvis IMU (x anterior, y proximal, z right): gyro = (0, 0, θ̇),
  accel = (f·e, f·n, 0);
- shank IMU (z anterior, y proximal, x = y × z = left): gyro = (−θ̇, 0, 0),
  accel = (0, f·n, f·e).

Pivots: the hip joint centre for thigh and pelvis, the knee (hip + thigh vector) for the
shank. Every function works on floats or numpy arrays (pass ``math`` or ``numpy`` as ``xp``).

Sensor errors: each sensor gets a fixed, seeded mounting rotation (``misalignment_deg``
about a uniformly random axis), a constant bias per channel and white noise. The measured
vector is ``R·v_ideal + bias + noise`` where R maps ideal-frame coordinates to the actual
(misaligned) frame's coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from exolink.errors import ConfigError
from gaitsim.gait_model import BodySegments, G, Jet, Num

Vec3 = tuple[Num, Num, Num]
Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]

# Fixed order of the five sensors, used for noise columns and array outputs.
SENSORS: tuple[tuple[str, str], ...] = (
    ("left", "thigh"),
    ("left", "shank"),
    ("right", "thigh"),
    ("right", "shank"),
    ("center", "pelvis"),
)
IDENTITY: Matrix3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True, slots=True)
class ImuMounting:
    """Where the IMUs sit on their segments."""

    thigh_fraction: float = 0.5  # of thigh length, measured from the hip
    shank_fraction: float = 0.5  # of shank length, measured from the knee
    pelvis_offset_m: float = 0.08  # above the hip joint centre, along the pelvis y axis

    def __post_init__(self) -> None:
        for name in ("thigh_fraction", "shank_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {value}")
        if not -0.5 <= self.pelvis_offset_m <= 0.5:
            raise ConfigError(f"pelvis_offset_m must be in [-0.5, 0.5], got {self.pelvis_offset_m}")


@dataclass(frozen=True, slots=True)
class ImuErrorModel:
    """Sensor error magnitudes. Standard deviations; the misalignment angle is exact."""

    gyro_noise_rad_s: float = 0.005
    accel_noise_m_s2: float = 0.05
    gyro_bias_rad_s: float = 0.005
    accel_bias_m_s2: float = 0.05
    misalignment_deg: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "gyro_noise_rad_s",
            "accel_noise_m_s2",
            "gyro_bias_rad_s",
            "accel_bias_m_s2",
            "misalignment_deg",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be finite and >= 0, got {value}")
        if self.misalignment_deg > 20:
            raise ConfigError(f"misalignment_deg={self.misalignment_deg} is not 'small' (<= 20)")

    @classmethod
    def ideal(cls) -> ImuErrorModel:
        """No noise, no bias, no misalignment: readings are the exact kinematics."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def has_noise(self) -> bool:
        return self.gyro_noise_rad_s > 0 or self.accel_noise_m_s2 > 0


@dataclass(frozen=True, slots=True)
class SensorErrors:
    """The fixed (per run) error realisation of one sensor."""

    rotation: Matrix3
    gyro_bias: tuple[float, float, float]
    accel_bias: tuple[float, float, float]


def rotation_about_axis(axis: tuple[float, float, float], angle_rad: float) -> Matrix3:
    """Rodrigues rotation matrix; ``axis`` need not be normalised."""
    norm = math.sqrt(sum(a * a for a in axis))
    if norm == 0:
        raise ConfigError("rotation axis must be non-zero")
    x, y, z = (a / norm for a in axis)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    v = 1.0 - c
    return (
        (c + x * x * v, x * y * v - z * s, x * z * v + y * s),
        (y * x * v + z * s, c + y * y * v, y * z * v - x * s),
        (z * x * v - y * s, z * y * v + x * s, c + z * z * v),
    )


def draw_sensor_errors(model: ImuErrorModel, rng: np.random.Generator) -> SensorErrors:
    """Draw one sensor's misalignment axis and biases (always consuming the same draws)."""
    axis = rng.standard_normal(3)
    gyro_bias = rng.standard_normal(3) * model.gyro_bias_rad_s
    accel_bias = rng.standard_normal(3) * model.accel_bias_m_s2
    angle = math.radians(model.misalignment_deg)
    rotation = rotation_about_axis(tuple(float(a) for a in axis), angle) if angle else IDENTITY
    return SensorErrors(
        rotation,
        tuple(float(b) for b in gyro_bias),
        tuple(float(b) for b in accel_bias),
    )


def offset_point_acceleration(
    angle: Jet, cos_a: Num, sin_a: Num, pivot_acc: tuple[Num, Num], o_e: float, o_n: float
) -> tuple[Num, Num]:
    """World acceleration of a point at offset (o_e, o_n) in a segment rotating about a pivot."""
    _, omega, alpha = angle
    rx = o_e * cos_a - o_n * sin_a
    ry = o_e * sin_a + o_n * cos_a
    w2 = omega * omega
    # θ̈·(o_e·n − o_n·e) with n = (−sin, cos), e = (cos, sin), minus the centripetal θ̇²·r.
    ax = pivot_acc[0] + alpha * (-o_e * sin_a - o_n * cos_a) - w2 * rx
    ay = pivot_acc[1] + alpha * (o_e * cos_a - o_n * sin_a) - w2 * ry
    return ax, ay


def specific_force_in_segment(acc: tuple[Num, Num], cos_a: Num, sin_a: Num) -> tuple[Num, Num]:
    """(f·e, f·n) of the specific force f = a − g, g = (0, −9.81)."""
    fx = acc[0]
    fy = acc[1] + G
    return fx * cos_a + fy * sin_a, -fx * sin_a + fy * cos_a


def sagittal_readings(
    hip_acc: tuple[Num, Num],
    pelvis: Jet,
    legs: tuple[tuple[Jet, Jet], tuple[Jet, Jet]],
    body: BodySegments,
    mounting: ImuMounting,
    xp: ModuleType,
) -> list[tuple[Num, Num, Num]]:
    """(θ̇, f·e, f·n) of the five sensors in ``SENSORS`` order: all a sagittal IMU can sense.

    ``legs`` is ((left thigh, left shank), (right thigh, right shank)) pitch jets. How these
    map onto the axes of each sensor frame is :data:`FRAME_AXES`.
    """
    out: list[tuple[Num, Num, Num]] = []
    d_thigh = mounting.thigh_fraction * body.thigh_m
    d_shank = mounting.shank_fraction * body.shank_m
    for thigh, shank in legs:
        ct, st = xp.cos(thigh[0]), xp.sin(thigh[0])
        acc = offset_point_acceleration(thigh, ct, st, hip_acc, 0.0, -d_thigh)
        out.append((thigh[1], *specific_force_in_segment(acc, ct, st)))
        knee_acc = offset_point_acceleration(thigh, ct, st, hip_acc, 0.0, -body.thigh_m)
        cs, ss = xp.cos(shank[0]), xp.sin(shank[0])
        acc = offset_point_acceleration(shank, cs, ss, knee_acc, 0.0, -d_shank)
        out.append((shank[1], *specific_force_in_segment(acc, cs, ss)))
    cp, sp = xp.cos(pelvis[0]), xp.sin(pelvis[0])
    acc = offset_point_acceleration(pelvis, cp, sp, hip_acc, 0.0, mounting.pelvis_offset_m)
    out.append((pelvis[1], *specific_force_in_segment(acc, cp, sp)))
    return out


# Where the sagittal quantities land in each ideal sensor frame: (axis, sign) of the gyro
# reading θ̇, then the axes of f·e (anterior) and f·n (proximal).
FRAME_AXES: dict[str, tuple[tuple[int, float], int, int]] = {
    "thigh": ((2, 1.0), 0, 1),  # gyro_z = θ̇, accel = (f·e, f·n, 0)
    "pelvis": ((2, 1.0), 0, 1),
    "shank": ((0, -1.0), 2, 1),  # gyro_x = −θ̇ (x points left), accel = (0, f·n, f·e)
}


def ideal_vectors(segment: str, omega: Num, f_e: Num, f_n: Num) -> tuple[Vec3, Vec3]:
    """Error-free (gyro, accel) 3-vectors of a sensor on ``segment``."""
    (g_axis, g_sign), e_axis, n_axis = FRAME_AXES[segment]
    zero = omega * 0.0
    gyro = [zero, zero, zero]
    accel = [zero, zero, zero]
    gyro[g_axis] = g_sign * omega
    accel[e_axis] = f_e
    accel[n_axis] = f_n
    return (gyro[0], gyro[1], gyro[2]), (accel[0], accel[1], accel[2])


class SensorModel:
    """One mounted sensor: its frame, fixed errors and noise levels, as a fast linear map.

    With the misalignment R (ideal → actual frame) the ideal vectors are sparse, so the
    measurement is bias + θ̇·c_g + (f·e)·c_e + (f·n)·c_n + noise, where the c are the
    (signed) columns of R picked by the frame's axes.
    """

    __slots__ = ("segment", "errors", "model", "_cols")

    def __init__(self, segment: str, errors: SensorErrors, model: ImuErrorModel) -> None:
        (g_axis, g_sign), e_axis, n_axis = FRAME_AXES[segment]
        r = errors.rotation
        self.segment = segment
        self.errors = errors
        self.model = model
        self._cols = (
            tuple(g_sign * r[i][g_axis] for i in range(3)),
            tuple(r[i][e_axis] for i in range(3)),
            tuple(r[i][n_axis] for i in range(3)),
        )

    def measure(
        self, omega: Num, f_e: Num, f_n: Num, noise: Sequence[Num] | None
    ) -> tuple[Vec3, Vec3]:
        """(gyro, accel) as read by this sensor; ``noise`` holds 6 unit normals or None."""
        (g0, g1, g2), (e0, e1, e2), (n0, n1, n2) = self._cols
        gb = self.errors.gyro_bias
        ab = self.errors.accel_bias
        gx = gb[0] + g0 * omega
        gy = gb[1] + g1 * omega
        gz = gb[2] + g2 * omega
        ax = ab[0] + e0 * f_e + n0 * f_n
        ay = ab[1] + e1 * f_e + n1 * f_n
        az = ab[2] + e2 * f_e + n2 * f_n
        if noise is not None:
            sg = self.model.gyro_noise_rad_s
            sa = self.model.accel_noise_m_s2
            gx = gx + sg * noise[0]
            gy = gy + sg * noise[1]
            gz = gz + sg * noise[2]
            ax = ax + sa * noise[3]
            ay = ay + sa * noise[4]
            az = az + sa * noise[5]
        return (gx, gy, gz), (ax, ay, az)
