"""Seeded, reproducible IMU faults on a gait stream: dropout, stuck, spike, NaN.

Pure: a :class:`SensorFaultInjector` maps a :class:`GaitSample` to the faulty sample (and a
dict of arrays to the faulty arrays) as a function of the sample time, the fault list and
a seed. Nothing here reads a clock. A fault hits one sensor (gyro and accelerometer
together) on the half-open window ``t_s <= t < t_s + duration_s`` of sample times:

- ``dropout``: the sensor delivers nothing. In a :class:`GaitSample` its key is absent from
  ``imu`` (the node then publishes nothing for that segment); in arrays its readings are NaN
  and ``{side}_{segment}_present`` is False.
- ``stuck``: the sensor repeats the reading of the first sample in the window.
- ``spike``: each sample in the window is, with probability ``SPIKE_PROBABILITY``, a spike:
  every channel gets N(0, 1)·(``SPIKE_GYRO_RAD_S`` or ``SPIKE_ACCEL_M_S2``) added.
- ``nan``: every channel reads NaN (the documented fault marker of the IMU messages).

The spike draws come from ``SeedSequence([seed, FAULT_STREAM, i])`` for the i-th fault, and
a sample's draw is picked by its offset in the window, so streaming and arrays agree and a
fault never shifts the gait or the sensor-noise streams. Ground truth is never touched.
Overlapping faults on one sensor apply in list order; a dropout hides everything after it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from exolink.errors import ConfigError
from exolink.scenario import Scenario
from gaitsim.imu_synthesis import SENSORS
from gaitsim.synthetic_source import GaitSample, SegmentImu

FaultKind = Literal["dropout", "stuck", "spike", "nan"]
FAULT_KINDS: tuple[str, ...] = get_args(FaultKind)

SPIKE_PROBABILITY = 0.02  # per sample in the window: about 10 spikes per second at 500 Hz
SPIKE_GYRO_RAD_S = 10.0  # far outside gait (|ω| < 8 rad/s), as a bus glitch would be
SPIKE_ACCEL_M_S2 = 50.0
FAULT_STREAM = 0x5EF  # tags the fault draws so they never alias another seeded stream

_NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True, slots=True)
class SensorFault:
    """One fault on one sensor, in sample time (seconds from the start of the stream)."""

    t_s: float
    side: str
    segment: str
    kind: FaultKind
    duration_s: float

    def __post_init__(self) -> None:
        if (self.side, self.segment) not in SENSORS:
            raise ConfigError(f"no IMU at {self.side}/{self.segment}; sensors are {SENSORS}")
        if self.kind not in FAULT_KINDS:
            raise ConfigError(f"unknown fault {self.kind!r}; known: {FAULT_KINDS}")
        if not (math.isfinite(self.t_s) and self.t_s >= 0):
            raise ConfigError(f"fault time must be finite and >= 0, got {self.t_s}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"fault duration must be finite and > 0, got {self.duration_s}")

    @property
    def end_s(self) -> float:
        return self.t_s + self.duration_s


def faults_from_scenario(scenario: Scenario | None) -> list[SensorFault]:
    """The scenario's ``imu_fault`` events as faults (in time order)."""
    if scenario is None:
        return []
    return [
        SensorFault(e.t, e.side, e.segment, e.fault, e.duration_s)  # type: ignore[arg-type]
        for e in scenario.sensor_fault_events()
    ]


class _Window:
    """A fault with its spike realisation, indexed by the sample offset in the window."""

    __slots__ = ("fault", "key", "rate_hz", "spike_mask", "spike_values", "held")

    def __init__(self, fault: SensorFault, rate_hz: float, rng: np.random.Generator) -> None:
        self.fault = fault
        self.key = (fault.side, fault.segment)
        self.rate_hz = rate_hz
        # Always draw, whatever the kind, so adding a fault of one kind never changes another
        # fault's draws. One spare slot absorbs rounding of the window length.
        n = math.ceil(fault.duration_s * rate_hz) + 1
        self.spike_mask = rng.random(n) < SPIKE_PROBABILITY
        scale = np.array([SPIKE_GYRO_RAD_S] * 3 + [SPIKE_ACCEL_M_S2] * 3)
        self.spike_values = rng.standard_normal((n, 6)) * scale
        self.held: SegmentImu | None = None  # streaming state of a stuck fault

    def offset(self, t_s: Sequence[float] | np.ndarray | float) -> np.ndarray | int:
        raw = np.rint((np.asarray(t_s) - self.fault.t_s) * self.rate_hz).astype(np.int64)
        return np.clip(raw, 0, len(self.spike_mask) - 1)

    def active(self, t_s: float) -> bool:
        return self.fault.t_s <= t_s < self.fault.end_s


class SensorFaultInjector:
    """Applies a list of sensor faults to samples (streaming) or to arrays (datasets)."""

    def __init__(self, faults: Iterable[SensorFault], rate_hz: float, seed: int) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"rate_hz must be finite and > 0, got {rate_hz}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed must be a non-negative int, got {seed!r}")
        self.faults = tuple(faults)
        self.rate_hz = float(rate_hz)
        self.seed = seed
        self._windows = [
            _Window(
                f,
                self.rate_hz,
                np.random.default_rng(np.random.SeedSequence([seed, FAULT_STREAM, i])),
            )
            for i, f in enumerate(self.faults)
        ]

    def __bool__(self) -> bool:
        return bool(self.faults)

    # --- streaming --------------------------------------------------------------------
    def apply(self, sample: GaitSample) -> GaitSample:
        """The sample as the faulty sensors deliver it; unchanged objects when no fault hits.

        Samples must arrive in time order (a stuck fault holds the first reading it sees).
        """
        t = sample.t_s
        imu: dict[tuple[str, str], SegmentImu] | None = None
        for w in self._windows:
            if not w.active(t):
                continue
            if imu is None:
                imu = dict(sample.imu)
            current = imu.get(w.key)
            if current is None:  # already dropped out, or a sensor this source lacks
                continue
            kind = w.fault.kind
            if kind == "dropout":
                del imu[w.key]
            elif kind == "nan":
                imu[w.key] = SegmentImu(_NAN3, _NAN3)
            elif kind == "stuck":
                if w.held is None:
                    w.held = current
                imu[w.key] = w.held
            else:
                j = int(w.offset(t))
                if w.spike_mask[j]:
                    d = w.spike_values[j].tolist()
                    imu[w.key] = SegmentImu(
                        tuple(a + b for a, b in zip(current.gyro, d[:3], strict=True)),
                        tuple(a + b for a, b in zip(current.accel, d[3:], strict=True)),
                    )
        if imu is None:
            return sample
        return dataclasses.replace(sample, imu=imu)

    # --- arrays -----------------------------------------------------------------------
    def apply_arrays(self, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Faulty copy of ``generate()``-style arrays, plus ``{side}_{segment}_present``.

        Only the touched arrays are copied; the input is never modified. Equal to applying
        :meth:`apply` sample by sample (dropout ⇔ NaN readings with ``present`` False).
        """
        t = np.asarray(data["t_s"])
        out = dict(data)
        present = {key: np.ones(len(t), dtype=bool) for key in SENSORS}
        copied: set[str] = set()
        for w in self._windows:
            side, segment = w.key
            rows = np.flatnonzero((t >= w.fault.t_s) & (t < w.fault.end_s))
            live = rows[present[w.key][rows]]
            if live.size == 0:
                continue
            for name in (f"{side}_{segment}_gyro", f"{side}_{segment}_accel"):
                if name not in copied:
                    out[name] = np.array(out[name], dtype=out[name].dtype, copy=True)
                    copied.add(name)
            gyro = out[f"{side}_{segment}_gyro"]
            accel = out[f"{side}_{segment}_accel"]
            kind = w.fault.kind
            if kind in ("dropout", "nan"):
                gyro[live] = np.nan
                accel[live] = np.nan
                if kind == "dropout":
                    present[w.key][live] = False
            elif kind == "stuck":
                gyro[live] = gyro[live[0]]
                accel[live] = accel[live[0]]
            else:
                j = w.offset(t[live])
                hit = w.spike_mask[j]
                gyro[live[hit]] += w.spike_values[j[hit], :3].astype(gyro.dtype)
                accel[live[hit]] += w.spike_values[j[hit], 3:].astype(accel.dtype)
        for (side, segment), mask in present.items():
            out[f"{side}_{segment}_present"] = mask
        return out
