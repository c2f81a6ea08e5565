"""Model inputs: one leg's IMU samples → decimated, normalisable feature frames.

Both paths below produce the same numbers (tested): the vectorised one builds training
and evaluation sets from dataset arrays, the streaming one runs in the live estimator.

* **Sagittal channels.** Per segment the pitch rate and the specific force along the
  segment's anterior (e) and proximal (n) axes, in the frames of docs/frames.md (thigh:
  gyro z, accel x/y; shank: −gyro x, accel z/y). These are what a recording of thigh and
  shank pitch alone can supply (csv_replay), hence the minimal input set.
* **Pitch estimate.** A complementary filter per segment (as ``ThighAngleFilter``: a
  trapezoidal gyro integral blended with the accelerometer tilt, crossover
  ``cutoff_hz``). A causal model cannot integrate a gyro for ever without drift; the
  filter hands it a drift-free absolute pitch, which places the leg on its phase portrait.
* **Decimation.** The models run at ``rate_hz / decimation`` (100 Hz; 500 / 5, 200 / 2): rates
  and forces are averaged over the block (an anti-alias boxcar), the pitch is the value
  at the block's last sample. A 1-s stride is then 100 model steps, which keeps training
  sequences short; the estimator extrapolates the phase between model steps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from exolink.errors import ConfigError

# channel name → (segment, kind); kind "rate", "ae", "an" (sagittal) or "angle" (filter).
_SAGITTAL = ("rate", "ae", "an", "angle")
INPUT_SETS: dict[str, tuple[str, ...]] = {
    # The default and the only set the real recordings can supply: thigh + shank sagittal.
    "thigh_shank_sagittal": tuple(f"{seg}_{k}" for seg in ("thigh", "shank") for k in _SAGITTAL),
    # Thigh alone (the oscillator's sensor), for comparison.
    "thigh_sagittal": tuple(f"thigh_{k}" for k in _SAGITTAL),
    # Every axis of both IMUs plus the pitch estimates.
    "thigh_shank_full": tuple(
        [f"{seg}_{q}{ax}" for seg in ("thigh", "shank") for q in ("gyro", "accel") for ax in "xyz"]
        + [f"{seg}_angle" for seg in ("thigh", "shank")]
    ),
}


def segments_of(input_set: str) -> tuple[str, ...]:
    channels = channels_of(input_set)
    return tuple(seg for seg in ("thigh", "shank") if any(c.startswith(seg) for c in channels))


def channels_of(input_set: str) -> tuple[str, ...]:
    try:
        return INPUT_SETS[input_set]
    except KeyError:
        raise ConfigError(f"unknown input set {input_set!r}; known: {sorted(INPUT_SETS)}") from None


def sagittal(
    segment: str, gyro: Sequence[float] | np.ndarray, accel: Sequence[float] | np.ndarray
) -> tuple[float, float, float]:
    """(pitch rate, anterior force, proximal force) of one sample (docs/frames.md)."""
    if segment == "shank":
        return -float(gyro[0]), float(accel[2]), float(accel[1])
    return float(gyro[2]), float(accel[0]), float(accel[1])


def _sagittal_arrays(
    segment: str, gyro: np.ndarray, accel: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    g = gyro.astype(np.float64)
    a = accel.astype(np.float64)
    if segment == "shank":
        return -g[:, 0], a[:, 2], a[:, 1]
    return g[:, 2], a[:, 0], a[:, 1]


@dataclass(frozen=True)
class FeatureSpec:
    """Everything that fixes the feature frames; saved in the model card."""

    input_set: str = "thigh_shank_sagittal"
    rate_hz: float = 500.0
    decimation: int = 5
    cutoff_hz: float = 0.1

    def __post_init__(self) -> None:
        channels_of(self.input_set)
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ConfigError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.decimation < 1:
            raise ConfigError(f"decimation must be >= 1, got {self.decimation}")
        if not (math.isfinite(self.cutoff_hz) and self.cutoff_hz > 0):
            raise ConfigError(f"cutoff_hz must be > 0, got {self.cutoff_hz}")

    @property
    def channels(self) -> tuple[str, ...]:
        return channels_of(self.input_set)

    @property
    def segments(self) -> tuple[str, ...]:
        return segments_of(self.input_set)

    @property
    def model_rate_hz(self) -> float:
        return self.rate_hz / self.decimation

    def at_input_rate(self, rate_hz: float) -> FeatureSpec:
        """The same model inputs from IMUs at ``rate_hz``: the model's rate and the
        filter's crossover stay, the block average spans the same time. The IMU rate
        must be a whole multiple of the model's rate (100 Hz: 100, 200, 300 … Hz)."""
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"IMU rate must be > 0 Hz, got {rate_hz}")
        decimation = round(rate_hz / self.model_rate_hz)
        if decimation < 1 or abs(decimation * self.model_rate_hz - rate_hz) > 1e-6 * rate_hz:
            raise ConfigError(
                f"IMU rate {rate_hz:g} Hz is not a whole multiple of the phase model's "
                f"{self.model_rate_hz:g} Hz; set imu_bridge.rate_hz to one "
                f"(e.g. {2 * self.model_rate_hz:g} or {5 * self.model_rate_hz:g})"
            )
        return replace(self, rate_hz=float(rate_hz), decimation=decimation)

    @property
    def filter_weight(self) -> float:
        """Accelerometer weight per sample of the complementary filter."""
        tau_s = 1.0 / (2.0 * math.pi * self.cutoff_hz)
        return 1.0 - math.exp(-1.0 / (self.rate_hz * tau_s))

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> FeatureSpec:
        return cls(
            input_set=str(d["input_set"]),
            rate_hz=float(d["rate_hz"]),  # type: ignore[arg-type]
            decimation=int(d["decimation"]),
            cutoff_hz=float(d["cutoff_hz"]),
        )  # type: ignore[call-overload]

    def to_dict(self) -> dict[str, object]:
        return {
            "input_set": self.input_set,
            "rate_hz": self.rate_hz,
            "decimation": self.decimation,
            "cutoff_hz": self.cutoff_hz,
        }


def complementary_pitch(
    rate: np.ndarray, ae: np.ndarray, an: np.ndarray, weight: float, dt_s: float
) -> np.ndarray:
    """Vectorised complementary filter; equals :class:`StreamingPitch` sample by sample.

    y_k = (1 − w)·(y_{k−1} + dt·(g_{k−1} + g_k)/2) + w·tilt_k, y_0 = tilt_0: linear, so an
    IIR filter (angles stay far from ±π here, so the streaming wrap never acts).
    """
    tilt = np.arctan2(ae, an)
    x = np.empty_like(tilt)
    x[0] = 0.0
    x[1:] = (1.0 - weight) * 0.5 * dt_s * (rate[:-1] + rate[1:]) + weight * tilt[1:]
    from scipy.signal import lfilter  # offline only: the live path never imports scipy

    y, _ = lfilter([1.0], [1.0, -(1.0 - weight)], x[1:], zi=[(1.0 - weight) * tilt[0]])
    return np.concatenate([tilt[:1], y])


class StreamingPitch:
    """The same filter, one sample at a time."""

    def __init__(self, weight: float, dt_s: float) -> None:
        self._w = weight
        self._dt = dt_s
        self._angle: float | None = None
        self._last_rate = 0.0

    def update(self, rate: float, ae: float, an: float) -> float:
        tilt = math.atan2(ae, an)
        if self._angle is None:
            self._angle = tilt
        else:
            predicted = self._angle + 0.5 * self._dt * (self._last_rate + rate)
            self._angle = (1.0 - self._w) * predicted + self._w * tilt
        self._last_rate = rate
        return self._angle


def leg_features(arrays: Mapping[str, np.ndarray], side: str, spec: FeatureSpec) -> np.ndarray:
    """Feature frames of one leg, shape (n // decimation, channels), float64.

    Frame j covers input samples [j·d, (j+1)·d); its time is that of sample (j+1)·d − 1.
    """
    n = len(arrays["t_s"])
    dt_s = 1.0 / spec.rate_hz
    per_sample: dict[str, np.ndarray] = {}
    for seg in spec.segments:
        gyro = np.asarray(arrays[f"{side}_{seg}_gyro"])
        accel = np.asarray(arrays[f"{side}_{seg}_accel"])
        rate, ae, an = _sagittal_arrays(seg, gyro, accel)
        per_sample[f"{seg}_rate"], per_sample[f"{seg}_ae"], per_sample[f"{seg}_an"] = rate, ae, an
        per_sample[f"{seg}_angle"] = complementary_pitch(rate, ae, an, spec.filter_weight, dt_s)
        for q, arr in (("gyro", gyro), ("accel", accel)):
            for i, ax in enumerate("xyz"):
                per_sample[f"{seg}_{q}{ax}"] = arr[:, i].astype(np.float64)
    d = spec.decimation
    m = n // d
    columns = []
    for ch in spec.channels:
        x = per_sample[ch][: m * d].reshape(m, d)
        columns.append(x[:, -1] if ch.endswith("_angle") else x.mean(axis=1))
    return np.stack(columns, axis=1)


def frame_sample_index(n_samples: int, spec: FeatureSpec) -> np.ndarray:
    """Input-sample index at which each feature frame is complete."""
    d = spec.decimation
    return np.arange(n_samples // d) * d + d - 1


class StreamingFeatures:
    """Live counterpart of :func:`leg_features`: fold in complete frames, get a feature row
    every ``decimation`` frames."""

    def __init__(self, spec: FeatureSpec) -> None:
        self.spec = spec
        dt_s = 1.0 / spec.rate_hz
        # Per-sample work is the live path's cost: the segments, key names and the
        # channel order are resolved once, not per sample.
        self._segments = spec.segments
        self._pitch = {seg: StreamingPitch(spec.filter_weight, dt_s) for seg in self._segments}
        self._channels = spec.channels
        self._count = 0
        self._angle_idx = [i for i, ch in enumerate(self._channels) if ch.endswith("_angle")]
        self._raw_axes = any(ch[-1] in "xyz" for ch in self._channels)
        self._keys = {
            seg: (f"{seg}_rate", f"{seg}_ae", f"{seg}_an", f"{seg}_angle") for seg in spec.segments
        }
        self._raw_keys = {
            seg: [(q, i, f"{seg}_{q}{ax}") for q in ("gyro", "accel") for i, ax in enumerate("xyz")]
            for seg in spec.segments
        }
        self._acc = [0.0] * len(self._channels)

    def update(
        self, frame: Mapping[str, tuple[Sequence[float], Sequence[float]]]
    ) -> np.ndarray | None:
        """``frame``: segment → (gyro, accel) of one instant. Returns a row at block ends."""
        values: dict[str, float] = {}
        for seg in self._segments:
            gyro, accel = frame[seg]
            rate, ae, an = sagittal(seg, gyro, accel)
            k_rate, k_ae, k_an, k_angle = self._keys[seg]
            values[k_rate] = rate
            values[k_ae] = ae
            values[k_an] = an
            values[k_angle] = self._pitch[seg].update(rate, ae, an)
            if self._raw_axes:
                for q, i, key in self._raw_keys[seg]:
                    values[key] = float((gyro if q == "gyro" else accel)[i])
        row = [values[ch] for ch in self._channels]
        acc = self._acc
        for i, v in enumerate(row):
            acc[i] += v
        self._count += 1
        if self._count < self.spec.decimation:
            return None
        out = np.array(acc) / self._count
        for i in self._angle_idx:
            out[i] = row[i]
        self._acc = [0.0] * len(self._channels)
        self._count = 0
        return out
