"""Sagittal gait kinematics as smooth periodic functions of the gait phase.

Everything here is pure: functions of a phase (in cycles), a speed and a body height, plus
second-order "jets" ``(x, dx/dt, d2x/dt2)`` so that angular velocities and accelerations are
exact analytic derivatives, never finite differences. The same code evaluates Python floats
(streaming, one sample at a time) and numpy arrays (vectorised datasets): pass ``math`` or
``numpy`` as ``xp``.

Model (per leg, ψ = leg phase in cycles, 0 at heel strike):

    θ(t) = μ_stand + E(t)·[(μ_walk − μ_stand) + A(t)·F(ψ(t))]

- ``F`` is the zero-mean part of a 6-harmonic Fourier series fitted to the healthy-young
  recording (see ``THIGH_FOURIER`` / ``KNEE_FOURIER``); shank pitch = thigh − knee.
- ``A(t) = rom_scale(v(t))·α(t)``: speed-dependent range of motion times a seeded
  stride-to-stride amplitude factor α (the latter is supplied by the scenario timeline).
- ``E(t) ∈ [0, 1]`` is the walking envelope (0 = standing still), supplied by the timeline.

Hip (joint-centre) translation and pelvis pitch oscillate twice per stride, i.e. once per
step, so they are functions of the step clock ``s`` (integer at every heel strike of either
leg). See docs/frames.md for the conventions and the laws below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, TypeAlias

import numpy as np

from exolink.errors import ConfigError

Num: TypeAlias = Any  # a float or a numpy float array; every formula here works on both
Jet: TypeAlias = tuple[Any, Any, Any]  # (value, first time derivative, second time derivative)

G = 9.81
TWO_PI = 2.0 * math.pi

# --- Calibration: mean curves of /work/shared/data/gait-real/healthy_young.csv -------------
# Derived by ``fit_coefficients(".../healthy_young.csv")``: for each side, samples with a
# defined phase_lt/phase_rt are binned into 100 one-percent phase bins and averaged; the left
# and right bin means are averaged; a least-squares Fourier series with 6 harmonics is fitted
# at the bin centres (phase in cycles). Layout: (a0, a1, b1, a2, b2, ..., a6, b6) with
# x(φ) = a0 + Σ a_n cos(2πnφ) + b_n sin(2πnφ), in radians. Fit RMS residual: thigh 0.18°,
# knee 0.37°. Stance (heel strike to toe-off) in that recording is 60–61 % of the stride.
HARMONICS = 6
THIGH_FOURIER: tuple[float, ...] = (
    0.220124,
    0.367352,
    -0.164129,
    -0.072886,
    -0.055197,
    0.004627,
    0.017351,
    -0.010815,
    -0.002013,
    -0.002114,
    0.006430,
    0.002447,
    -0.003657,
)
KNEE_FOURIER: tuple[float, ...] = (
    0.324652,
    -0.043905,
    -0.533121,
    -0.272715,
    0.056259,
    -0.002731,
    0.067523,
    -0.022505,
    0.014087,
    -0.000267,
    0.019813,
    0.007049,
    0.001421,
)
# Stride time of the calibration recording (README stride statistics, both sides).
REFERENCE_STRIDE_TIME_S = 1.127
# The source does not give the walker's height or speed; we assume an adult of 1.75 m and
# infer the speed by inverting the cadence law below (→ 0.964 m/s).
REFERENCE_HEIGHT_M = 1.75

# --- Anthropometry (Winter, Biomechanics and Motor Control of Human Movement, fig. 4.1) -----
THIGH_PER_HEIGHT = 0.245
SHANK_PER_HEIGHT = 0.246
HIP_HEIGHT_PER_HEIGHT = 0.530  # greater trochanter height: the pendulum length for Froude

# --- Speed → cadence law -------------------------------------------------------------------
# Adult (H = 1.75 m) stride frequency f = 0.55 + 0.35·v [Hz, v in m/s], carried to other body
# sizes by dynamic similarity (equal Froude number v/√(g·l) ⇒ equal f·√(l/g)):
#     f = 0.55·√(l_ref/l) + 0.35·v·(l_ref/l),   l = 0.530·H.
CADENCE_INTERCEPT_HZ = 0.55
CADENCE_SLOPE_HZ_PER_MPS = 0.35

# --- Speed → range-of-motion law -----------------------------------------------------------
# The dynamic (zero-mean) part of each joint curve is scaled by
#     s(v̂) = s_max − (s_max − s_0)·exp(−v̂ / v̂_c),   v̂ = v / √(g·l) (Froude speed),
# which rises with speed and saturates; v̂_c is chosen so that s(v̂_ref) = 1 at the speed of
# the calibration recording. s_0/s_max are hand-set to follow the published trend (hip ROM
# grows strongly with speed, knee ROM mildly; e.g. Lelas et al., Gait Posture 2003), not fitted.
THIGH_ROM_LIMITS = (0.55, 1.5)
KNEE_ROM_LIMITS = (0.70, 1.2)

# --- Hip translation and pelvis pitch (once per step) -------------------------------------
# Hip vertical excursion amplitude A_y = l·(0.008 + 0.035·v̂) (≈ ±2.2 cm for an adult at
# 1.3 m/s), lowest in double support (10 % of a step after heel strike), highest in mid-stance.
# Forward velocity v·(1 + 0.06·cos(...)) peaks when the hip is lowest (pendular exchange).
HIP_VERTICAL_BASE = 0.008
HIP_VERTICAL_PER_FROUDE = 0.035
HIP_FORWARD_FLUCTUATION = 0.06
HIP_LOW_POINT_STEP_FRACTION = 0.10
# Pelvis pitch about +Z (positive = posterior tilt): 2° more anterior while walking than while
# standing, ±1.5° oscillation, most anterior at 20 % of a step (Perry & Burnfield, Gait
# Analysis, pelvic tilt ROM ≈ 3–4°, biphasic).
PELVIS_WALK_OFFSET_RAD = math.radians(-2.0)
PELVIS_AMPLITUDE_RAD = math.radians(1.5)
PELVIS_ANTERIOR_STEP_FRACTION = 0.20

# Standing posture (E = 0): thigh slightly flexed, knee nearly straight.
THIGH_STAND_RAD = math.radians(2.0)
KNEE_STAND_RAD = math.radians(3.0)


# --- Jets -----------------------------------------------------------------------------------
def jet_const(x: Num) -> Jet:
    return (x, 0.0, 0.0)


def jet_add(a: Jet, b: Jet) -> Jet:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def jet_sub(a: Jet, b: Jet) -> Jet:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def jet_scale(a: Jet, k: Num) -> Jet:
    return (a[0] * k, a[1] * k, a[2] * k)


def jet_mul(a: Jet, b: Jet) -> Jet:
    a0, a1, a2 = a
    b0, b1, b2 = b
    return (a0 * b0, a1 * b0 + a0 * b1, a2 * b0 + 2.0 * a1 * b1 + a0 * b2)


def jet_chain(f: Num, df: Num, ddf: Num, x: Jet) -> Jet:
    """Jet of f(x(t)) from f, f', f'' evaluated at x(t)."""
    return (f, df * x[1], ddf * x[1] * x[1] + df * x[2])


def cos_jet(x: Jet, offset: float, xp: ModuleType) -> Jet:
    """Jet of cos(2π(x − offset)), x in cycles."""
    arg = TWO_PI * (x[0] - offset)
    c = xp.cos(arg)
    s = xp.sin(arg)
    return jet_chain(c, -TWO_PI * s, -TWO_PI * TWO_PI * c, x)


def smoothstep5(u: Num) -> tuple[Num, Num, Num]:
    """Quintic smoothstep S(u) = 6u⁵ − 15u⁴ + 10u³ and its derivatives (u not clipped).

    S(0) = 0, S(1) = 1 exactly, with S' = S'' = 0 at both ends, so ramps built from it keep
    velocity and acceleration continuous.
    """
    u2 = u * u
    s = u2 * u * (10.0 + u * (-15.0 + 6.0 * u))
    ds = 30.0 * u2 * (1.0 - u) * (1.0 - u)
    dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
    return s, ds, dds


# --- Fourier series -----------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class FourierCurve:
    """Zero-mean part of a Fourier series, with per-harmonic factors precomputed for speed."""

    terms: tuple[tuple[float, float, float, float, float], ...]  # (a, b, ωa, ωb, ω²)

    @classmethod
    def from_coefficients(cls, coeffs: tuple[float, ...], scale: float = 1.0) -> FourierCurve:
        if len(coeffs) % 2 != 1:
            raise ConfigError(f"Fourier layout is (a0, a1, b1, ...); got {len(coeffs)} values")
        terms = []
        for n in range(1, (len(coeffs) - 1) // 2 + 1):
            a = scale * coeffs[2 * n - 1]
            b = scale * coeffs[2 * n]
            w = TWO_PI * n
            terms.append((a, b, w * a, w * b, w * w))
        return cls(tuple(terms))

    def plus(self, other: FourierCurve) -> FourierCurve:
        n = max(len(self.terms), len(other.terms))
        pad = (0.0, 0.0, 0.0, 0.0, 0.0)
        out = []
        for i in range(n):
            x = self.terms[i] if i < len(self.terms) else pad
            y = other.terms[i] if i < len(other.terms) else pad
            w2 = (TWO_PI * (i + 1)) ** 2
            out.append((x[0] + y[0], x[1] + y[1], x[2] + y[2], x[3] + y[3], w2))
        return FourierCurve(tuple(out))


@dataclass(frozen=True, slots=True)
class CurvePair:
    """Two curves' terms interleaved per harmonic (zero-padded), for one shared loop."""

    terms: tuple[tuple[float, ...], ...]  # (a, b, ωa, ωb, ω², a', b', ωa', ωb', ω²')

    @classmethod
    def of(cls, first: FourierCurve, second: FourierCurve) -> CurvePair:
        n = max(len(first.terms), len(second.terms))
        pad = (0.0, 0.0, 0.0, 0.0, 0.0)
        return cls(
            tuple(
                (first.terms[i] if i < len(first.terms) else pad)
                + (second.terms[i] if i < len(second.terms) else pad)
                for i in range(n)
            )
        )


def eval_curve_pair(pair: CurvePair, phase: Num, xp: ModuleType) -> tuple[Jet, Jet]:
    """(F, dF/dφ, d²F/dφ²) of both curves at phase φ (cycles), sharing the harmonics.

    cos(nx), sin(nx) come from the angle-addition recursion: arithmetic only, so the same
    code serves floats and arrays. This is the hot loop of the streaming source.
    """
    arg = TWO_PI * phase
    c1 = xp.cos(arg)
    s1 = xp.sin(arg)
    cn, sn = c1, s1
    f1 = df1 = ddf1 = f2 = df2 = ddf2 = 0.0
    for a, b, wa, wb, w2, a_, b_, wa_, wb_, w2_ in pair.terms:
        t = a * cn + b * sn
        f1 = f1 + t
        df1 = df1 + (wb * cn - wa * sn)
        ddf1 = ddf1 - w2 * t
        t = a_ * cn + b_ * sn
        f2 = f2 + t
        df2 = df2 + (wb_ * cn - wa_ * sn)
        ddf2 = ddf2 - w2_ * t
        cn, sn = cn * c1 - sn * s1, sn * c1 + cn * s1
    return (f1, df1, ddf1), (f2, df2, ddf2)


def fit_coefficients(csv_path: str | Path, harmonics: int = HARMONICS) -> dict[str, tuple]:
    """Reproduce ``THIGH_FOURIER`` / ``KNEE_FOURIER`` from a gait-real CSV (radians).

    Not run at import; call it by hand when the calibration data changes.
    """
    data = np.genfromtxt(csv_path, delimiter=",", names=True)
    centres = (np.arange(100) + 0.5) / 100.0
    columns = [np.ones(100)]
    for n in range(1, harmonics + 1):
        columns += [np.cos(TWO_PI * n * centres), np.sin(TWO_PI * n * centres)]
    design = np.stack(columns, axis=1)
    out: dict[str, tuple] = {}
    for joint, pattern in (("thigh", "thigh_pitch_{}_deg"), ("knee", "knee_flexion_{}_deg")):
        means = []
        for side in ("lt", "rt"):
            phase = data[f"phase_{side}"]
            ok = ~np.isnan(phase)
            bins = np.floor(phase[ok]).astype(int)
            values = np.deg2rad(data[pattern.format(side)][ok])
            means.append(np.bincount(bins, values, 100) / np.bincount(bins, None, 100))
        coeffs, *_ = np.linalg.lstsq(design, np.mean(means, axis=0), rcond=None)
        out[joint] = tuple(round(float(c), 6) for c in coeffs)
    return out


# --- Body size and speed laws -------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class BodySegments:
    """Segment lengths from body height (Winter's proportions)."""

    height_m: float
    thigh_m: float
    shank_m: float
    leg_m: float  # hip joint height, the pendulum length used for Froude scaling

    @classmethod
    def from_height(cls, height_m: float) -> BodySegments:
        return cls(
            height_m=height_m,
            thigh_m=THIGH_PER_HEIGHT * height_m,
            shank_m=SHANK_PER_HEIGHT * height_m,
            leg_m=HIP_HEIGHT_PER_HEIGHT * height_m,
        )


_REFERENCE_LEG_M = HIP_HEIGHT_PER_HEIGHT * REFERENCE_HEIGHT_M


def stride_frequency_hz(speed_mps: float, height_m: float) -> float:
    """Stride frequency from walking speed and height (see the cadence law above)."""
    ratio = _REFERENCE_LEG_M / (HIP_HEIGHT_PER_HEIGHT * height_m)
    return CADENCE_INTERCEPT_HZ * math.sqrt(ratio) + CADENCE_SLOPE_HZ_PER_MPS * speed_mps * ratio


# Froude speed of the calibration recording, by inverting the adult cadence law.
REFERENCE_SPEED_MPS = (1.0 / REFERENCE_STRIDE_TIME_S - CADENCE_INTERCEPT_HZ) / (
    CADENCE_SLOPE_HZ_PER_MPS
)
REFERENCE_FROUDE_SPEED = REFERENCE_SPEED_MPS / math.sqrt(G * _REFERENCE_LEG_M)


@dataclass(frozen=True, slots=True)
class RomLaw:
    """s(v̂) = s_max − (s_max − s_0)·exp(−v̂/v̂_c), normalised to 1 at the calibration speed."""

    s0: float
    smax: float
    froude_scale: float = field(init=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.s0 < 1.0 < self.smax:
            raise ConfigError(f"ROM law needs 0 < s0 < 1 < smax, got {self.s0}, {self.smax}")
        scale = -REFERENCE_FROUDE_SPEED / math.log((self.smax - 1.0) / (self.smax - self.s0))
        object.__setattr__(self, "froude_scale", scale)

    def jet(self, speed: Jet, leg_m: float, xp: ModuleType) -> Jet:
        k = 1.0 / (math.sqrt(G * leg_m) * self.froude_scale)  # dv̂/dv / v̂_c
        e = xp.exp(-speed[0] * k)
        span = self.smax - self.s0
        return jet_chain(self.smax - span * e, span * k * e, -span * k * k * e, speed)


THIGH_ROM = RomLaw(*THIGH_ROM_LIMITS)
KNEE_ROM = RomLaw(*KNEE_ROM_LIMITS)


def hip_kinematics(
    clock: Jet, envelope: Jet, speed: Jet, leg_m: float, xp: ModuleType
) -> tuple[Jet, Jet]:
    """Jets of the hip joint centre's forward velocity and vertical position (m/s, m).

    The forward acceleration is element [1] of the first jet, the vertical one element [2] of
    the second. Both are scaled by the walking envelope, so the hip is still when standing.
    """
    wave = cos_jet(clock, HIP_LOW_POINT_STEP_FRACTION, xp)
    per_speed = HIP_VERTICAL_PER_FROUDE / math.sqrt(G * leg_m)
    amplitude = (
        leg_m * (HIP_VERTICAL_BASE + per_speed * speed[0]),
        leg_m * per_speed * speed[1],
        leg_m * per_speed * speed[2],
    )
    fluctuation = jet_add(jet_const(1.0), jet_scale(wave, HIP_FORWARD_FLUCTUATION))
    forward = jet_mul(jet_mul(envelope, speed), fluctuation)
    vertical = jet_scale(jet_mul(envelope, jet_mul(amplitude, wave)), -1.0)
    return forward, vertical


def pelvis_pitch(clock: Jet, envelope: Jet, rom: Jet, xp: ModuleType) -> Jet:
    """Pelvis pitch about +Z (rad); 0 when standing."""
    wave = cos_jet(clock, PELVIS_ANTERIOR_STEP_FRACTION, xp)
    dynamic = jet_scale(jet_mul(rom, wave), -PELVIS_AMPLITUDE_RAD)
    return jet_mul(envelope, jet_add(jet_const(PELVIS_WALK_OFFSET_RAD), dynamic))


# --- Gait patterns and parameters ---------------------------------------------------------
@dataclass(frozen=True, slots=True)
class GaitPattern:
    """How a gait differs from the calibrated healthy one."""

    name: str
    thigh_offset_rad: float = 0.0  # added to both the walking mean and the standing posture
    knee_offset_rad: float = 0.0
    thigh_scale: float = 1.0  # multiplies the dynamic part
    knee_scale: float = 1.0
    thigh_extra: tuple[float, ...] = ()  # additive Fourier terms (a0 ignored), e.g. CP waves
    stride_cv: float = 0.015  # coefficient of variation of the stride time
    amplitude_cv: float = 0.02  # coefficient of variation of the per-step amplitude factor
    cadence_factor: float = 1.0


PATTERNS: dict[str, GaitPattern] = {
    "normal": GaitPattern("normal"),
    # CP-like crouch gait (not calibrated on data): knee flexed ~20° more throughout with a
    # smaller (stiff-knee) swing, a more flexed thigh, irregular strides, and a 5th-harmonic
    # wave on the thigh that shows up as extra thigh-velocity oscillations.
    "crouch": GaitPattern(
        "crouch",
        thigh_offset_rad=math.radians(10.0),
        knee_offset_rad=math.radians(20.0),
        thigh_scale=0.85,
        knee_scale=0.6,
        thigh_extra=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.03, 0.04),
        stride_cv=0.05,
        amplitude_cv=0.06,
        cadence_factor=1.1,
    ),
}

SPEED_RANGE_MPS = (0.0, 2.5)
HEIGHT_RANGE_M = (0.8, 2.2)
MASS_RANGE_KG = (10.0, 150.0)


def _check_range(name: str, value: float, bounds: tuple[float, float]) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value)):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    if not bounds[0] <= value <= bounds[1]:
        raise ConfigError(f"{name}={value} outside [{bounds[0]}, {bounds[1]}]")


@dataclass(frozen=True, slots=True)
class GaitParams:
    """Who walks and how. ``speed_mps = 0`` starts standing."""

    speed_mps: float = 1.0
    height_m: float = 1.55
    mass_kg: float = 45.0
    pattern: str = "normal"

    def __post_init__(self) -> None:
        _check_range("speed_mps", self.speed_mps, SPEED_RANGE_MPS)
        _check_range("height_m", self.height_m, HEIGHT_RANGE_M)
        _check_range("mass_kg", self.mass_kg, MASS_RANGE_KG)
        if self.pattern not in PATTERNS:
            raise ConfigError(f"unknown gait pattern {self.pattern!r}; known: {sorted(PATTERNS)}")


@dataclass(frozen=True, slots=True)
class JointShape:
    """One joint's curve for a given pattern: means, standing posture and dynamic part."""

    walk_mean: float
    stand: float
    dynamic: FourierCurve
    rom: RomLaw


@dataclass(frozen=True, slots=True)
class GaitShape:
    thigh: JointShape
    knee: JointShape
    pair: CurvePair = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pair", CurvePair.of(self.thigh.dynamic, self.knee.dynamic))

    @classmethod
    def for_pattern(cls, pattern: GaitPattern) -> GaitShape:
        thigh_dyn = FourierCurve.from_coefficients(THIGH_FOURIER, pattern.thigh_scale)
        if pattern.thigh_extra:
            thigh_dyn = thigh_dyn.plus(FourierCurve.from_coefficients(pattern.thigh_extra))
        return cls(
            thigh=JointShape(
                walk_mean=THIGH_FOURIER[0] + pattern.thigh_offset_rad,
                stand=THIGH_STAND_RAD + pattern.thigh_offset_rad,
                dynamic=thigh_dyn,
                rom=THIGH_ROM,
            ),
            knee=JointShape(
                walk_mean=KNEE_FOURIER[0] + pattern.knee_offset_rad,
                stand=KNEE_STAND_RAD + pattern.knee_offset_rad,
                dynamic=FourierCurve.from_coefficients(KNEE_FOURIER, pattern.knee_scale),
                rom=KNEE_ROM,
            ),
        )


def joint_angle(shape: JointShape, curve: Jet, amplitude: Jet, envelope: Jet) -> Jet:
    """θ = μ_stand + E·[(μ_walk − μ_stand) + A·F] as a jet (``curve`` is F already in time)."""
    p0, p1, p2 = jet_mul(amplitude, curve)
    e0, e1, e2 = envelope
    m0 = p0 + (shape.walk_mean - shape.stand)
    return (shape.stand + e0 * m0, e1 * m0 + e0 * p1, e2 * m0 + 2.0 * e1 * p1 + e0 * p2)


def phase_curves(shape: GaitShape, phase: Jet, xp: ModuleType) -> tuple[Jet, Jet]:
    """Thigh and knee dynamic curves F(ψ(t)) as time jets, given the leg-phase jet (cycles)."""
    thigh, knee = eval_curve_pair(shape.pair, phase[0], xp)
    return jet_chain(*thigh, phase), jet_chain(*knee, phase)
