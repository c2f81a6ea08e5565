"""Replay a recorded walk (segment angles in a CSV) as a five-IMU gait stream.

The IMU signals that sensors on the recorded segments would have measured are
synthesised from the angles with the synthetic source's rigid-body model: each angle
column becomes a cubic spline whose analytic derivatives give gyro and tangential
acceleration (nothing is finite-differenced). The hip is timed from the thighs'
crossings, never from the labelled heel strikes, so an evaluated estimator is not
handed the event it is scored on. Ground truth comes from the file's phase or contact
columns. Output is the synthetic source's :class:`GaitSample`, or its arrays.
docs/gait.md, "CSV replay", gives each step, the ground truth and the column map.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import yaml
from scipy.interpolate import CubicSpline

from exolink.config import ExoConfig
from exolink.errors import ConfigError
from exolink.scenario import Scenario
from gaitsim.gait_model import (
    CADENCE_INTERCEPT_HZ,
    CADENCE_SLOPE_HZ_PER_MPS,
    REFERENCE_HEIGHT_M,
    SPEED_RANGE_MPS,
    BodySegments,
    Jet,
    hip_kinematics,
    jet_mul,
    smoothstep5,
)
from gaitsim.imu_synthesis import (
    SENSORS,
    ImuErrorModel,
    ImuMounting,
    SensorModel,
    draw_sensor_errors,
    sagittal_readings,
)
from gaitsim.synthetic_source import (
    RATE_RANGE_HZ,
    SIDES,
    GaitSample,
    LegTruth,
    SegmentImu,
    reject_gait_events,
    resolve_seed,
)

HipClock = Literal["thighs", "contacts", "still"]

# The synthetic walker's thighs cross this fraction of a step after each heel strike
# (0.353–0.354 at 0.5–2.0 m/s; tests/unit/test_csv_replay.py measures it on the model).
THIGH_CROSSING_STEP_FRACTION = 0.354
# A thigh crossing counts once the pitch difference has swung this far to the other side,
# so sensor noise while standing (thighs parallel) makes no steps.
THIGH_CROSSING_HYSTERESIS_RAD = math.radians(5.0)

# --- column maps --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LegColumns:
    """Columns of one leg. An angle column written ``-name`` is negated on reading."""

    thigh_pitch: str
    shank_pitch: str
    knee_flexion: str | None = None  # None: knee = thigh − shank
    contact: str | None = None  # heel contact flag/force; rising edge = heel strike
    phase: str | None = None  # percent, NaN outside complete strides


@dataclass(frozen=True, slots=True)
class ColumnMap:
    """Which CSV columns hold what. YAML form (all keys but the legs are optional)::

    time: time_s            # seconds, strictly increasing
    angle_unit: deg         # deg | rad
    contact_threshold: 500  # contact >= threshold means the heel is down
    pelvis_pitch: -lumbar_flexion_deg   # optional; "-" negates
    left:  {thigh_pitch: thigh_pitch_lt_deg, shank_pitch: shank_pitch_lt_deg,
            knee_flexion: knee_flexion_lt_deg, contact: contact_lt, phase: phase_lt}
    right: {thigh_pitch: thigh_pitch_rt_deg, shank_pitch: shank_pitch_rt_deg}
    """

    left: LegColumns
    right: LegColumns
    time: str = "time_s"
    pelvis_pitch: str | None = None
    angle_unit: Literal["deg", "rad"] = "deg"
    contact_threshold: float = 500.0

    def __post_init__(self) -> None:
        if self.angle_unit not in ("deg", "rad"):
            raise ConfigError(f"angle_unit must be 'deg' or 'rad', got {self.angle_unit!r}")
        if not math.isfinite(self.contact_threshold):
            raise ConfigError("contact_threshold must be finite")

    @classmethod
    def from_mapping(cls, tree: Mapping[str, Any]) -> ColumnMap:
        if not isinstance(tree, Mapping):
            raise ConfigError(f"a column map is a mapping, got {type(tree).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = set(tree) - known
        if unknown:
            raise ConfigError(f"unknown column-map keys {sorted(unknown)}; known: {sorted(known)}")
        values = dict(tree)
        leg_known = {f.name for f in fields(LegColumns)}
        for side in SIDES:
            leg = values.get(side)
            if not isinstance(leg, Mapping):
                raise ConfigError(f"column map needs a '{side}' mapping with thigh/shank pitch")
            bad = set(leg) - leg_known
            if bad:
                raise ConfigError(
                    f"unknown keys {sorted(bad)} in column map '{side}'; known: {sorted(leg_known)}"
                )
            try:
                values[side] = LegColumns(**leg)
            except TypeError as exc:
                raise ConfigError(f"column map '{side}': {exc}") from exc
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: str | Path) -> ColumnMap:
        try:
            tree = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"cannot read column map {path}: {exc}") from exc
        return cls.from_mapping(tree)

    @classmethod
    def coerce(cls, spec: ColumnMap | Mapping[str, Any] | str | Path | None) -> ColumnMap:
        """A map, a mapping, a YAML path, or None for the gait-real format."""
        if spec is None:
            return GAIT_REAL_COLUMNS
        if isinstance(spec, ColumnMap):
            return spec
        if isinstance(spec, Mapping):
            return cls.from_mapping(spec)
        return cls.from_yaml(spec)


# /work/shared/data/gait-real/*.csv (NONAN GaitPrint via nonanR).
GAIT_REAL_COLUMNS = ColumnMap(
    left=LegColumns(
        "thigh_pitch_lt_deg", "shank_pitch_lt_deg", "knee_flexion_lt_deg", "contact_lt", "phase_lt"
    ),
    right=LegColumns(
        "thigh_pitch_rt_deg", "shank_pitch_rt_deg", "knee_flexion_rt_deg", "contact_rt", "phase_rt"
    ),
    time="time_s",
    pelvis_pitch="-lumbar_flexion_deg",
    angle_unit="deg",
    contact_threshold=500.0,
)


# --- reading ------------------------------------------------------------------------------
class _Table:
    """A numeric CSV: header names → float columns (``nan`` allowed)."""

    def __init__(self, path: Path) -> None:
        try:
            with path.open() as fh:
                header = fh.readline()
        except OSError as exc:
            raise ConfigError(f"cannot read CSV {path}: {exc}") from exc
        self.path = path
        self.names = [h.strip() for h in header.strip().split(",")]
        try:
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        except ValueError as exc:
            raise ConfigError(f"CSV {path} is not numeric below its header: {exc}") from exc
        if data.shape[1] != len(self.names):
            raise ConfigError(f"CSV {path}: {data.shape[1]} columns but {len(self.names)} names")
        self.data = data

    def column(self, spec: str) -> np.ndarray:
        sign = -1.0 if spec.startswith("-") else 1.0
        name = spec[1:] if sign < 0 else spec
        if name not in self.names:
            raise ConfigError(f"CSV {self.path} has no column {name!r}; it has {self.names}")
        return sign * self.data[:, self.names.index(name)]


def _angle_spline(table: _Table, spec: str, t: np.ndarray, to_rad: float) -> CubicSpline:
    values = table.column(spec) * to_rad
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise ConfigError(
            f"CSV {table.path}: angle column {spec!r} is not finite at rows "
            f"{(bad[:5] + 2).tolist()} (1-based, header = row 1)"
        )
    return CubicSpline(t, values)


def _jet(spline: CubicSpline, t: np.ndarray) -> Jet:
    return (spline(t), spline(t, 1), spline(t, 2))


def rising_edges(t: np.ndarray, contact: np.ndarray, threshold: float) -> np.ndarray:
    """Times of the first samples at/above threshold after a sample below it."""
    down = contact >= threshold
    return t[1:][down[1:] & ~down[:-1]]


def _phase_wraps(t: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Heel-strike times implied by a phase column (wraps, and starts/ends of strides)."""
    defined = ~np.isnan(phase)
    prev_defined = np.concatenate(([False], defined[:-1]))
    prev = np.concatenate(([np.nan], phase[:-1]))
    with np.errstate(invalid="ignore"):
        wrap = defined & prev_defined & (phase < prev)
        start = defined & ~prev_defined & (phase < 1.0)
        end = ~defined & prev_defined & (prev >= 98.0)
    return t[wrap | start | end]


def _resample_phase(t_src: np.ndarray, phase: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    """Linear interpolation of the unwrapped phase between adjacent defined samples."""
    defined = ~np.isnan(phase)
    prev = np.concatenate(([np.nan], phase[:-1]))
    with np.errstate(invalid="ignore"):
        wrap = defined & np.concatenate(([False], defined[:-1])) & (phase < prev)
    cycles = np.cumsum(wrap) + phase / 100.0  # NaN where undefined
    # Output times within 1 ns of a recorded sample are that sample (t0 + k/rate rounds).
    tol = 1e-9
    j = np.clip(np.searchsorted(t_src, t_out + tol, side="right") - 1, 0, len(t_src) - 1)
    k = np.minimum(j + 1, len(t_src) - 1)
    exact = np.abs(t_out - t_src[j]) <= tol
    span = np.where(k > j, t_src[k] - t_src[j], 1.0)
    frac = np.where(exact, 0.0, (t_out - t_src[j]) / span)
    ok = defined[j] & (exact | (defined[k] & (k > j)))
    with np.errstate(invalid="ignore"):
        u = np.where(exact, cycles[j], cycles[j] + frac * (cycles[k] - cycles[j]))
    out = np.where(ok, 100.0 * np.mod(u, 1.0), np.nan)
    return np.minimum(out, np.nextafter(100.0, 0.0))


def _phase_from_strikes(strikes: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    i = np.searchsorted(strikes, t_out, side="right") - 1
    ok = (i >= 0) & (i < len(strikes) - 1)
    i = np.clip(i, 0, max(len(strikes) - 2, 0))
    if len(strikes) < 2:
        return np.full(len(t_out), np.nan)
    phase = 100.0 * (t_out - strikes[i]) / (strikes[i + 1] - strikes[i])
    return np.where(ok, np.minimum(phase, np.nextafter(100.0, 0.0)), np.nan)


def speed_from_stride_frequency(stride_hz: float, height_m: float) -> float:
    """Invert the synthetic model's cadence law (gait_model.stride_frequency_hz)."""
    ratio = REFERENCE_HEIGHT_M / height_m  # = l_ref / l
    v = (stride_hz - CADENCE_INTERCEPT_HZ * math.sqrt(ratio)) / (CADENCE_SLOPE_HZ_PER_MPS * ratio)
    return min(max(v, 0.1), SPEED_RANGE_MPS[1])


def thigh_crossings(
    t: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    hysteresis: float = THIGH_CROSSING_HYSTERESIS_RAD,
) -> np.ndarray:
    """Times where the thighs cross: ``(left − mean) − (right − mean)`` changes sign.

    A sign change counts only once the difference has gone ``hysteresis`` past zero; its
    time is the last zero crossing before that (linear between samples).
    """
    d = (left - np.mean(left)) - (right - np.mean(right))
    out: list[float] = []
    side = 0  # sign of the last confirmed excursion
    last_zero: float | None = None
    for i in range(1, len(d)):
        if (d[i - 1] < 0.0) != (d[i] < 0.0):
            last_zero = float(t[i - 1] - d[i - 1] * (t[i] - t[i - 1]) / (d[i] - d[i - 1]))
        if abs(d[i]) >= hysteresis:
            now = 1 if d[i] > 0 else -1
            if side != 0 and now != side and last_zero is not None:
                out.append(last_zero)
            side = now
    return np.asarray(out, dtype=np.float64)


def _hip_jets(
    knots: np.ndarray, t: np.ndarray, body: BodySegments, offset: float = 0.0
) -> tuple[Jet, Jet, np.ndarray]:
    """(forward velocity jet, vertical position jet, body speed) of the hip, see step 2.

    The step clock is ``k + offset`` at ``knots[k]``.
    """
    zero = np.zeros(len(t))
    if len(knots) < 3:
        return (zero, zero, zero), (zero, zero, zero), zero
    steps = CubicSpline(knots, np.arange(len(knots), dtype=float) + offset)
    inside = (t >= knots[0]) & (t <= knots[-1])
    tc = np.clip(t, knots[0], knots[-1])
    clock = (steps(tc), np.where(inside, steps(tc, 1), 0.0), np.where(inside, steps(tc, 2), 0.0))
    mean_step = (knots[-1] - knots[0]) / (len(knots) - 1)
    ramps = []
    for u, du in (
        ((t - knots[0]) / mean_step, 1.0 / mean_step),
        ((knots[-1] - t) / mean_step, -1.0 / mean_step),
    ):
        s, ds, dds = smoothstep5(np.clip(u, 0.0, 1.0))
        ramps.append((s, ds * du, dds * du * du))
    envelope = jet_mul(ramps[0], ramps[1])
    v = speed_from_stride_frequency(0.5 / mean_step, body.height_m)
    speed = (np.full(len(t), v), zero, zero)
    forward, vertical = hip_kinematics(clock, envelope, speed, body.leg_m, np)
    return forward, vertical, envelope[0] * v


# --- the source ---------------------------------------------------------------------------
class CsvReplaySource:
    """A recording resampled to ``rate_hz`` and turned into IMU samples (module docstring)."""

    self_paced = False

    def __init__(
        self,
        path: str | Path,
        columns: ColumnMap | Mapping[str, Any] | str | Path | None = None,
        rate_hz: float = 500.0,
        seed: int = 0,
        *,
        loop: bool = False,
        height_m: float = REFERENCE_HEIGHT_M,
        imu_errors: ImuErrorModel | None = None,
        mounting: ImuMounting | None = None,
        hip_clock: HipClock = "thighs",
    ) -> None:
        lo, hi = RATE_RANGE_HZ
        if hip_clock not in get_args(HipClock):
            raise ConfigError(f"hip_clock must be one of {get_args(HipClock)}, got {hip_clock!r}")
        self.hip_clock = hip_clock
        if not (math.isfinite(rate_hz) and lo <= rate_hz <= hi):
            raise ConfigError(f"rate_hz={rate_hz} outside [{lo}, {hi}]")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed must be a non-negative int, got {seed!r}")
        self.path = Path(path)
        self.columns = ColumnMap.coerce(columns)
        self.rate_hz = float(rate_hz)
        self.seed = seed
        self.loop = loop
        self.body = BodySegments.from_height(height_m)
        self.imu_errors = imu_errors if imu_errors is not None else ImuErrorModel()
        self.mounting = mounting if mounting is not None else ImuMounting()
        self._data = self._synthesise(_Table(self.path))
        self.n = len(self._data["t_s"])
        self._rows = self._sample_rows()
        self._strides_per_loop = {
            side: int(self._data[f"{side}_stride_index"][-1]) + 1 for side in SIDES
        }
        self._k = 0

    @classmethod
    def from_config(cls, config: ExoConfig, scenario: Scenario | None) -> CsvReplaySource:
        bridge = config.imu_bridge
        reject_gait_events("csv", scenario)
        if not bridge.csv_path:
            raise ConfigError("imu_bridge.csv_path is required for the 'csv' IMU source")
        return cls(
            bridge.csv_path,
            bridge.csv_columns,
            bridge.rate_hz,
            resolve_seed(config, scenario),
            loop=bridge.loop,
            height_m=bridge.height_m,
            hip_clock=bridge.csv_hip_clock,
        )

    @property
    def duration_s(self) -> float:
        """Length of one pass through the recording (n samples)."""
        return self.n / self.rate_hz

    # --- vectorised synthesis ---------------------------------------------------------
    def _synthesise(self, table: _Table) -> dict[str, np.ndarray]:
        cm = self.columns
        t_src = table.column(cm.time)
        if len(t_src) < 4 or not np.all(np.isfinite(t_src)) or np.any(np.diff(t_src) <= 0):
            raise ConfigError(
                f"CSV {table.path}: time column {cm.time!r} must be finite, "
                "strictly increasing and at least 4 samples long"
            )
        t0 = float(t_src[0])
        n = int(math.floor((t_src[-1] - t0) * self.rate_hz + 1e-9)) + 1
        index = np.arange(n)
        t_s = index / self.rate_hz
        t_file = t0 + t_s
        to_rad = math.pi / 180.0 if cm.angle_unit == "deg" else 1.0

        legs: list[tuple[Jet, Jet]] = []
        out: dict[str, np.ndarray] = {"index": index, "t_s": t_s}
        strikes_both = []
        for side in SIDES:
            leg: LegColumns = getattr(cm, side)
            thigh = _jet(_angle_spline(table, leg.thigh_pitch, t_src, to_rad), t_file)
            shank = _jet(_angle_spline(table, leg.shank_pitch, t_src, to_rad), t_file)
            if leg.knee_flexion is not None:
                knee = _jet(_angle_spline(table, leg.knee_flexion, t_src, to_rad), t_file)
            else:
                knee = tuple(a - b for a, b in zip(thigh, shank, strict=True))
            legs.append((thigh, shank))
            phase_src = table.column(leg.phase) if leg.phase is not None else None
            if leg.contact is not None:
                strikes = rising_edges(t_src, table.column(leg.contact), cm.contact_threshold)
            elif phase_src is not None:
                strikes = _phase_wraps(t_src, phase_src)
            else:
                strikes = np.empty(0)
            strikes_both.append(strikes)
            if phase_src is not None:
                phase = _resample_phase(t_src, phase_src, t_file)
            else:
                phase = _phase_from_strikes(strikes, t_file)
            flags = np.zeros(n, dtype=bool)
            first = np.searchsorted(t_file, strikes, side="left")
            flags[first[first < n]] = True
            out[f"{side}_phase_pct"] = phase
            out[f"{side}_walking"] = ~np.isnan(phase)
            out[f"{side}_stride_index"] = np.searchsorted(strikes, t_file, side="right") - 1
            out[f"{side}_heel_strike"] = flags
            out[f"{side}_knee_angle_rad"] = knee[0]
            out[f"{side}_knee_velocity_rad_s"] = knee[1]
            out[f"{side}_thigh_angle_rad"] = thigh[0]
            out[f"{side}_thigh_velocity_rad_s"] = thigh[1]
            out[f"{side}_shank_angle_rad"] = shank[0]

        if self.hip_clock == "thighs":
            crossings = thigh_crossings(
                t_src,
                table.column(cm.left.thigh_pitch) * to_rad,
                table.column(cm.right.thigh_pitch) * to_rad,
            )
            forward, vertical, speed = _hip_jets(
                crossings - t0, t_s, self.body, THIGH_CROSSING_STEP_FRACTION
            )
        elif self.hip_clock == "contacts":
            # sorted; a shared instant counts once
            strikes = np.unique(np.concatenate(strikes_both))
            forward, vertical, speed = _hip_jets(strikes - t0, t_s, self.body)
        else:
            forward, vertical, speed = _hip_jets(np.empty(0), t_s, self.body)
        if cm.pelvis_pitch is not None:
            pelvis = _jet(_angle_spline(table, cm.pelvis_pitch, t_src, to_rad), t_file)
        else:
            pelvis = (np.zeros(n), np.zeros(n), np.zeros(n))
        readings = sagittal_readings(
            (forward[1], vertical[2]), pelvis, (legs[0], legs[1]), self.body, self.mounting, np
        )
        error_ss, noise_ss = np.random.SeedSequence(self.seed).spawn(2)
        error_rng = np.random.default_rng(error_ss)
        noise = (
            np.random.default_rng(noise_ss).standard_normal((n, 6 * len(SENSORS)))
            if self.imu_errors.has_noise
            else None
        )
        for i, (side, segment) in enumerate(SENSORS):
            sensor = SensorModel(
                segment, draw_sensor_errors(self.imu_errors, error_rng), self.imu_errors
            )
            cols = None if noise is None else tuple(noise[:, 6 * i + j] for j in range(6))
            gyro, accel = sensor.measure(*readings[i], cols)
            out[f"{side}_{segment}_gyro"] = np.stack(np.broadcast_arrays(*gyro), axis=1)
            out[f"{side}_{segment}_accel"] = np.stack(np.broadcast_arrays(*accel), axis=1)
        out["speed_mps"] = speed
        out["hip_forward_velocity_mps"] = forward[0]
        out["hip_vertical_m"] = vertical[0]
        out["pelvis_angle_rad"] = pelvis[0]
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """One pass as ``generate()``-style arrays (copies; same keys as the synthetic)."""
        return {k: v.copy() for k, v in self._data.items()}

    # --- streaming --------------------------------------------------------------------
    def _sample_rows(self) -> dict[str, list]:
        d = self._data
        rows: dict[str, list] = {}
        for side, segment in SENSORS:
            gyro = [tuple(r) for r in d[f"{side}_{segment}_gyro"].tolist()]
            accel = [tuple(r) for r in d[f"{side}_{segment}_accel"].tolist()]
            rows[f"{side}/{segment}"] = [SegmentImu(g, a) for g, a in zip(gyro, accel, strict=True)]
        for name in ("speed_mps",) + tuple(
            f"{side}_{field}"
            for side in SIDES
            for field in (
                "phase_pct",
                "knee_angle_rad",
                "knee_velocity_rad_s",
                "thigh_angle_rad",
                "walking",
                "stride_index",
                "heel_strike",
            )
        ):
            rows[name] = d[name].tolist()
        return rows

    @property
    def index(self) -> int:
        return self._k

    def close(self) -> None:
        """The file was read whole when the source was made: nothing is held open."""

    def step(self) -> GaitSample | None:
        """Sample k at t_s = k / rate_hz; None after one pass unless ``loop``."""
        k = self._k
        passes, i = divmod(k, self.n)
        if passes and not self.loop:
            return None
        r = self._rows
        imu = {(side, segment): r[f"{side}/{segment}"][i] for side, segment in SENSORS}
        truth = {}
        for side in SIDES:
            stride = r[f"{side}_stride_index"][i]
            if passes:
                stride += passes * self._strides_per_loop[side]
            truth[side] = LegTruth(
                r[f"{side}_phase_pct"][i],
                r[f"{side}_knee_angle_rad"][i],
                r[f"{side}_knee_velocity_rad_s"][i],
                r[f"{side}_thigh_angle_rad"][i],
                r[f"{side}_walking"][i],
                stride,
                r[f"{side}_heel_strike"][i],
            )
        self._k = k + 1
        return GaitSample(k, k / self.rate_hz, imu, truth, r["speed_mps"][i])
