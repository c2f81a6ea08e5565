import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from exolink.metrics import circular_rmse_pct, onsets, pearson_r, stop_detection, tracking_error_pct


def test_pearson_perfect_and_wrap_penalty():
    truth = np.tile(np.linspace(0, 99, 100), 5)
    assert pearson_r(truth, truth) > 0.9999
    shifted = (truth + 2.0) % 100.0  # wraps early: the paper's metric punishes it
    assert pearson_r(shifted, truth) < 0.99
    assert abs(circular_rmse_pct(shifted, truth) - 2.0) < 1e-9


@given(st.floats(-49, 49))
def test_circular_rmse_of_constant_offset(offset):
    truth = np.linspace(0, 99.9, 500)
    est = (truth + offset) % 100.0
    assert abs(circular_rmse_pct(est, truth) - abs(offset)) < 1e-6


def test_nan_truth_is_excluded():
    truth = np.array([10.0, np.nan, 30.0, 40.0])
    est = np.array([10.0, 99.0, 30.0, 40.0])
    assert circular_rmse_pct(est, truth) == 0.0


def test_stop_detection_latency():
    t = np.arange(0, 10, 0.002)
    true_standing = (t >= 4.0) & (t < 6.0)
    est_standing = (t >= 4.3) & (t < 6.1)
    latencies, false_rate = stop_detection(t, true_standing, t, est_standing)
    assert len(latencies) == 1 and abs(latencies[0] - 300.0) < 3.0
    assert false_rate == 0.0
    est_standing[1000:1100] = True  # a spurious stop at t = 2 s
    _, false_rate = stop_detection(t, true_standing, t, est_standing)
    assert false_rate > 0


def test_onsets_and_tracking_error():
    assert list(onsets(np.array([1, 0, 1, 1, 0, 1]))) == [2, 5]
    d = np.sin(np.linspace(0, 6, 100)) * 7.5
    err, peak = tracking_error_pct(d, d + 0.075)
    assert abs(peak - np.max(np.abs(d))) < 1e-12
    assert abs(err - 100 * 0.075 / peak) < 1e-9
