"""Closed-loop torque bandwidth of the controller core against the emulator (output locked)."""

import pytest

from deploy.bench.torque_bandwidth import closed_loop_bandwidth, slew_limited_bandwidth_hz
from exolink.config import load_config


def test_closed_loop_bandwidth_at_16_nm_is_at_least_40_hz():
    result = closed_loop_bandwidth(duration_s=4.0)
    assert result.result.amplitude_nm == pytest.approx(16.0, rel=1e-3)
    assert result.result.bandwidth_hz >= 40.0, result.result.bandwidth_hz
    # Tracking below 10 Hz is tight: the loop, not only the plant, follows the reference.
    assert result.rms_error_below_10hz_nm < 1.0


def test_the_feedback_loop_raises_the_bandwidth_over_the_open_loop_plant():
    open_loop = closed_loop_bandwidth(
        load_config(overrides=["torque.kp=0", "torque.ki=0", "torque.reference_ff=false"]),
        duration_s=4.0,
    )
    closed = closed_loop_bandwidth(duration_s=4.0)
    assert closed.result.bandwidth_hz > 1.2 * open_loop.result.bandwidth_hz


def test_slew_limit_formula():
    assert slew_limited_bandwidth_hz(16.0, 2500.0) == pytest.approx(24.87, abs=0.01)
