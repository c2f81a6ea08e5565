"""An IMU is judged lost from its own readings: absent, not finite, stuck or impossible
(services/phase/sensor_watch.py)."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.phase.sensor_watch import SensorFault, SensorWatch, WatchParams

GOOD = ((0.1, -0.2, 0.3), (1.0, 9.7, -0.4))


def _noisy(k: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    return (0.1 + 1e-4 * k, -0.2, 0.3), (1.0, 9.7 - 1e-4 * k, -0.4)


@pytest.mark.parametrize(
    ("reading", "fault"),
    [
        (None, SensorFault.ABSENT),
        (((math.nan, 0.0, 0.0), (0.0, 9.8, 0.0)), SensorFault.NOT_FINITE),
        (((0.0, 0.0, 0.0), (0.0, math.inf, 0.0)), SensorFault.NOT_FINITE),
        (((40.0, 0.0, 0.0), (0.0, 9.8, 0.0)), SensorFault.IMPOSSIBLE),
        (((0.0, 0.0, 0.0), (0.0, 9.8, -200.0)), SensorFault.IMPOSSIBLE),
    ],
)
def test_a_bad_reading_loses_the_sensor_at_once(reading, fault):
    watch = SensorWatch()
    assert watch.observe(0.0, GOOD)
    assert not watch.observe(0.005, reading)
    assert watch.lost and watch.fault is fault and watch.losses == 1


def test_the_same_six_numbers_in_a_row_are_a_stuck_sensor():
    watch = SensorWatch(WatchParams(stuck_samples=6))
    assert all(watch.observe(0.005 * k, GOOD) for k in range(5))
    assert not watch.observe(0.025, GOOD)
    assert watch.fault is SensorFault.STUCK


def test_a_lost_sensor_is_trusted_again_only_after_recover_s_of_good_frames():
    watch = SensorWatch(WatchParams(recover_s=0.5))
    watch.observe(0.0, None)
    usable = [watch.observe(0.005 * k, _noisy(k)) for k in range(1, 200)]
    first = usable.index(True)
    assert 0.005 * (first + 1) - 0.005 == pytest.approx(0.5, abs=0.006)
    assert all(usable[first:])
    # A flicker in the recovery starts the wait again.
    watch.observe(2.0, None)
    assert not watch.observe(2.3, _noisy(500))
    assert watch.losses == 2


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3),
            st.lists(st.floats(-150.0, 150.0), min_size=3, max_size=3),
        ),
        min_size=1,
        max_size=60,
        unique_by=lambda r: (tuple(r[0]), tuple(r[1])),
    )
)
def test_distinct_readings_within_range_never_lose_the_sensor(readings):
    watch = SensorWatch()
    assert all(watch.observe(0.005 * k, r) for k, r in enumerate(readings))
    assert watch.losses == 0
