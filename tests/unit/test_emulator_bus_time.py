"""The emulator acts on each frame at the time it reached the bus, never backwards."""

import math

from hypothesis import given
from hypothesis import strategies as st

from services.motor_emul.bus_time import MAX_BACKLOG_S, frame_arrival_s

WALL_NOW = 1_797_000_000.0
MONO_NOW = 5_000.0


def test_a_frame_queued_during_a_freeze_acts_when_it_arrived():
    # Stamped 40 ms ago on the bus while the emulator was frozen.
    t = frame_arrival_s(WALL_NOW - 0.040, WALL_NOW, MONO_NOW, not_before_s=MONO_NOW - 0.100)
    assert math.isclose(t, MONO_NOW - 0.040, abs_tol=1e-9)


def test_the_physics_never_runs_backwards():
    # The previous frame was handled at now − 10 ms; this one claims now − 30 ms.
    t = frame_arrival_s(WALL_NOW - 0.030, WALL_NOW, MONO_NOW, not_before_s=MONO_NOW - 0.010)
    assert t == MONO_NOW - 0.010


def test_missing_future_or_foreign_stamps_mean_now():
    floor = MONO_NOW - 0.5
    assert frame_arrival_s(0.0, WALL_NOW, MONO_NOW, floor) == MONO_NOW  # interface left 0
    assert frame_arrival_s(math.nan, WALL_NOW, MONO_NOW, floor) == MONO_NOW
    assert frame_arrival_s(WALL_NOW + 0.2, WALL_NOW, MONO_NOW, floor) == MONO_NOW  # skew
    assert frame_arrival_s(WALL_NOW - MAX_BACKLOG_S - 0.1, WALL_NOW, MONO_NOW, floor) == MONO_NOW


@given(age=st.floats(-10, 10, allow_nan=False), since_floor=st.floats(0, 5))
def test_arrival_stays_between_the_last_step_and_now(age, since_floor):
    floor = MONO_NOW - since_floor
    t = frame_arrival_s(WALL_NOW - age, WALL_NOW, MONO_NOW, floor)
    assert floor <= t <= MONO_NOW
