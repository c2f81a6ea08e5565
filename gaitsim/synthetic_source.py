"""A seeded, clock-free synthetic gait + IMU source for both legs and the pelvis.

``SyntheticGaitSource.step()`` returns sample k at ``t_s = k / rate_hz``; nothing here reads
a clock or sleeps, so the node decides when to call it. ``step_many(n)`` and ``generate()``
produce exactly the same samples as repeated ``step()`` calls (same plan, same noise stream),
as arrays, for fast dataset generation.

Ground truth per leg (``LegTruth``):

- ``phase_pct``: 0 at that leg's heel strike, linear in time to its next heel strike, from
  the actual (seeded, varied) stride times; NaN while standing.
- ``walking``: False from the heel strike after which the limb comes to rest until its first
  heel strike after the restart (see gaitsim/scenario_timeline.py for the exact
  stop semantics). A stop of ``duration_s`` therefore shows as ``walking=False`` for about
  ``duration_s`` + one stride: the last step decelerates (≤ 0.5 s) and the first step after
  standing re-accelerates before the first true heel strike.
- ``heel_strike``: True on the first sample at or after a heel strike of a walking stride
  (both the one that ends walking and the first after a restart).
- ``stride_index``: the leg's stride counter on the step clock; walking samples with equal
  ``stride_index`` belong to one stride. It keeps counting through stops.

At t = 0 walking is already under way (left heel strike at t = 0) unless the initial speed is
0, in which case the walker stands until the first positive speed command.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from types import ModuleType

import numpy as np

from exolink.config import ExoConfig
from exolink.errors import ConfigError
from exolink.scenario import Scenario
from gaitsim.gait_model import (
    PATTERNS,
    BodySegments,
    GaitParams,
    GaitShape,
    Jet,
    Num,
    hip_kinematics,
    jet_mul,
    jet_scale,
    jet_sub,
    joint_angle,
    pelvis_pitch,
    phase_curves,
)
from gaitsim.imu_synthesis import (
    SENSORS,
    ImuErrorModel,
    ImuMounting,
    SensorErrors,
    SensorModel,
    draw_sensor_errors,
    sagittal_readings,
)
from gaitsim.scenario_timeline import (
    GaitCommand,
    GaitPlanner,
    Segment,
    alpha_jets,
    clock_jet,
    envelope_jet,
)

__all__ = [
    "SENSORS",
    "GaitCommand",
    "GaitParams",
    "GaitSample",
    "ImuErrorModel",
    "ImuMounting",
    "LegTruth",
    "SegmentImu",
    "SyntheticGaitSource",
    "generate",
]

SIDES = ("left", "right")
RATE_RANGE_HZ = (20.0, 10000.0)
NOISE_BLOCK = 1024  # noise is drawn in fixed blocks so step() and step_many() share one stream
_NO_STRIDE = -(10**9)


@dataclass(frozen=True, slots=True)
class SegmentImu:
    gyro: tuple[float, float, float]  # rad/s, sensor frame
    accel: tuple[float, float, float]  # m/s², specific force, sensor frame


@dataclass(frozen=True, slots=True)
class LegTruth:
    phase_pct: float  # NaN when standing
    knee_angle_rad: float  # flexion positive
    knee_velocity_rad_s: float
    thigh_angle_rad: float  # thigh pitch, knee forward of hip positive
    walking: bool
    stride_index: int
    heel_strike: bool


@dataclass(frozen=True, slots=True)
class GaitSample:
    index: int
    t_s: float
    imu: dict[tuple[str, str], SegmentImu]
    truth: dict[str, LegTruth]
    speed_mps: float  # mean forward speed of the body now (0 when standing)


class _SegmentArrays:
    """Segment fields gathered per sample, with the attribute names the formulas expect."""

    __slots__ = (
        "t0",
        "duration",
        "clock0",
        "r0",
        "r1",
        "k",
        "env0",
        "env1",
        "alpha0_left",
        "alpha0_right",
        "alpha1_left",
        "alpha1_right",
    )

    def __init__(self, segments: list[Segment], index: np.ndarray) -> None:
        for name in self.__slots__:
            column = np.array([getattr(s, name) for s in segments])
            setattr(self, name, column[index])


class SyntheticGaitSource:
    """Streaming synthetic source; see the module docstring for the truth definitions."""

    def __init__(
        self,
        params: GaitParams,
        rate_hz: float = 500.0,
        seed: int = 0,
        timeline: Sequence[GaitCommand] = (),
        *,
        imu_errors: ImuErrorModel | None = None,
        mounting: ImuMounting | None = None,
    ) -> None:
        if not isinstance(params, GaitParams):
            raise ConfigError(f"params must be GaitParams, got {type(params).__name__}")
        lo, hi = RATE_RANGE_HZ
        if not (math.isfinite(rate_hz) and lo <= rate_hz <= hi):
            raise ConfigError(f"rate_hz={rate_hz} outside [{lo}, {hi}]")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed must be a non-negative int, got {seed!r}")
        for cmd in timeline:
            if not isinstance(cmd, GaitCommand):
                raise ConfigError(f"timeline entries must be GaitCommand, got {cmd!r}")
        self.params = params
        self.rate_hz = float(rate_hz)
        self.seed = seed
        self.timeline = tuple(timeline)
        self.imu_errors = imu_errors if imu_errors is not None else ImuErrorModel()
        self.mounting = mounting if mounting is not None else ImuMounting()
        self.body = BodySegments.from_height(params.height_m)
        self._shape = GaitShape.for_pattern(PATTERNS[params.pattern])
        # Independent streams, so the plan, the fixed sensor errors and the noise never shift
        # each other when one of them changes.
        gait_ss, error_ss, noise_ss = np.random.SeedSequence(seed).spawn(3)
        self.planner = GaitPlanner(params, self.timeline, np.random.default_rng(gait_ss))
        error_rng = np.random.default_rng(error_ss)
        self.sensor_errors: dict[tuple[str, str], SensorErrors] = {
            key: draw_sensor_errors(self.imu_errors, error_rng) for key in SENSORS
        }
        self._sensors = [
            SensorModel(segment, self.sensor_errors[(side, segment)], self.imu_errors)
            for side, segment in SENSORS
        ]
        self._noise_rng = np.random.default_rng(noise_ss)
        self._noise_block = np.empty((0, 6 * len(SENSORS)))
        self._noise_rows: list[list[float]] = []
        self._noise_pos = 0
        self._k = 0
        # The stride each leg was in one sample before t = 0, for the heel-strike flag.
        self.planner.extend_until(0.0)
        before = [s for s in self.planner.segments if s.t0 <= -1.0 / self.rate_hz]
        self._prev_m = [_NO_STRIDE, _NO_STRIDE]
        if before:  # walking was under way before t = 0
            c = before[-1].clock0
            self._prev_m = [c - ((c - p) & 1) for p in (0, 1)]

    @property
    def index(self) -> int:
        """Index of the sample the next step() returns."""
        return self._k

    # --- shared kinematics ------------------------------------------------------------
    def _kinematics(
        self, seg: Segment | _SegmentArrays, t: Num, xp: ModuleType, vectorised: bool
    ) -> tuple[list[tuple[Jet, Jet, Jet]], list[tuple[Num, Num, Num]], Num, tuple | None]:
        """Per leg (thigh, knee, shank) jets, sagittal IMU readings, body speed, extras.

        One code path for floats (``math``) and arrays (``numpy``): that is what makes
        step() and step_many() produce the same samples.
        """
        clock = clock_jet(seg, t)
        env = envelope_jet(seg, t)
        speed = self.planner.speed.jet(t, vectorised)
        leg_m = self.body.leg_m
        thigh_rom = self._shape.thigh.rom.jet(speed, leg_m, xp)
        knee_rom = self._shape.knee.rom.jet(speed, leg_m, xp)
        alphas = alpha_jets(seg, clock)
        legs = []
        for parity, alpha in zip((0, 1), alphas, strict=True):
            phase = jet_scale((clock[0] - parity, clock[1], clock[2]), 0.5)
            f_thigh, f_knee = phase_curves(self._shape, phase, xp)
            thigh = joint_angle(self._shape.thigh, f_thigh, jet_mul(thigh_rom, alpha), env)
            knee = joint_angle(self._shape.knee, f_knee, jet_mul(knee_rom, alpha), env)
            legs.append((thigh, knee, jet_sub(thigh, knee)))
        forward, vertical = hip_kinematics(clock, env, speed, leg_m, xp)
        pelvis = pelvis_pitch(clock, env, thigh_rom, xp)
        readings = sagittal_readings(
            (forward[1], vertical[2]),
            pelvis,
            ((legs[0][0], legs[0][2]), (legs[1][0], legs[1][2])),
            self.body,
            self.mounting,
            xp,
        )
        extra = (forward[0], vertical[0], pelvis[0]) if vectorised else None
        return legs, readings, env[0] * speed[0], extra

    # --- noise stream -----------------------------------------------------------------
    def _refill(self) -> None:
        self._noise_block = self._noise_rng.standard_normal((NOISE_BLOCK, 6 * len(SENSORS)))
        self._noise_rows = self._noise_block.tolist()
        self._noise_pos = 0

    def _noise_row(self) -> list[float]:
        if self._noise_pos >= len(self._noise_rows):
            self._refill()
        row = self._noise_rows[self._noise_pos]
        self._noise_pos += 1
        return row

    def _noise_array(self, n: int) -> np.ndarray:
        parts = []
        while n > 0:
            if self._noise_pos >= len(self._noise_rows):
                self._refill()
            take = min(n, len(self._noise_rows) - self._noise_pos)
            parts.append(self._noise_block[self._noise_pos : self._noise_pos + take])
            self._noise_pos += take
            n -= take
        return np.concatenate(parts, axis=0)

    # --- streaming --------------------------------------------------------------------
    def step(self) -> GaitSample:
        """The next sample (index k, t_s = k / rate_hz)."""
        k = self._k
        t = k / self.rate_hz
        seg = self.planner.segment_at(t)
        legs, readings, speed, _ = self._kinematics(seg, t, math, False)
        row = self._noise_row() if self.imu_errors.has_noise else None
        imu = {}
        for i, key in enumerate(SENSORS):
            noise = None if row is None else row[6 * i : 6 * i + 6]
            omega, f_e, f_n = readings[i]
            imu[key] = SegmentImu(*self._sensors[i].measure(omega, f_e, f_n, noise))
        truth = {}
        for parity, side in enumerate(SIDES):
            phase, walking, stride_index, m = self.planner.leg_truth(seg, t, parity)
            heel_strike = m != self._prev_m[parity] and self.planner.heel_strike_is_real(m)
            self._prev_m[parity] = m
            thigh, knee, _ = legs[parity]
            truth[side] = LegTruth(
                phase, knee[0], knee[1], thigh[0], walking, stride_index, heel_strike
            )
        self._k = k + 1
        return GaitSample(k, t, imu, truth, speed)

    def step_many(self, n: int) -> dict[str, np.ndarray]:
        """The next n samples as arrays (identical to n step() calls). See ``generate``."""
        if n <= 0:
            raise ConfigError(f"step_many needs n >= 1, got {n}")
        index = np.arange(self._k, self._k + n)
        t = index / self.rate_hz
        planner = self.planner
        seg_idx = planner.segment_index(t)
        seg = _SegmentArrays(planner.segments, seg_idx)
        legs, readings, speed, (hip_vx, hip_y, pelvis) = self._kinematics(seg, t, np, True)
        noise = self._noise_array(n) if self.imu_errors.has_noise else None
        out: dict[str, np.ndarray] = {
            "index": index,
            "t_s": t,
            "speed_mps": speed,
            "hip_forward_velocity_mps": hip_vx,
            "hip_vertical_m": hip_y,
            "pelvis_angle_rad": pelvis,
        }
        for i, (side, segment) in enumerate(SENSORS):
            cols = None if noise is None else tuple(noise[:, 6 * i + j] for j in range(6))
            omega, f_e, f_n = readings[i]
            gyro, accel = self._sensors[i].measure(omega, f_e, f_n, cols)
            out[f"{side}_{segment}_gyro"] = _stack3(gyro, n)
            out[f"{side}_{segment}_accel"] = _stack3(accel, n)
        base, walking_tab, start_tab, end_tab, real_tab = planner.step_arrays()
        clock0 = seg.clock0.astype(np.int64)
        for parity, side in enumerate(SIDES):
            m = clock0 - ((clock0 - parity) & 1)
            i = m - base
            walking = walking_tab[i]
            with np.errstate(invalid="ignore"):
                phase = np.where(
                    walking, 100.0 * (t - start_tab[i]) / (end_tab[i] - start_tab[i]), np.nan
                )
            prev = np.concatenate(([self._prev_m[parity]], m[:-1]))
            thigh, knee, shank = legs[parity]
            out[f"{side}_phase_pct"] = phase
            out[f"{side}_walking"] = walking
            out[f"{side}_stride_index"] = (m + parity) // 2
            out[f"{side}_heel_strike"] = (m != prev) & real_tab[i]
            out[f"{side}_knee_angle_rad"] = knee[0]
            out[f"{side}_knee_velocity_rad_s"] = knee[1]
            out[f"{side}_thigh_angle_rad"] = thigh[0]
            out[f"{side}_thigh_velocity_rad_s"] = thigh[1]
            out[f"{side}_shank_angle_rad"] = shank[0]
            self._prev_m[parity] = int(m[-1])
        self._k += n
        return out

    def step_block(self, n: int) -> list[GaitSample]:
        """The next n samples as ``step()`` gives them, computed at once by ``step_many``
        (a quarter of the cost per sample; equal to step() to rounding)."""
        a = self.step_many(n)
        imu_rows = {
            key: (a[f"{key[0]}_{key[1]}_gyro"].tolist(), a[f"{key[0]}_{key[1]}_accel"].tolist())
            for key in SENSORS
        }
        # One column per LegTruth field, in its order (step_many names them alike).
        legs = {side: [a[f"{side}_{f.name}"].tolist() for f in fields(LegTruth)] for side in SIDES}
        index, t, speed = a["index"].tolist(), a["t_s"].tolist(), a["speed_mps"].tolist()
        return [
            GaitSample(
                index[j],
                t[j],
                {
                    key: SegmentImu(tuple(gyro[j]), tuple(accel[j]))
                    for key, (gyro, accel) in imu_rows.items()
                },
                {
                    side: LegTruth(c[0][j], c[1][j], c[2][j], c[3][j], c[4][j], c[5][j], c[6][j])
                    for side, c in legs.items()
                },
                speed[j],
            )
            for j in range(n)
        ]


def _stack3(v: tuple[Num, Num, Num], n: int) -> np.ndarray:
    return np.stack([np.broadcast_to(np.asarray(c, dtype=float), (n,)) for c in v], axis=1)


def generate(
    params: GaitParams,
    duration_s: float,
    rate_hz: float = 500.0,
    seed: int = 0,
    timeline: Sequence[GaitCommand] = (),
    *,
    imu_errors: ImuErrorModel | None = None,
    mounting: ImuMounting | None = None,
) -> dict[str, np.ndarray]:
    """``round(duration_s·rate_hz)`` samples from t = 0, vectorised; same as step() calls.

    Keys: ``index``, ``t_s``, ``speed_mps``, ``hip_forward_velocity_mps``, ``hip_vertical_m``
    (displacement from the standing height), ``pelvis_angle_rad``;
    ``{side}_{segment}_gyro`` / ``_accel`` (n, 3)
    for the five sensors; per side ``{side}_phase_pct``, ``_walking``, ``_stride_index``,
    ``_heel_strike``, ``_knee_angle_rad``, ``_knee_velocity_rad_s``, ``_thigh_angle_rad``,
    ``_thigh_velocity_rad_s``, ``_shank_angle_rad``.
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"duration_s must be finite and > 0, got {duration_s}")
    source = SyntheticGaitSource(
        params, rate_hz, seed, timeline, imu_errors=imu_errors, mounting=mounting
    )
    return source.step_many(max(1, round(duration_s * rate_hz)))


def scenario_gait(scenario: Scenario) -> tuple[GaitParams, list[GaitCommand]]:
    """The synthetic walker and command timeline a scenario describes."""
    gait = scenario.gait
    params = GaitParams(
        speed_mps=gait.speed_mps, height_m=gait.height_m, mass_kg=gait.mass_kg, pattern=gait.pattern
    )
    timeline = [
        GaitCommand(
            t_s=e.t,
            action=e.action,
            value=e.value,  # type: ignore[arg-type]
            duration_s=e.duration_s,
        )
        for e in scenario.gait_events()
    ]
    return params, timeline


def resolve_seed(config: ExoConfig, scenario: Scenario | None) -> int:
    """imu_bridge.seed if set, else the scenario's seed, else run.seed."""
    if config.imu_bridge.seed is not None:
        return config.imu_bridge.seed
    return scenario.seed if scenario is not None else config.run.seed


def reject_gait_events(name: str, scenario: Scenario | None) -> None:
    """A recorded or live walk cannot obey speed/stop commands: fail instead of ignoring."""
    if scenario is not None and scenario.gait_events():
        raise ConfigError(
            f"scenario {scenario.name!r} commands the gait (speed/stop events), which the "
            f"{name!r} IMU source cannot execute; use source 'synthetic'"
        )
