"""Actuator parameters: the paper's Table 3 motor, its scaling laws, and the wearable coupling.

Table 3 (r_g = 0.039 m) is used exactly as printed, even where it is not SI-consistent
(k_b·k_t ≠ k_t², and I_max·k_t·n = 14.6 N·m is below the quoted 30 N·m peak, which needs
τ_m,max/k_t = 14.4 A). The firmware clamps current at ``i_max_a``; a JSON actuator file can
raise it to emulate the 30 N·m peak.

Scaling with the gap radius r_g (Table 3): mass, k_t, I_max ∝ r_g; J_m ∝ r_g³;
k_b, R, L ∝ 1/r_g; τ_m, τ_m,max ∝ r_g²; b_m and V_max constant.

Wearable coupling (Eq. 5), not given in the paper, chosen here:

* ``b_c = 0``: the paper itself sets it to zero ("small in practice").
* ``k_c = 172 N·m/rad``: chosen so that the nominal actuator in torque mode (ideal current
  loop, t_ff only, human knee held still) has a −3 dB torque bandwidth of 40.4 Hz, next to
  the measured 40.3 Hz (40.2 Hz at 16 N·m). Under current control the plant is
  τ_a/τ_cmd = k_c / (n²J_m s² + n²b_m s + k_c): with Table 3's large b_m it is overdamped
  (ζ = 1.21, undamped structural frequency √(k_c/(n²J_m)) = 81.7 Hz), so the bandwidth is
  set by the k_c/(n²b_m) corner rather than by the resonance. The literal Eq. 8 with
  k_i = 0 (Ω_n = √(k_c/(n²J_m)) = 40 Hz) would give k_c ≈ 41 N·m/rad, whose torque-mode
  bandwidth is only 8.6 Hz, far from the measured 40 Hz, so we do not use it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from exolink.actuator_profile import ActuatorProfile, load_profile, read_parameter_file
from exolink.config import MotorEmulConfig
from exolink.errors import ConfigError

TABLE3_GAP_RADIUS_M = 0.039
DEFAULT_GEAR_RATIO = 9.0
DEFAULT_K_C_NM_PER_RAD = 172.0
DEFAULT_B_C_NMS_PER_RAD = 0.0


@dataclass(frozen=True)
class ActuatorParams:
    """Electromechanical parameters of one actuator plus its coupling to the wearer (SI)."""

    gap_radius_m: float
    gear_ratio: float  # n: θ_m = n·θ_2, τ_2 = n·τ_1
    j_m: float  # rotor inertia, kg·m²
    b_m: float  # rotor viscous damping, N·m·s/rad
    k_t: float  # torque constant, N·m/A
    k_b: float  # back-EMF constant, V·s/rad
    r_ohm: float  # terminal resistance
    l_h: float  # terminal inductance
    v_max: float  # supply voltage (bus), V
    i_max_a: float  # current limit the firmware enforces
    tau_m_nominal_nm: float
    tau_m_max_nm: float
    motor_mass_kg: float
    k_c: float  # human-exo transmission stiffness, N·m/rad (Eq. 5)
    b_c: float  # human-exo transmission damping, N·m·s/rad (Eq. 5)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"actuator parameter {f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"actuator parameter {f.name} must be finite, got {value}")
            if f.name in ("b_m", "k_c", "b_c"):
                if value < 0:
                    raise ConfigError(f"actuator parameter {f.name} must be >= 0, got {value}")
            elif value <= 0:
                raise ConfigError(f"actuator parameter {f.name} must be > 0, got {value}")
        if self.tau_m_max_nm < self.tau_m_nominal_nm:
            raise ConfigError("tau_m_max_nm must not be below tau_m_nominal_nm")

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_table3(
        cls,
        gap_radius_m: float = TABLE3_GAP_RADIUS_M,
        gear_ratio: float = DEFAULT_GEAR_RATIO,
        k_c: float = DEFAULT_K_C_NM_PER_RAD,
        b_c: float = DEFAULT_B_C_NMS_PER_RAD,
    ) -> ActuatorParams:
        """Table 3's motor (the ``table3`` profile) scaled to ``gap_radius_m`` with the
        paper's scaling laws."""
        return cls.from_profile(load_profile("table3"), gap_radius_m, gear_ratio).with_coupling(
            k_c, b_c
        )

    @classmethod
    def from_profile(
        cls,
        profile: ActuatorProfile,
        gap_radius_m: float | None = None,
        gear_ratio: float | None = None,
    ) -> ActuatorParams:
        """The profile's actuator, optionally scaled to another gap radius with Table 3's
        laws (relative to the profile's own r_g) and fitted with another gear ratio."""
        reference = cls(**profile.parameters)
        if gap_radius_m is None:
            scaled = reference
        else:
            if not (isinstance(gap_radius_m, int | float) and gap_radius_m > 0):
                raise ConfigError(f"gap radius must be > 0, got {gap_radius_m!r}")
            s = gap_radius_m / reference.gap_radius_m
            scaled = replace(
                reference,
                gap_radius_m=float(gap_radius_m),
                j_m=reference.j_m * s**3,
                k_t=reference.k_t * s,
                k_b=reference.k_b / s,
                r_ohm=reference.r_ohm / s,
                l_h=reference.l_h / s,
                i_max_a=reference.i_max_a * s,
                tau_m_nominal_nm=reference.tau_m_nominal_nm * s**2,
                tau_m_max_nm=reference.tau_m_max_nm * s**2,
                motor_mass_kg=reference.motor_mass_kg * s,
            )
        return scaled if gear_ratio is None else replace(scaled, gear_ratio=float(gear_ratio))

    def with_coupling(self, k_c: float | None = None, b_c: float | None = None) -> ActuatorParams:
        """A copy with the wearable coupling replaced (None keeps the current value)."""
        return replace(
            self,
            k_c=self.k_c if k_c is None else float(k_c),
            b_c=self.b_c if b_c is None else float(b_c),
        )

    @classmethod
    def from_json(cls, path: str | Path) -> ActuatorParams:
        return cls(**read_parameter_file(path))

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=2) + "\n")

    # ------------------------------------------------------------------ derived figures

    @property
    def output_inertia(self) -> float:
        """Rotor inertia reflected to the output, n²·J_m."""
        return self.gear_ratio**2 * self.j_m

    @property
    def output_damping(self) -> float:
        """Rotor damping reflected to the output, n²·b_m."""
        return self.gear_ratio**2 * self.b_m

    @property
    def torque_limit_nm(self) -> float:
        """Output torque at the firmware's current limit, k_t·n·I_max."""
        return self.k_t * self.gear_ratio * self.i_max_a

    @property
    def electrical_time_constant_s(self) -> float:
        return self.l_h / self.r_ohm


def torque_mode_gain(params: ActuatorParams, frequency_hz: float) -> float:
    """|τ_a/τ_cmd| at ``frequency_hz`` with an ideal current loop and the knee held still."""
    w = 2.0 * math.pi * frequency_hz
    m, c = params.output_inertia, params.output_damping + params.b_c
    numerator = complex(params.k_c, w * params.b_c)
    denominator = complex(params.k_c - m * w * w, c * w)
    return abs(numerator / denominator)


def torque_mode_bandwidth_hz(params: ActuatorParams) -> float:
    """−3 dB frequency of :func:`torque_mode_gain` (the emulator's torque-mode bandwidth)."""
    if params.k_c <= 0:
        raise ConfigError("torque bandwidth is undefined without transmission stiffness k_c")
    target = 1.0 / math.sqrt(2.0)
    lo, hi = 1e-3, 1e6
    if torque_mode_gain(params, hi) > target:
        raise ConfigError("torque-mode gain never drops 3 dB below 1 MHz")
    # The gain falls monotonically past any resonance peak once below -3 dB; bisect in log f.
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        if torque_mode_gain(params, mid) > target:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1 + 1e-12:
            break
    return math.sqrt(lo * hi)


def structural_natural_frequency_hz(params: ActuatorParams) -> float:
    """Undamped frequency of the reflected rotor on the coupling spring, √(k_c/(n²J_m))/2π."""
    return math.sqrt(params.k_c / params.output_inertia) / (2.0 * math.pi)


def structural_damping_ratio(params: ActuatorParams) -> float:
    """ζ of the same mode under current control: (n²b_m + b_c) / (2√(k_c·n²J_m))."""
    if params.k_c <= 0:
        raise ConfigError("damping ratio is undefined without transmission stiffness k_c")
    damping = params.output_damping + params.b_c
    return damping / (2.0 * math.sqrt(params.k_c * params.output_inertia))


def actuator_from_config(config: MotorEmulConfig) -> ActuatorParams:
    """The emulated actuator: the configured profile, or a bare parameter file in its
    place, then the coupling overrides."""
    return ActuatorParams(**config.actuator_parameters())
