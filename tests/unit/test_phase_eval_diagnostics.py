"""Evaluation diagnostics: a constant phase offset and the heel-strike wrap timing."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.metrics import pearson_r
from offline.phase.evaluation import (
    START_UP_S,
    LegTrace,
    mean_phase_offset_pct,
    score,
    wrap_offsets_s,
)

RATE_HZ = 500.0


def sawtooth(t: np.ndarray, stride_s: float, lead_s: float = 0.0) -> np.ndarray:
    return 100.0 * (((t + lead_s) / stride_s) % 1.0)


@settings(max_examples=40, deadline=None)
@given(stride_s=st.floats(0.8, 1.6), lead_samples=st.integers(-10, 10))
def test_a_leading_estimate_shows_as_offset_and_early_wraps(stride_s, lead_samples) -> None:
    t = np.arange(0.0, 20.0, 1.0 / RATE_HZ)
    truth = sawtooth(t, stride_s)
    lead_s = lead_samples / RATE_HZ
    estimate = sawtooth(t, stride_s, lead_s)
    offset = mean_phase_offset_pct(estimate, truth)
    assert offset is not None and abs(offset - 100.0 * lead_s / stride_s) < 0.01
    wraps = wrap_offsets_s(t, estimate, truth)
    assert len(wraps) >= int(20.0 / stride_s) - 1
    # leading by k samples wraps k samples early (±1 for where a wrap falls between samples)
    assert np.all(np.abs(wraps + lead_s) <= 1.01 / RATE_HZ)


def test_an_offset_costs_about_six_times_its_size_in_r() -> None:
    t = np.arange(0.0, 100.0, 1.0 / RATE_HZ)
    truth = sawtooth(t, 1.0)
    for fraction in (0.002, 0.01):
        r = pearson_r(sawtooth(t, 1.0, fraction), truth)
        assert r is not None and 5.0 < (1.0 - r) / fraction < 6.5  # docs/phase.md: ≈ 5.6–6


def test_undefined_truth_and_far_wraps_are_left_out() -> None:
    t = np.arange(0.0, 4.0, 1.0 / RATE_HZ)
    truth = sawtooth(t, 1.0)
    truth[t > 2.5] = np.nan  # standing
    estimate = sawtooth(t, 1.0, 0.2)  # 200 ms ahead: no wrap within 50 ms of a true one
    assert len(wrap_offsets_s(t, estimate, truth)) == 0
    assert mean_phase_offset_pct(np.full(len(t), np.nan), truth) is None


@settings(max_examples=20, deadline=None)
@given(start_s=st.floats(0.0, 50.0), no_estimate_s=st.floats(0.05, START_UP_S))
def test_the_metric_counts_the_start_up_and_the_diagnostic_tells_it_apart(
    start_s: float, no_estimate_s: float
) -> None:
    t = start_s + np.arange(0.0, 20.0, 1.0 / RATE_HZ)
    truth = sawtooth(t - start_s + 0.4, 1.1)  # the run starts in mid-stride
    estimate = truth.copy()
    estimate[t < start_s + no_estimate_s] = 0.0  # no estimate yet: the held phase
    walking = np.ones(len(t), dtype=bool)
    trace = LegTrace(t, truth, ~walking, t, estimate, np.zeros(len(t), dtype=bool), np.ones(len(t)))
    scored = score([trace])
    assert scored["samples"] == len(t)  # every sample with a defined truth
    assert scored["pearson_r"] < scored["pearson_r_after_start_up"]
    assert scored["rmse_pct"] > 1.0
    assert scored["pearson_r_after_start_up"] > 0.99999
    assert scored["rmse_pct_after_start_up"] < 1e-6
