"""The phase service refuses an IMU stream whose rate is not the configured one."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from exolink.errors import ConfigError
from services.phase.imu_rate import ImuRateCheck


def feed(check: ImuRateCheck, rate_hz: float, n: int, skip_every: int = 0) -> None:
    for k in range(n):
        if skip_every and k % skip_every == 0:
            continue  # a lost frame: a sequence gap
        check.observe(k, 10.0 + k / rate_hz)


@given(st.sampled_from([100.0, 200.0, 300.0, 500.0, 1000.0]), st.integers(3, 7) | st.just(0))
def test_a_stream_at_the_configured_rate_is_confirmed_through_gaps(rate: float, skip: int) -> None:
    check = ImuRateCheck(rate)
    feed(check, rate, 200, skip_every=skip)
    assert check.confirmed


def test_a_faster_stream_stops_the_service_with_the_rate_to_set() -> None:
    check = ImuRateCheck(200.0)
    with pytest.raises(ConfigError, match=r"come at 500.0 Hz .* set imu_bridge.rate_hz=500"):
        feed(check, 500.0, 60)


def test_a_slower_stream_is_refused_too_and_a_restart_is_not_a_spacing() -> None:
    check = ImuRateCheck(500.0)
    check.observe(0, 5.0)
    check.observe(1, 0.0)  # time went back (a new run): not counted
    assert not check.confirmed
    with pytest.raises(ConfigError, match="come at 200.0 Hz"):
        for k in range(2, 40):
            check.observe(k, (k - 1) / 200.0)
