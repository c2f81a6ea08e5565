"""Eq. 1's four constraints as vectorised functions of (r_g, n), and their requirements.

Margins are relative and signed so that every constraint reads the same way:
``margin >= 0`` means satisfied, ``margin == 0`` means active. For the three
lower bounds (torque, speed, bandwidth) ``margin = value / required − 1``; for the
backdrive upper bound ``margin = 1 − value / allowed``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from exolink.errors import ConfigError
from services.optimizer.model import (
    NOMINAL_GEAR_RATIO,
    NORMATIVE_KNEE_FLEXION,
    TABLE3_MOTOR,
    BackdriveModel,
    FloatArray,
    KneeTrajectory,
    MotorParams,
    backdrive_harmonics,
    backdrive_peak,
    backdrive_rms,
    calibrate_stiffness,
    dc_output_speed,
    natural_frequency,
    required_torque,
    scale_motor,
    stall_torque,
)

CONSTRAINTS = ("torque", "speed", "bandwidth", "backdrive")
BackdriveMetric = Literal["rms", "peak"]
TorqueLimit = Literal["tau_m_max", "current"]
Objective = Literal["mass", "energy"]

#: Eq. 2 is a downward parabola fitted to 61 people; below ~7.4 kg it goes negative and
#: past its vertex (165.5 kg) it falls again, so masses outside this range are rejected.
MIN_BODY_MASS_KG = 8.0
MAX_BODY_MASS_KG = 165.0


@dataclass(frozen=True)
class DesignSettings:
    """Everything the constraints depend on besides (r_g, n) and the body mass.

    ``k_c=None`` calibrates the wearable stiffness so that Eq. 8 puts the nominal design
    (reference motor, n = 9) at ``calibration_hz`` (the measured 40 Hz).
    """

    motor: MotorParams = TABLE3_MOTOR
    controller_gain: float = 1.0  # K in V = K·(τ_r − τ_a), V/(N·m); the paper's "k_p = 1"
    k_c: float | None = None  # wearable stiffness, N·m/rad
    calibration_hz: float = 40.0
    calibration_gear_ratio: float = NOMINAL_GEAR_RATIO
    trajectory: KneeTrajectory = NORMATIVE_KNEE_FLEXION
    backdrive_metric: BackdriveMetric = "rms"
    # paper: Eq. 9 as written (terminals shorted); emulator: the winding open, as the
    # emulator's unpowered driver and the paper's power-off measurement (docs/optimizer.md).
    backdrive_model: BackdriveModel = "paper"
    torque_limit: TorqueLimit = "tau_m_max"
    omega_req: float = 10.7  # rad/s
    omega_n_req_hz: float = 20.0
    tau_b_req: float = 4.0  # N·m
    peak_samples: int = 256
    gap_radius_bounds_m: tuple[float, float] = (0.005, 0.12)
    gear_ratio_bounds: tuple[float, float] = (1.0, 30.0)
    # Beyond the paper (energy.py): "energy" minimises the copper loss of one gait cycle;
    # max_actuator_mass_kg caps the motor mass (without it the energy optimum runs to the
    # largest radius in the box, since the loss falls as 1/r_g³).
    objective: Objective = "mass"
    max_actuator_mass_kg: float | None = None

    def __post_init__(self) -> None:
        positive = {
            "calibration_hz": self.calibration_hz,
            "calibration_gear_ratio": self.calibration_gear_ratio,
            "omega_req": self.omega_req,
            "omega_n_req_hz": self.omega_n_req_hz,
            "tau_b_req": self.tau_b_req,
        }
        if self.k_c is not None:
            positive["k_c"] = self.k_c
        if self.max_actuator_mass_kg is not None:
            positive["max_actuator_mass_kg"] = self.max_actuator_mass_kg
        if self.objective not in ("mass", "energy"):
            raise ConfigError(f"objective must be 'mass' or 'energy', got {self.objective!r}")
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"optimizer setting {name} must be finite and > 0, got {value}")
        if not (math.isfinite(self.controller_gain) and self.controller_gain >= 0):
            raise ConfigError(
                f"controller_gain must be finite and >= 0, got {self.controller_gain}"
            )
        if self.backdrive_metric not in ("rms", "peak"):
            raise ConfigError(
                f"backdrive_metric must be 'rms' or 'peak', got {self.backdrive_metric!r}"
            )
        if self.backdrive_model not in ("paper", "emulator"):
            raise ConfigError(
                f"backdrive_model must be 'paper' or 'emulator', got {self.backdrive_model!r}"
            )
        if self.torque_limit not in ("tau_m_max", "current"):
            raise ConfigError(
                f"torque_limit must be 'tau_m_max' or 'current', got {self.torque_limit!r}"
            )
        if self.peak_samples < 16:
            raise ConfigError("peak_samples must be >= 16")
        for name, (lo, hi) in (
            ("gap_radius_bounds_m", self.gap_radius_bounds_m),
            ("gear_ratio_bounds", self.gear_ratio_bounds),
        ):
            if not (0 < lo < hi and math.isfinite(hi)):
                raise ConfigError(f"{name} must satisfy 0 < low < high, got {(lo, hi)}")

    @cached_property
    def stiffness(self) -> float:
        """k_c actually used [N·m/rad]: the given one, or the 40 Hz calibration."""
        if self.k_c is not None:
            return self.k_c
        return calibrate_stiffness(
            self.motor, self.calibration_gear_ratio, self.controller_gain, self.calibration_hz
        )


@dataclass(frozen=True)
class Requirements:
    """Eq. 1's right-hand sides for one body mass."""

    body_mass_kg: float
    tau_a_req: float  # N·m
    omega_req: float  # rad/s
    omega_n_req_hz: float
    tau_b_req: float  # N·m

    def as_dict(self) -> dict[str, float]:
        return {
            "tau_a_req_nm": self.tau_a_req,
            "omega_req_rad_s": self.omega_req,
            "omega_n_req_hz": self.omega_n_req_hz,
            "tau_b_req_nm": self.tau_b_req,
        }


def requirements_for_mass(body_mass_kg: float, settings: DesignSettings) -> Requirements:
    w = float(body_mass_kg)
    if not (math.isfinite(w) and MIN_BODY_MASS_KG <= w <= MAX_BODY_MASS_KG):
        raise ConfigError(
            f"body mass {body_mass_kg!r} kg is outside Eq. 2's valid range "
            f"{MIN_BODY_MASS_KG:g}–{MAX_BODY_MASS_KG:g} kg"
        )
    return Requirements(
        body_mass_kg=w,
        tau_a_req=float(required_torque(w)),
        omega_req=settings.omega_req,
        omega_n_req_hz=settings.omega_n_req_hz,
        tau_b_req=settings.tau_b_req,
    )


@dataclass(frozen=True)
class ConstraintValues:
    """Left-hand sides of Eq. 1 (plus the objective) at each design point."""

    gap_radius_m: FloatArray
    gear_ratio: FloatArray
    mass_kg: FloatArray  # objective: motor mass, independent of n (§3.3.2)
    tau_a_max: FloatArray  # N·m
    omega_max: FloatArray  # rad/s
    omega_n_hz: FloatArray
    tau_b: FloatArray  # N·m, the chosen backdrive metric

    def margins(self, req: Requirements) -> dict[str, FloatArray]:
        return {
            "torque": self.tau_a_max / req.tau_a_req - 1.0,
            "speed": self.omega_max / req.omega_req - 1.0,
            "bandwidth": self.omega_n_hz / req.omega_n_req_hz - 1.0,
            "backdrive": 1.0 - self.tau_b / req.tau_b_req,
        }


def backdrive_torque(
    settings: DesignSettings,
    gap_radius_m: ArrayLike,
    gear_ratio: ArrayLike,
    metric: BackdriveMetric | None = None,
) -> FloatArray:
    """Unpowered backdrive torque (Eq. 9) under the knee trajectory, steady state [N·m]."""
    r, n = np.broadcast_arrays(np.asarray(gap_radius_m, float), np.asarray(gear_ratio, float))
    m = scale_motor(settings.motor, r)
    harmonics = backdrive_harmonics(
        m, n, settings.stiffness, settings.trajectory, settings.backdrive_model
    )
    if (metric or settings.backdrive_metric) == "rms":
        return backdrive_rms(harmonics)
    return backdrive_peak(harmonics, settings.peak_samples)


def evaluate(
    settings: DesignSettings, gap_radius_m: ArrayLike, gear_ratio: ArrayLike
) -> ConstraintValues:
    """All constraint values at the broadcast of ``gap_radius_m`` and ``gear_ratio``."""
    r, n = np.broadcast_arrays(np.asarray(gap_radius_m, float), np.asarray(gear_ratio, float))
    if np.any(~np.isfinite(n)) or np.any(n <= 0):
        raise ConfigError("gear ratio must be finite and > 0")
    m = scale_motor(settings.motor, r)
    return ConstraintValues(
        gap_radius_m=r,
        gear_ratio=n,
        mass_kg=np.asarray(m.mass_kg),
        tau_a_max=stall_torque(m, n, limit=settings.torque_limit),
        omega_max=dc_output_speed(m, n),
        omega_n_hz=natural_frequency(m, n, settings.controller_gain, settings.stiffness)
        / (2.0 * math.pi),
        tau_b=backdrive_torque(settings, r, n),
    )


def torque_per_gear_ratio(settings: DesignSettings, gap_radius_m: ArrayLike) -> FloatArray:
    """τ_a,max / n: the stall torque is exactly linear in n (Table 4: τ_a,max ∝ n)."""
    m = scale_motor(settings.motor, gap_radius_m)
    return stall_torque(m, 1.0, limit=settings.torque_limit)
