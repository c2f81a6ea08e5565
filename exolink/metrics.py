"""Report metrics, as pure functions of recorded arrays (CONTRACTS.md definitions)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def pearson_r(estimate: np.ndarray, truth: np.ndarray) -> float | None:
    """Pearson r of wrapped phases, over samples where truth is defined (no unwrapping)."""
    mask = np.isfinite(truth) & np.isfinite(estimate)
    if mask.sum() < 3:
        return None
    e, t = estimate[mask], truth[mask]
    if np.std(e) == 0 or np.std(t) == 0:
        return None
    return float(np.corrcoef(e, t)[0, 1])


def circular_rmse_pct(estimate: np.ndarray, truth: np.ndarray) -> float | None:
    """sqrt(mean(d²)) with d = estimate − truth wrapped into [−50, 50)."""
    mask = np.isfinite(truth) & np.isfinite(estimate)
    if not mask.any():
        return None
    d = (estimate[mask] - truth[mask] + 50.0) % 100.0 - 50.0
    return float(np.sqrt(np.mean(d * d)))


def onsets(flag: np.ndarray) -> np.ndarray:
    """Indices where a boolean series turns True (not counting a True first sample)."""
    flag = flag.astype(bool)
    return np.flatnonzero(flag[1:] & ~flag[:-1]) + 1


def stop_detection(
    t_s: np.ndarray,
    true_standing: np.ndarray,
    est_t_s: np.ndarray,
    est_standing: np.ndarray,
    *,
    max_latency_s: float = 3.0,
) -> tuple[list[float | None], float | None]:
    """Latency per true stop [ms] and false stops per minute of walking.

    Latency runs from the first true standing sample to the first estimate at or
    after it that reports standing (None if not within ``max_latency_s``).
    A false stop is an estimated standing onset while truth is walking and no true
    stop began within the preceding ``max_latency_s``.
    """
    latencies: list[float | None] = []
    true_onset_times = t_s[onsets(true_standing)]
    for t0 in true_onset_times:
        after = np.flatnonzero((est_t_s >= t0) & (est_t_s <= t0 + max_latency_s) & est_standing)
        latencies.append(float((est_t_s[after[0]] - t0) * 1e3) if after.size else None)
    est_onsets = est_t_s[onsets(est_standing)]
    walking_s = float(np.sum(~true_standing.astype(bool))) * (
        float(np.median(np.diff(t_s))) if t_s.size > 1 else 0.0
    )
    false_stops = 0
    for te in est_onsets:
        window = (true_onset_times <= te) & (true_onset_times >= te - max_latency_s)
        recent = true_onset_times[window]
        idx = min(np.searchsorted(t_s, te), t_s.size - 1) if t_s.size else 0
        if recent.size == 0 and t_s.size and not true_standing[idx]:
            false_stops += 1
    per_minute = false_stops / (walking_s / 60.0) if walking_s > 0 else None
    return latencies, per_minute


def tracking_error_pct(desired: np.ndarray, actual: np.ndarray) -> tuple[float | None, float]:
    """Eq. 14: 100·RMS(τ_a − τ_d)/max|τ_d|, and the peak |τ_d|."""
    if desired.size == 0:
        return None, 0.0
    peak = float(np.max(np.abs(desired)))
    if peak <= 0:
        return None, peak
    rms = float(np.sqrt(np.mean((actual - desired) ** 2)))
    return 100.0 * rms / peak, peak


def percentile_or_none(values: Sequence[float], q: float) -> float | None:
    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    return float(np.percentile(arr, q)) if arr.size else None


def json_safe(value: object) -> object:
    """Replace NaN/inf by None recursively so the report is strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return json_safe(value.item())
    return value


class StandingTracker:
    """The true standing intervals (simulation time) per leg, from the truth stream.

    The IMU bridge keeps one for the report; ``exo check`` rebuilds the same from a
    recording's ``exo/{device}/sim/truth/*``. An interval still open at the end ends in NaN.
    """

    def __init__(self) -> None:
        self.intervals: dict[str, list[list[float]]] = {"left": [], "right": []}
        self._walking: dict[str, bool] = {}

    def update(self, side: str, t_s: float, walking: bool) -> None:
        was = self._walking.get(side)
        if was is True and not walking:
            self.intervals[side].append([t_s, math.nan])
        elif was is False and walking and self.intervals[side]:
            self.intervals[side][-1][1] = t_s
        self._walking[side] = walking
