"""Stride-average timer: phase = time since heel strike / mean stride, stop by timeout."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.errors import ConfigError
from exolink.scenario import load_scenario
from gaitsim.datasets import generate_arrays
from offline.phase.evaluation import run_leg, score
from services.phase.stride_timer import StrideTimerEstimator, StrideTimerParams

RATE_HZ = 500.0


def _shank_sample(rate: float) -> tuple[list[float], list[float]]:
    # Shank frame (docs/frames.md): pitch rate is −gyro x.
    return [-rate, 0.0, 0.0], [0.0, 9.81, 0.0]


def _feed_sine(est: StrideTimerEstimator, stride_s: float, strides: int):
    outs = []
    for k in range(int(strides * stride_s * RATE_HZ)):
        t = k / RATE_HZ
        # Falls through zero (swing ends) at t = n·stride + stride/2 exactly.
        rate = 4.0 * math.sin(2.0 * math.pi * t / stride_s)
        gyro, accel = _shank_sample(rate)
        outs.append((t, est.update(t, "shank", gyro, accel)))
    return outs


@settings(max_examples=15, deadline=None)
@given(stride_s=st.floats(0.6, 2.0))
def test_phase_is_time_since_heel_strike_over_mean_stride(stride_s: float) -> None:
    delay = 0.016
    est = StrideTimerEstimator(StrideTimerParams(heel_strike_delay_s=delay))
    outs = _feed_sine(est, stride_s, 8)
    t_last, last = outs[-1]
    assert last is not None and not last.standing
    strike = math.floor((t_last - 0.5 * stride_s - delay) / stride_s) * stride_s + (
        0.5 * stride_s + delay
    )
    expected = 100.0 * (t_last - strike) / stride_s
    assert last.phase_pct == pytest.approx(expected, abs=0.3)
    assert last.confidence == 1.0


def test_thigh_samples_are_ignored_and_it_starts_standing() -> None:
    est = StrideTimerEstimator()
    assert est.update(0.0, "thigh", [0.0, 0.0, 1.0], [0.0, 9.81, 0.0]) is None
    out = est.update(0.0, "shank", *_shank_sample(0.0))
    assert out is not None and out.standing and out.confidence == 0.0


def test_reports_standing_when_the_heel_strike_is_overdue() -> None:
    est = StrideTimerEstimator()
    outs = _feed_sine(est, 1.0, 6)
    t0 = outs[-1][0]
    standing_at = None
    for k in range(1, 1500):
        t = t0 + k / RATE_HZ
        out = est.update(t, "shank", *_shank_sample(0.0))
        assert out is not None
        if out.standing:
            standing_at = t
            break
    assert standing_at is not None
    # Last detected strike near t = 5.5 + 0.016 s; stop after 1.3 × 1 s.
    assert standing_at == pytest.approx(5.516 + 1.3, abs=0.01)


def test_non_finite_sample_is_rejected_with_zero_confidence() -> None:
    est = StrideTimerEstimator()
    _feed_sine(est, 1.0, 4)
    out = est.update(4.0, "shank", [math.nan, 0.0, 0.0], [0.0, 9.81, 0.0])
    assert out is not None and out.confidence == 0.0


def test_params_are_validated() -> None:
    with pytest.raises(ConfigError):
        StrideTimerParams(stop_factor=1.0)
    with pytest.raises(ConfigError):
        StrideTimerParams(min_stride_s=2.0, max_stride_s=1.0)


def test_tracks_synthetic_steady_walking() -> None:
    arrays = generate_arrays(load_scenario("walk-1.0"), seed=7, duration_s=12.0)
    legs = [run_leg(StrideTimerEstimator(), arrays, side) for side in ("left", "right")]
    assert score(legs)["pearson_r"] > 0.5  # start-up (no strides yet) included
    for leg in legs:
        e, t = leg.matched()
        late = np.isfinite(t) & (leg.est_t_s > 4.0)  # three strides averaged
        d = (e[late] - t[late] + 50.0) % 100.0 - 50.0
        assert np.sqrt(np.mean(d * d)) < 5.0
        assert np.median(np.abs(d)) < 2.0
