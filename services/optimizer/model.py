"""The paper's actuator model (Zhang et al. 2023, Eq. 2–9, Table 3) as pure, vectorised numpy.

Every function broadcasts over its array arguments, so one call evaluates a whole
(r_g, n) grid. Nothing here knows about requirements or optimisation; see
``constraints.py`` and ``solver.py``.

Table 3 is used exactly as printed even where it is not SI-consistent: an ideal motor
has k_b = k_t in SI units, but the table gives k_b·k_t = 0.00928 while k_t² = 0.0538,
and k_t·I_max = 1.62 N·m is not the quoted 3.33 N·m peak motor torque. We keep the
numbers rather than "fix" them, because the paper's results were computed from them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exolink.errors import ConfigError

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

TABLE3_GAP_RADIUS_M = 0.039
NOMINAL_GEAR_RATIO = 9.0


# --------------------------------------------------------------------------- Eq. 2


def peak_knee_moment(body_mass_kg: ArrayLike) -> FloatArray:
    """Eq. 2 fit of the peak knee extension moment [N·m] against body mass W [kg]."""
    w = np.asarray(body_mass_kg, dtype=float)
    return -0.0025 * w**2 + 0.8277 * w - 5.9366


def required_torque(body_mass_kg: ArrayLike) -> FloatArray:
    """τ_a,req = 0.3·M_knee,max·2: 30 % of the peak moment with a safety factor of 2."""
    return 0.3 * peak_knee_moment(body_mass_kg) * 2.0


# --------------------------------------------------------------------------- Table 3


@dataclass(frozen=True)
class MotorParams:
    """A reference motor at one gap radius; the scaling laws carry it to any other r_g."""

    gap_radius_m: float
    J_m: float  # rotor inertia, kg·m²
    b_m: float  # rotor viscous damping, N·m·s/rad
    k_t: float  # torque constant, N·m/A
    k_b: float  # back-EMF constant, V·s/rad
    R: float  # terminal resistance, Ω
    L: float  # terminal inductance, H
    V_max: float  # supply voltage, V
    I_max: float  # current limit, A
    tau_m_nominal: float  # nominal (continuous) motor torque, N·m
    tau_m_max: float  # peak motor torque, N·m
    mass_kg: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"motor parameter {f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"motor parameter {f.name} must be finite, got {value}")
            lowest_ok = 0.0 if f.name in ("b_m", "L") else None
            if (lowest_ok is None and value <= 0) or (lowest_ok is not None and value < 0):
                raise ConfigError(f"motor parameter {f.name} must be positive, got {value}")
        if self.tau_m_max < self.tau_m_nominal:
            raise ConfigError("tau_m_max must not be below tau_m_nominal")


#: Table 3, "our optimized motor" (r_g = 0.039 m).
TABLE3_MOTOR = MotorParams(
    gap_radius_m=TABLE3_GAP_RADIUS_M,
    J_m=8.05e-6,
    b_m=0.01,
    k_t=0.232,
    k_b=0.04,
    R=0.94,
    L=7.3e-4,
    V_max=48.0,
    I_max=7.0,
    tau_m_nominal=1.22,
    tau_m_max=3.33,
    mass_kg=0.566,
)


@dataclass(frozen=True)
class ScaledMotor:
    """Table-3 parameters at one or many gap radii (each field broadcasts like ``gap_radius_m``)."""

    gap_radius_m: FloatArray
    J_m: FloatArray
    b_m: FloatArray
    k_t: FloatArray
    k_b: FloatArray
    R: FloatArray
    L: FloatArray
    V_max: FloatArray
    I_max: FloatArray
    tau_m_nominal: FloatArray
    tau_m_max: FloatArray
    mass_kg: FloatArray


def scale_motor(reference: MotorParams, gap_radius_m: ArrayLike) -> ScaledMotor:
    """Table 3's scaling laws: ∝ r_g (mass, k_t, I_max), r_g³ (J_m), 1/r_g (k_b, R, L), r_g²
    (τ_m, τ_m,max); b_m and V_max do not scale."""
    r = np.asarray(gap_radius_m, dtype=float)
    if np.any(~np.isfinite(r)) or np.any(r <= 0):
        raise ConfigError("gap radius must be finite and > 0")
    s = r / reference.gap_radius_m
    ones = np.ones_like(s)
    return ScaledMotor(
        gap_radius_m=r,
        J_m=reference.J_m * s**3,
        b_m=reference.b_m * ones,
        k_t=reference.k_t * s,
        k_b=reference.k_b / s,
        R=reference.R / s,
        L=reference.L / s,
        V_max=reference.V_max * ones,
        I_max=reference.I_max * s,
        tau_m_nominal=reference.tau_m_nominal * s**2,
        tau_m_max=reference.tau_m_max * s**2,
        mass_kg=reference.mass_kg * s,
    )


def motor_at(reference: MotorParams, gap_radius_m: float) -> MotorParams:
    """The scaled motor as a validated scalar record (what an actuator file holds)."""
    m = scale_motor(reference, gap_radius_m)
    return replace(reference, **{f.name: float(getattr(m, f.name)) for f in fields(MotorParams)})


# --------------------------------------------------------------------------- Eq. 6–9


def electrical_damping(m: ScaledMotor) -> FloatArray:
    """R·b_m + k_b·k_t: the velocity term of Eq. 6, 7 and 9 (multiplied by R)."""
    return m.R * m.b_m + m.k_b * m.k_t


def stall_torque(m: ScaledMotor, gear_ratio: ArrayLike, *, limit: str = "tau_m_max") -> FloatArray:
    """Peak output torque with the output held (Fig. 4C), V = V_max.

    At stall there is no back-EMF, so the winding current is V_max/R unless a limit
    saturates first. ``limit="tau_m_max"`` caps the motor torque at Table 3's peak
    torque τ_m,max (this reproduces the paper's quoted 9 × 3.33 ≈ 30 N·m actuator peak);
    ``limit="current"`` caps the current at I_max instead (k_t·I_max·9 = 14.6 N·m).
    """
    n = np.asarray(gear_ratio, dtype=float)
    voltage_limited = m.k_t * m.V_max / m.R
    if limit == "tau_m_max":
        motor_torque = np.minimum(m.tau_m_max, voltage_limited)
    elif limit == "current":
        motor_torque = np.minimum(m.k_t * m.I_max, voltage_limited)
    else:
        raise ConfigError(f"unknown torque limit {limit!r}; use 'tau_m_max' or 'current'")
    return n * motor_torque


def dc_output_speed(
    m: ScaledMotor, gear_ratio: ArrayLike, voltage: ArrayLike | None = None
) -> FloatArray:
    """Eq. 7 at s = 0: free output speed ω = V·k_t / (n·(R·b_m + k_b·k_t)) [rad/s]."""
    v = m.V_max if voltage is None else np.asarray(voltage, dtype=float)
    return v * m.k_t / (np.asarray(gear_ratio, dtype=float) * electrical_damping(m))


def torque_loop_coefficients(
    m: ScaledMotor, gear_ratio: ArrayLike, controller_gain: float, k_c: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Eq. 6 with k_p·k_i read as K·k_t, for V = K·(τ_r − τ_a), θ_h = 0, L = 0, b_c = 0.

    Returns (numerator, a2, a1, a0) of  n·k_t·k_c·K / (a2 s² + a1 s + a0).
    """
    n = np.asarray(gear_ratio, dtype=float)
    numerator = n * m.k_t * k_c * controller_gain
    a2 = n**2 * m.R * m.J_m
    a1 = n**2 * electrical_damping(m)
    a0 = k_c * (m.R + controller_gain * m.k_t * n)
    return numerator, a2, a1, a0


def natural_frequency(
    m: ScaledMotor, gear_ratio: ArrayLike, controller_gain: float, k_c: float
) -> FloatArray:
    """Eq. 8, Ω_n = √(k_c(R + K·k_t·n) / (n²·R·J_m)) [rad/s]."""
    _, a2, _, a0 = torque_loop_coefficients(m, gear_ratio, controller_gain, k_c)
    return np.sqrt(a0 / a2)


def calibrate_stiffness(
    reference: MotorParams, gear_ratio: float, controller_gain: float, natural_frequency_hz: float
) -> float:
    """The k_c that puts Eq. 8's Ω_n of (reference motor, gear_ratio) at the given frequency."""
    if natural_frequency_hz <= 0 or gear_ratio <= 0:
        raise ConfigError("calibration frequency and gear ratio must be > 0")
    m = reference
    omega = 2.0 * math.pi * natural_frequency_hz
    return omega**2 * gear_ratio**2 * m.R * m.J_m / (m.R + controller_gain * m.k_t * gear_ratio)


BackdriveModel = Literal["paper", "emulator"]


def backdrive_gain(
    m: ScaledMotor,
    gear_ratio: ArrayLike,
    k_c: float,
    angular_frequency: ArrayLike,
    model: BackdriveModel = "paper",
) -> ComplexArray:
    """Eq. 9, τ_b/θ_h at s = jω, unpowered.

    ``paper``: V = 0, the terminals shorted through R, as Eq. 9 is written:
    −k_c·X / (X + R·k_c) with X = n²·s·(J_m·R·s + R·b_m + k_b·k_t), the reflected rotor
    impedance in series with the wearable stiffness. ``emulator``: the winding open
    (I ≡ 0), as the emulator's unpowered driver and the paper's power-off measurement:
    the back-EMF drives no current, so the k_b·k_t term goes.
    """
    n = np.asarray(gear_ratio, dtype=float)
    s = 1j * np.asarray(angular_frequency, dtype=float)
    damping = electrical_damping(m) if model == "paper" else m.R * m.b_m
    x = n**2 * s * (m.J_m * m.R * s + damping)
    return -k_c * x / (x + m.R * k_c)


def motor_from_profile(parameters: Mapping[str, float]) -> MotorParams:
    """An actuator profile's motor (exolink/actuator_profiles) as the optimizer's reference."""
    p = parameters
    return MotorParams(
        gap_radius_m=p["gap_radius_m"],
        J_m=p["j_m"],
        b_m=p["b_m"],
        k_t=p["k_t"],
        k_b=p["k_b"],
        R=p["r_ohm"],
        L=p["l_h"],
        V_max=p["v_max"],
        I_max=p["i_max_a"],
        tau_m_nominal=p["tau_m_nominal_nm"],
        tau_m_max=p["tau_m_max_nm"],
        mass_kg=p["motor_mass_kg"],
    )


# --------------------------------------------------------------------------- knee input


@dataclass(frozen=True)
class KneeTrajectory:
    """A periodic knee flexion angle θ_h(t) = mean + Σ a_h·cos(2π·h·f·t + φ_h) [rad]."""

    frequency_hz: float
    mean_rad: float
    amplitudes_rad: tuple[float, ...]
    phases_rad: tuple[float, ...]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frequency_hz) and self.frequency_hz > 0):
            raise ConfigError(f"knee trajectory frequency must be > 0, got {self.frequency_hz}")
        if len(self.amplitudes_rad) != len(self.phases_rad) or not self.amplitudes_rad:
            raise ConfigError("knee trajectory needs one phase per amplitude, at least one")
        if any(a < 0 or not math.isfinite(a) for a in self.amplitudes_rad):
            raise ConfigError("knee trajectory amplitudes must be finite and >= 0")

    @property
    def harmonics(self) -> FloatArray:
        return np.arange(1, len(self.amplitudes_rad) + 1, dtype=float)

    @property
    def angular_frequencies(self) -> FloatArray:
        return 2.0 * math.pi * self.frequency_hz * self.harmonics

    def angle(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=float)[..., None]
        terms = np.asarray(self.amplitudes_rad) * np.cos(
            self.angular_frequencies * t + np.asarray(self.phases_rad)
        )
        return self.mean_rad + terms.sum(axis=-1)

    def velocity(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=float)[..., None]
        w = self.angular_frequencies
        terms = -np.asarray(self.amplitudes_rad) * w * np.sin(w * t + np.asarray(self.phases_rad))
        return terms.sum(axis=-1)

    def at_frequency(self, frequency_hz: float) -> KneeTrajectory:
        """The same shape played at another cadence."""
        return replace(self, frequency_hz=frequency_hz)

    @classmethod
    def from_cycle(
        cls, angles_rad: ArrayLike, frequency_hz: float = 1.0, harmonics: int = 6
    ) -> KneeTrajectory:
        """Fit one evenly sampled cycle (endpoint excluded) with its first Fourier harmonics."""
        y = np.asarray(angles_rad, dtype=float)
        if y.ndim != 1 or y.size < 2 * harmonics + 1 or not np.all(np.isfinite(y)):
            raise ConfigError(f"need a finite 1-D cycle of at least {2 * harmonics + 1} samples")
        spectrum = np.fft.rfft(y) / y.size
        coeffs = spectrum[1 : harmonics + 1]
        return cls(
            frequency_hz=frequency_hz,
            mean_rad=float(spectrum[0].real),
            amplitudes_rad=tuple(float(a) for a in 2.0 * np.abs(coeffs)),
            phases_rad=tuple(float(p) for p in np.angle(coeffs)),
        )


#: Normative knee flexion: the mean of the 291 complete strides in
#: shared/data/gait-real (NONAN GaitPrint; both legs of three healthy adults), time-
#: normalised to heel strike → heel strike, fitted with 6 harmonics (residual 0.2° RMS)
#: and played at 1 Hz. Range −1° … 62°: ~11° loading-response flexion at 15 %, ~61°
#: swing peak at 70 %, peak velocity 7.5 rad/s. The paper does not give its trajectory.
NORMATIVE_KNEE_FLEXION = KneeTrajectory(
    frequency_hz=1.0,
    mean_rad=0.33367,
    amplitudes_rad=(0.40986, 0.30792, 0.07005, 0.01916, 0.01822, 0.0084),
    phases_rad=(1.679, -2.6739, -1.3582, -2.3289, -1.0543, 0.29),
)


def backdrive_harmonics(
    m: ScaledMotor,
    gear_ratio: ArrayLike,
    k_c: float,
    trajectory: KneeTrajectory,
    model: BackdriveModel = "paper",
) -> ComplexArray:
    """Steady-state complex amplitude of τ_b for each harmonic: shape (..., harmonics).

    The constant part of θ_h produces no torque (Eq. 9 has a zero at s = 0).
    """

    def expand(a: ArrayLike) -> FloatArray:
        return np.asarray(a, dtype=float)[..., None]

    scaled = ScaledMotor(**{f.name: expand(getattr(m, f.name)) for f in fields(ScaledMotor)})
    gain = backdrive_gain(scaled, expand(gear_ratio), k_c, trajectory.angular_frequencies, model)
    return (
        gain
        * np.asarray(trajectory.amplitudes_rad)
        * np.exp(1j * np.asarray(trajectory.phases_rad))
    )


def backdrive_rms(harmonics: ComplexArray) -> FloatArray:
    """RMS over one cycle of Σ Re(c_h e^{jhωt}): √(Σ|c_h|²/2) (Parseval)."""
    return np.sqrt(0.5 * np.sum(np.abs(harmonics) ** 2, axis=-1))


def backdrive_peak(harmonics: ComplexArray, samples: int = 256, chunk: int = 8192) -> FloatArray:
    """max_t |Σ Re(c_h e^{jhωt})| over one cycle, sampled at ``samples`` points.

    Works through the design points in chunks so a large grid never materialises its
    full (points × samples) time series at once.
    """
    phase = 2.0 * math.pi * np.arange(samples) / samples
    h = np.arange(1, harmonics.shape[-1] + 1)
    cos_basis = np.cos(np.outer(h, phase))  # (harmonics, samples)
    sin_basis = np.sin(np.outer(h, phase))
    flat = harmonics.reshape(-1, harmonics.shape[-1])
    peak = np.empty(flat.shape[0])
    for start in range(0, flat.shape[0], chunk):
        block = flat[start : start + chunk]
        # Re(c·e^{jθ}) = Re(c)·cos θ − Im(c)·sin θ, in real arithmetic.
        signal = block.real @ cos_basis - block.imag @ sin_basis
        peak[start : start + chunk] = np.max(np.abs(signal), axis=-1)
    return peak.reshape(harmonics.shape[:-1])
