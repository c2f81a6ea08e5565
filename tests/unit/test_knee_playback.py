import math

from hypothesis import given, settings
from hypothesis import strategies as st

from services.motor_emul.knee_playback import KneePlayback


def knee(t: float) -> tuple[float, float]:
    return 0.5 * math.sin(2 * math.pi * t), 0.5 * 2 * math.pi * math.cos(2 * math.pi * t)


def test_bursty_arrivals_play_back_smoothly():
    """Samples produced at 500 Hz arrive in 30 ms bursts; playback stays on the curve."""
    playback = KneePlayback(delay_s=0.040)
    start = 100.0
    errors = []
    pending = []
    for k in range(2000):
        sim_t = k / 500.0
        pending.append(sim_t)
        now = start + sim_t + 0.001
        if k % 15 == 14:  # a 30 ms stall, then everything at once
            for t in pending:
                playback.push(now, t, *knee(t))
            pending = []
        state = playback.at(now)
        if state is not None and k > 100:
            true_theta, _ = knee(now - start - 0.001 - 0.040)
            errors.append(abs(state.theta_rad - true_theta))
    assert max(errors) < 0.01  # rad: no freeze-and-jump
    assert playback.underflows == 0


def test_underflow_extrapolates_a_bounded_time():
    playback = KneePlayback(delay_s=0.0, max_extrapolation_s=0.05, extrapolation_decay_s=0.0)
    playback.push(0.0, 0.0, 0.0, 1.0)
    playback.push(0.01, 0.01, 0.01, 1.0)
    state = playback.at(10.0)
    assert state is not None and abs(state.theta_rad - 0.06) < 1e-9
    assert playback.underflows == 1


@given(st.floats(-10.0, 10.0), st.floats(0.0, 5.0))
def test_a_stalled_stream_coasts_the_knee_to_a_stop(velocity, stall_s):
    """However long the truth stream stalls, the knee moves at most θ̇·decay past the
    newest sample, starting at the sample's velocity and slowing smoothly."""
    playback = KneePlayback(delay_s=0.0, extrapolation_decay_s=0.020)
    playback.push(0.0, 0.0, 0.5, velocity)
    playback.push(0.002, 0.002, 0.5 + 0.002 * velocity, velocity)
    newest = 0.5 + 0.002 * velocity
    state = playback.at(0.002 + stall_s)
    assert state is not None
    assert abs(state.theta_rad - newest) <= abs(velocity) * 0.020 + 1e-12
    assert abs(state.theta_dot_rad_s) <= abs(velocity)
    early = playback.at(0.002 + 1e-4)
    assert early is not None and abs(early.theta_rad - (newest + velocity * 1e-4)) < 1e-5


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=20))
def test_invalid_or_out_of_order_samples_are_rejected(values):
    playback = KneePlayback()
    playback.push(1.0, 1.0, 0.2, 0.0)
    for v in values:
        playback.push(1.0, 0.5, v, 0.0)  # older than the newest sample
    playback.push(1.0, 2.0, math.nan, 0.0)
    assert playback.rejected == len(values) + 1
    state = playback.at(1.0)
    assert state is not None and state.theta_rad == 0.2


samples = st.lists(
    st.tuples(
        st.floats(-1e3, 1e3) | st.just(math.nan),  # arrival
        st.floats(0, 50),  # sim time (any order, duplicates)
        st.floats(-3, 3) | st.just(math.inf),  # angle
        st.floats(-20, 20),
    ),
    max_size=60,
)


@given(first=samples, batch=samples, now=st.floats(0, 1e3))
@settings(max_examples=300, deadline=None)
def test_push_many_is_push_for_each_sample(first, batch, now):
    one, many = KneePlayback(horizon_s=0.5), KneePlayback(horizon_s=0.5)
    for sample in first:
        one.push(*sample)
        many.push(*sample)
    for sample in batch:
        one.push(*sample)
    many.push_many(*(zip(*batch, strict=True) if batch else ((), (), (), ())))
    assert (one.rejected, one.offset_s) == (many.rejected, many.offset_s)
    assert (list(one._sim_t), list(one._theta)) == (list(many._sim_t), list(many._theta))
    assert one.at(now) == many.at(now)
