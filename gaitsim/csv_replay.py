"""Replay a recorded walk (segment angles in a CSV) as a five-IMU gait stream.

The IMU signals that sensors on the recorded segments would have measured are
synthesised from the angles with the synthetic source's rigid-body model: each angle
column becomes a cubic spline whose analytic derivatives give gyro and tangential
acceleration (nothing is finite-differenced). The hip is timed from the thighs'
crossings, never from the labelled heel strikes, so an evaluated estimator is not
handed the event it is scored on. Ground truth comes from the file's phase or contact
columns. Output is the synthetic source's :class:`GaitSample`, or its arrays.

A recording may carry one leg only, or thigh angles only: a sensor whose segment has no
data is absent (missing from ``GaitSample.imu``; NaN readings and
``{side}_{segment}_present`` False in the arrays), never synthesised from zeros. The
input rate is read from the time column. docs/gait.md, "CSV replay", gives each step,
the accepted layout, the ground truth and the column map.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping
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

log = logging.getLogger("exo.csv_replay")

HipClock = Literal["thighs", "contacts", "still"]
# What a column named in the map but missing from the file (or all NaN) means.
MissingColumns = Literal["error", "absent"]

# The synthetic walker's thighs cross this fraction of a step after each heel strike
# (0.353–0.354 at 0.5–2.0 m/s; tests/unit/test_csv_replay.py measures it on the model).
THIGH_CROSSING_STEP_FRACTION = 0.354
# A thigh crossing counts once the pitch difference has swung this far to the other side,
# so sensor noise while standing (thighs parallel) makes no steps.
THIGH_CROSSING_HYSTERESIS_RAD = math.radians(5.0)
# NaN runs in an angle column no longer than this (between the finite samples around
# them) are bridged by the spline: a few lost samples of a 1 Hz gait signal are well
# within a cubic's reach. Over a longer gap the sensor reads as absent.
MAX_FILL_GAP_S = 0.05
FILL_GAP_SAMPLES = 2.5  # ... or this many input intervals, whichever is longer
# A time column whose intervals mostly differ from their median by more than this has no
# rate to speak of (the recording is not sampled on a clock).
RATE_TOLERANCE = 0.05
# Lags searched for the stride period of a lone thigh (a child's stride up to an adult's
# slow walk); a weaker autocorrelation peak than STRIDE_MIN_CORRELATION means no gait.
STRIDE_LAG_RANGE_S = (0.4, 3.0)
STRIDE_MIN_CORRELATION = 0.3

# --- column maps --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LegColumns:
    """Columns of one leg. An angle column written ``-name`` is negated on reading."""

    thigh_pitch: str
    shank_pitch: str | None  # None: the leg has no shank data (no shank sensor)
    knee_flexion: str | None = None  # None: knee = thigh − shank
    contact: str | None = None  # heel contact flag/force; rising edge = heel strike
    phase: str | None = None  # percent, NaN outside complete strides


@dataclass(frozen=True, slots=True)
class ColumnMap:
    """Which CSV columns hold what. YAML form (all keys but the legs are optional)::

    time: time_s            # seconds, strictly increasing
    angle_unit: deg         # deg | rad
    contact_threshold: 500  # contact >= threshold means the heel is down
    missing: error          # error | absent: a mapped column missing or all NaN
    pelvis_pitch: -lumbar_flexion_deg   # optional; "-" negates
    left:  {thigh_pitch: thigh_pitch_lt_deg, shank_pitch: shank_pitch_lt_deg,
            knee_flexion: knee_flexion_lt_deg, contact: contact_lt, phase: phase_lt}
    right: {thigh_pitch: thigh_pitch_rt_deg, shank_pitch: null}   # thigh only
    # right: null                     # a recording without that leg

    With ``missing: error`` (the default for a map you write) the map says exactly what
    the file holds: a named column must exist and its angles be finite. With ``absent``
    (the built-in gait-real map) a named column the file lacks, or holds only NaN in, is
    absent data, and NaN gaps inside an angle column are bridged or read as absent.
    """

    left: LegColumns | None
    right: LegColumns | None
    time: str = "time_s"
    pelvis_pitch: str | None = None
    angle_unit: Literal["deg", "rad"] = "deg"
    contact_threshold: float = 500.0
    missing: MissingColumns = "error"

    def __post_init__(self) -> None:
        if self.angle_unit not in ("deg", "rad"):
            raise ConfigError(f"angle_unit must be 'deg' or 'rad', got {self.angle_unit!r}")
        if not math.isfinite(self.contact_threshold):
            raise ConfigError("contact_threshold must be finite")
        if self.missing not in get_args(MissingColumns):
            raise ConfigError(
                f"missing must be one of {get_args(MissingColumns)}, got {self.missing!r}"
            )
        if self.left is None and self.right is None:
            raise ConfigError("a column map needs at least one leg")

    def leg(self, side: str) -> LegColumns | None:
        return self.left if side == "left" else self.right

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
            if side not in values:
                raise ConfigError(
                    f"column map needs a '{side}' mapping with thigh/shank pitch "
                    "(null for a recording without that leg)"
                )
            leg = values[side]
            if leg is None:
                continue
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
    missing="absent",
)


# --- reading ------------------------------------------------------------------------------
LAYOUT_HINT = (
    "the layout is time_s (seconds), thigh_pitch_<lt|rt>_deg for at least one leg, "
    "optionally shank_pitch_<lt|rt>_deg, knee_flexion_<lt|rt>_deg, contact_<lt|rt> (0/1000) "
    "and phase_<lt|rt> (%), absent columns or nan for what was not recorded "
    "(docs/gait.md, CSV replay)"
)


def _number(field: str) -> float:
    """A CSV field as a float; an empty field is a value that was not recorded."""
    return float(field) if field.strip() else math.nan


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
        except ValueError:
            # Empty fields (a spreadsheet's missing values) are NaN; anything else is still
            # an error. Parsed field by field only when the fast path failed.
            try:
                data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, converters=_number)
            except ValueError as exc:
                raise ConfigError(f"CSV {path} is not numeric below its header: {exc}") from exc
        if data.shape[1] != len(self.names):
            raise ConfigError(f"CSV {path}: {data.shape[1]} columns but {len(self.names)} names")
        self.data = data

    def has(self, spec: str) -> bool:
        return spec.removeprefix("-") in self.names

    def column(self, spec: str) -> np.ndarray:
        sign = -1.0 if spec.startswith("-") else 1.0
        name = spec[1:] if sign < 0 else spec
        if name not in self.names:
            raise ConfigError(
                f"CSV {self.path} has no column {name!r}; it has {self.names}; {LAYOUT_HINT}"
            )
        return sign * self.data[:, self.names.index(name)]

    def optional(self, spec: str | None, missing: MissingColumns) -> np.ndarray | None:
        """The column, or None when it is unmapped, or (``missing="absent"``) not in the
        file or NaN throughout."""
        if spec is None:
            return None
        if missing == "absent":
            if not self.has(spec):
                return None
            values = self.column(spec)
            return values if np.isfinite(values).any() else None
        return self.column(spec)


def source_rate_hz(path: Path, t: np.ndarray, name: str) -> float:
    """The input rate: 1 / the median interval of a strictly increasing time column."""
    if len(t) < 4 or not np.all(np.isfinite(t)):
        raise ConfigError(
            f"CSV {path}: time column {name!r} must be finite, "
            "strictly increasing and at least 4 samples long"
        )
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        raise ConfigError(
            f"CSV {path}: time column {name!r} must be strictly increasing; it is not at "
            f"rows {(bad[:5] + 3).tolist()} (1-based, header = row 1)"
        )
    median = float(np.median(dt))
    regular = np.mean(np.abs(dt - median) <= RATE_TOLERANCE * median)
    if regular < 0.5:
        raise ConfigError(
            f"CSV {path}: cannot resolve a sampling rate from {name!r}: only "
            f"{100 * regular:.0f} % of its intervals are within {100 * RATE_TOLERANCE:.0f} % "
            f"of the median {median:.6g} s"
        )
    rate = 1.0 / median
    lo, hi = RATE_RANGE_HZ
    if not lo <= rate <= hi:
        raise ConfigError(
            f"CSV {path}: time column {name!r} gives {rate:.6g} Hz, outside [{lo:g}, {hi:g}] Hz "
            "(is it in seconds?)"
        )
    return rate


@dataclass(frozen=True)
class _Angle:
    """One angle column: a spline through its finite samples, and where it has data."""

    spline: CubicSpline
    finite_t: np.ndarray  # times of the finite samples
    max_gap_s: float
    present: np.ndarray  # bool per output sample

    def jet(self, t: np.ndarray) -> Jet:
        return _jet(self.spline, t)

    def present_at(self, t: np.ndarray) -> np.ndarray:
        """Within the recorded span and not inside a gap longer than max_gap_s."""
        tf, tol = self.finite_t, 1e-9
        i = np.clip(np.searchsorted(tf, t + tol, side="right") - 1, 0, len(tf) - 1)
        gap = np.diff(tf, append=tf[-1]) > self.max_gap_s
        in_gap = gap[i] & (t > tf[i] + tol)
        return (t >= tf[0] - tol) & (t <= tf[-1] + tol) & ~in_gap


def _angle(
    table: _Table,
    spec: str | None,
    t: np.ndarray,
    t_out: np.ndarray,
    to_rad: float,
    missing: MissingColumns,
    max_gap_s: float,
) -> _Angle | None:
    """The column's spline and presence, or None when it has no data."""
    values = table.optional(spec, missing)
    if values is None:
        return None
    values = values * to_rad
    finite = np.isfinite(values)
    if missing == "error" and not finite.all():
        bad = np.flatnonzero(~finite)
        raise ConfigError(
            f"CSV {table.path}: angle column {spec!r} is not finite at rows "
            f"{(bad[:5] + 2).tolist()} (1-based, header = row 1)"
        )
    if finite.sum() < 4:  # too little for a cubic: no data
        return None
    tf = t[finite]
    spline = CubicSpline(tf, values[finite])
    angle = _Angle(spline, tf, max_gap_s, np.empty(0, dtype=bool))
    return dataclasses.replace(angle, present=angle.present_at(t_out))


def _jet(spline: CubicSpline, t: np.ndarray) -> Jet:
    return (spline(t), spline(t, 1), spline(t, 2))


def _masked(jet: Jet, present: np.ndarray) -> Jet:
    return tuple(np.where(present, a, np.nan) for a in jet)  # type: ignore[return-value]


def rising_edges(t: np.ndarray, contact: np.ndarray, threshold: float) -> np.ndarray:
    """Times of the first samples at/above threshold after a sample below it (a NaN
    sample is neither, so no edge is made up across a gap in the flags)."""
    down = contact >= threshold
    up = contact < threshold
    return t[1:][down[1:] & up[:-1]]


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


def stride_period_s(t: np.ndarray, angle: np.ndarray) -> float | None:
    """The stride period of one segment's pitch (uniform samples ``t``): the lag of the
    autocorrelation's highest peak in STRIDE_LAG_RANGE_S, None without a clear one."""
    x = angle - np.mean(angle)
    n = len(x)
    dt = float(t[1] - t[0])
    lo, hi = (round(s / dt) for s in STRIDE_LAG_RANGE_S)
    hi = min(hi, n // 2)
    if hi <= lo or not np.any(x):
        return None
    spectrum = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spectrum * np.conj(spectrum))[:n]
    acf /= acf[0]
    # unbiased: each lag averages over its own overlap, so a long lag is not penalised
    acf *= n / (n - np.arange(n))
    lag = lo + int(np.argmax(acf[lo:hi]))
    return lag * dt if acf[lag] >= STRIDE_MIN_CORRELATION else None


def lone_thigh_crossings(t: np.ndarray, angle: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Where the thighs would cross if the missing one moved as the recorded one half a
    stride later (a symmetric gait): :func:`thigh_crossings` of θ(t) against θ(t − T/2).

    For a periodic θ these crossings are T/2 apart, and for a symmetric walk they are
    the bilateral ones, so THIGH_CROSSING_STEP_FRACTION still places the heel strikes.
    """
    uniform = np.linspace(t[0], t[-1], len(t))
    period = stride_period_s(uniform, angle(uniform))
    if period is None:
        return np.empty(0)
    later = t[t >= t[0] + period / 2]
    return thigh_crossings(later, angle(later), angle(later - period / 2))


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


@dataclass(frozen=True, slots=True)
class LegData:
    """What a replayed leg carries: the segments with data, and where its truth is from."""

    segments: tuple[str, ...]  # of ("thigh", "shank")
    truth: Literal["phase", "contact"] | None  # None: replayable, but nothing to score


@dataclass(frozen=True)
class _Leg:
    thigh: _Angle | None
    shank: _Angle | None
    knee: _Angle | None
    strikes: np.ndarray
    phase: np.ndarray  # per output sample
    data: LegData


def _jet_or_zero(angle: _Angle | None, t: np.ndarray) -> tuple[Jet, np.ndarray]:
    """(jet, present); an angle without data is a still zero that is never present."""
    if angle is None:
        zero = np.zeros(len(t))
        return (zero, zero, zero), np.zeros(len(t), dtype=bool)
    return angle.jet(t), angle.present.copy()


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
        self.source_rate_hz = source_rate_hz(table.path, t_src, cm.time)
        max_gap_s = max(MAX_FILL_GAP_S, FILL_GAP_SAMPLES / self.source_rate_hz)
        t0 = float(t_src[0])
        n = int(math.floor((t_src[-1] - t0) * self.rate_hz + 1e-9)) + 1
        index = np.arange(n)
        t_s = index / self.rate_hz
        t_file = t0 + t_s
        to_rad = math.pi / 180.0 if cm.angle_unit == "deg" else 1.0

        def read(spec: str | None) -> _Angle | None:
            return _angle(table, spec, t_src, t_file, to_rad, cm.missing, max_gap_s)

        legs = {side: self._read_leg(table, cm.leg(side), read, t_src, t_file) for side in SIDES}
        if not any(leg.thigh is not None for leg in legs.values()):
            raise ConfigError(
                f"CSV {table.path}: nothing to replay: no leg has a thigh pitch column with "
                f"finite data (mapped: {[leg.thigh_pitch for leg in (cm.left, cm.right) if leg]}); "
                f"{LAYOUT_HINT}"
            )
        self.leg_data = {side: leg.data for side, leg in legs.items()}
        for side, leg in legs.items():
            if leg.thigh is not None and leg.data.truth is None:
                log.info(
                    "%s: %s leg has no phase or contact column: it is replayed but has no "
                    "ground truth, so it cannot be scored",
                    table.path,
                    side,
                )

        out: dict[str, np.ndarray] = {"index": index, "t_s": t_s}
        present: dict[tuple[str, str], np.ndarray] = {}
        jets: list[tuple[Jet, Jet]] = []
        for side in SIDES:
            leg = legs[side]
            thigh, thigh_ok = _jet_or_zero(leg.thigh, t_file)
            shank, shank_ok = _jet_or_zero(leg.shank, t_file)
            shank_ok &= thigh_ok  # the shank sensor rides on the knee the thigh moves
            present[(side, "thigh")], present[(side, "shank")] = thigh_ok, shank_ok
            jets.append((thigh, shank))
            if leg.knee is not None:
                knee = _masked(leg.knee.jet(t_file), leg.knee.present)
            else:
                knee = _masked(tuple(a - b for a, b in zip(thigh, shank, strict=True)), shank_ok)
            out[f"{side}_phase_pct"] = leg.phase
            out[f"{side}_walking"] = ~np.isnan(leg.phase)
            out[f"{side}_stride_index"] = np.searchsorted(leg.strikes, t_file, side="right") - 1
            flags = np.zeros(n, dtype=bool)
            first = np.searchsorted(t_file, leg.strikes, side="left")
            flags[first[first < n]] = True
            out[f"{side}_heel_strike"] = flags
            out[f"{side}_knee_angle_rad"] = knee[0]
            out[f"{side}_knee_velocity_rad_s"] = knee[1]
            out[f"{side}_thigh_angle_rad"] = np.where(thigh_ok, thigh[0], np.nan)
            out[f"{side}_thigh_velocity_rad_s"] = np.where(thigh_ok, thigh[1], np.nan)
            out[f"{side}_shank_angle_rad"] = np.where(shank_ok, shank[0], np.nan)

        forward, vertical, speed = self._hip(table, legs, t_src, t_s, to_rad)
        pelvis_angle = read(cm.pelvis_pitch)
        # Without a pelvis column the pelvis sensor still rides on the modelled hip, with
        # the pelvis pitch 0 (as before this replay knew absent data).
        pelvis, present[("center", "pelvis")] = _jet_or_zero(pelvis_angle, t_file)
        if pelvis_angle is None:
            present[("center", "pelvis")] = np.ones(n, dtype=bool)
        readings = sagittal_readings(
            (forward[1], vertical[2]), pelvis, (jets[0], jets[1]), self.body, self.mounting, np
        )
        error_ss, noise_ss = np.random.SeedSequence(self.seed).spawn(2)
        error_rng = np.random.default_rng(error_ss)
        noise = (
            np.random.default_rng(noise_ss).standard_normal((n, 6 * len(SENSORS)))
            if self.imu_errors.has_noise
            else None
        )
        for i, (side, segment) in enumerate(SENSORS):
            # drawn for every sensor, present or not, so a missing one shifts no other draw
            sensor = SensorModel(
                segment, draw_sensor_errors(self.imu_errors, error_rng), self.imu_errors
            )
            cols = None if noise is None else tuple(noise[:, 6 * i + j] for j in range(6))
            gyro, accel = sensor.measure(*readings[i], cols)
            mask = present[(side, segment)]
            gyro_a = np.stack(np.broadcast_arrays(*gyro), axis=1)
            accel_a = np.stack(np.broadcast_arrays(*accel), axis=1)
            if not mask.all():
                gyro_a[~mask] = np.nan
                accel_a[~mask] = np.nan
            out[f"{side}_{segment}_gyro"] = gyro_a
            out[f"{side}_{segment}_accel"] = accel_a
        out["speed_mps"] = speed
        out["hip_forward_velocity_mps"] = forward[0]
        out["hip_vertical_m"] = vertical[0]
        out["pelvis_angle_rad"] = np.where(present[("center", "pelvis")], pelvis[0], np.nan)
        for (side, segment), mask in present.items():
            out[f"{side}_{segment}_present"] = mask
        return out

    def _read_leg(
        self,
        table: _Table,
        leg: LegColumns | None,
        read: Callable[[str | None], _Angle | None],
        t_src: np.ndarray,
        t_file: np.ndarray,
    ) -> _Leg:
        """One leg's angles and truth; a leg without thigh data has no sensors at all."""
        if leg is None:
            no_truth = np.full(len(t_file), np.nan)
            return _Leg(None, None, None, np.empty(0), no_truth, LegData((), None))
        cm = self.columns
        thigh = read(leg.thigh_pitch)
        shank = read(leg.shank_pitch) if thigh is not None else None
        knee = read(leg.knee_flexion)
        phase_src = table.optional(leg.phase, cm.missing)
        contact = table.optional(leg.contact, cm.missing)
        if contact is not None:
            strikes = rising_edges(t_src, contact, cm.contact_threshold)
        elif phase_src is not None:
            strikes = _phase_wraps(t_src, phase_src)
        else:
            strikes = np.empty(0)
        if phase_src is not None:
            phase = _resample_phase(t_src, phase_src, t_file)
        else:
            phase = _phase_from_strikes(strikes, t_file)
        truth = "phase" if phase_src is not None else "contact" if contact is not None else None
        segments = tuple(
            name for name, angle in (("thigh", thigh), ("shank", shank)) if angle is not None
        )
        return _Leg(thigh, shank, knee, strikes, phase, LegData(segments, truth))

    def _hip(
        self,
        table: _Table,
        legs: Mapping[str, _Leg],
        t_src: np.ndarray,
        t_s: np.ndarray,
        to_rad: float,
    ) -> tuple[Jet, Jet, np.ndarray]:
        t0 = float(t_src[0])
        if self.hip_clock == "thighs":
            crossings = self._thigh_crossings(table, legs, t_src, to_rad)
            return _hip_jets(crossings - t0, t_s, self.body, THIGH_CROSSING_STEP_FRACTION)
        if self.hip_clock == "contacts":
            # sorted; a shared instant counts once
            strikes = np.unique(np.concatenate([leg.strikes for leg in legs.values()]))
            return _hip_jets(strikes - t0, t_s, self.body)
        return _hip_jets(np.empty(0), t_s, self.body)

    def _thigh_crossings(
        self, table: _Table, legs: Mapping[str, _Leg], t_src: np.ndarray, to_rad: float
    ) -> np.ndarray:
        """Both thighs: where they cross. One thigh: :func:`lone_thigh_crossings`.

        Crossings where a thigh has no data (outside its span, in a long gap) are dropped;
        short gaps are bridged by the spline as for the IMU signals.
        """
        thighs = [(legs[side].thigh, getattr(self.columns, side)) for side in SIDES]
        have = [(a, leg) for a, leg in thighs if a is not None]
        if len(have) == 2:
            values = []
            for angle, leg in have:
                raw = table.column(leg.thigh_pitch) * to_rad
                values.append(np.where(np.isfinite(raw), raw, angle.spline(t_src)))
            crossings = thigh_crossings(t_src, values[0], values[1])
        else:
            angle = have[0][0]
            span = (t_src >= angle.finite_t[0]) & (t_src <= angle.finite_t[-1])
            crossings = lone_thigh_crossings(t_src[span], angle.spline)
        keep = np.ones(len(crossings), dtype=bool)
        for angle, _ in have:
            keep &= angle.present_at(crossings)
        return crossings[keep]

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
            present = d[f"{side}_{segment}_present"].tolist()
            rows[f"{side}/{segment}"] = [
                SegmentImu(g, a) if ok else None
                for g, a, ok in zip(gyro, accel, present, strict=True)
            ]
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
        # a sensor without data at this instant is absent, as after a dropout fault
        imu = {
            key: reading for key in SENSORS if (reading := r[f"{key[0]}/{key[1]}"][i]) is not None
        }
        truth = {}
        for side in SIDES:
            stride = r[f"{side}_stride_index"][i]
            if passes:
                stride += passes * self._strides_per_loop[side]
            knee = r[f"{side}_knee_angle_rad"][i]
            knee_velocity = r[f"{side}_knee_velocity_rad_s"][i]
            thigh = r[f"{side}_thigh_angle_rad"][i]
            if not math.isfinite(knee + knee_velocity):
                # No knee in the file (a thigh-only leg): the stream carries a knee held
                # straight, which the emulator's wearer follows; the arrays keep NaN.
                knee = knee_velocity = 0.0
            truth[side] = LegTruth(
                r[f"{side}_phase_pct"][i],
                knee,
                knee_velocity,
                thigh if math.isfinite(thigh) else 0.0,
                r[f"{side}_walking"][i],
                stride,
                r[f"{side}_heel_strike"][i],
            )
        self._k = k + 1
        return GaitSample(k, k / self.rate_hz, imu, truth, r["speed_mps"][i])
