"""The torque loop advances the newest phase estimate by its age at the wearer's cadence."""

from hypothesis import given
from hypothesis import strategies as st

from exolink.messages import GaitState, PhaseEstimate
from services.torque.phase_extrapolation import PhaseExtrapolator


def walking(phase_pct: float, t_s: float) -> PhaseEstimate:
    return PhaseEstimate(phase_pct=phase_pct, state=GaitState.WALKING, sim_time_s=t_s)


def fed(
    rate_pct_s: float, n: int = 200, dt: float = 0.002
) -> tuple[PhaseExtrapolator, PhaseEstimate]:
    ex = PhaseExtrapolator(max_horizon_s=0.030)
    est = walking(0.0, 0.0)
    for i in range(n):
        est = walking((rate_pct_s * i * dt) % 100.0, i * dt)
        ex.observe(est)
    return ex, est


@given(st.floats(min_value=30.0, max_value=240.0))
def test_the_cadence_is_learnt_from_the_estimates_own_sample_times(rate):
    ex, _ = fed(rate)
    assert abs(ex.rate_pct_s - rate) < 1e-6 * rate


@given(
    st.floats(min_value=30.0, max_value=240.0),
    st.floats(min_value=0.0, max_value=0.1),
    st.floats(min_value=0.0, max_value=99.99),
)
def test_advances_by_the_age_up_to_the_horizon_and_stays_in_range(rate, age, phase):
    ex, _ = fed(rate)
    out = ex.phase_at(walking(phase, 1.0), age)
    assert 0.0 <= out < 100.0
    expected = (phase + rate * min(age, 0.030)) % 100.0
    assert min(abs(out - expected), 100.0 - abs(out - expected)) < 1e-6


def test_wraps_through_heel_strike():
    ex, _ = fed(100.0)
    assert abs(ex.phase_at(walking(99.5, 1.0), 0.010) - 0.5) < 1e-9


def test_a_standing_estimate_is_not_moved():
    ex, _ = fed(100.0)
    standing = PhaseEstimate(phase_pct=40.0, state=GaitState.STANDING, sim_time_s=2.0)
    ex.observe(standing)
    assert ex.phase_at(standing, 0.020) == 40.0


def test_before_any_cadence_is_known_the_estimate_is_used_as_is():
    ex = PhaseExtrapolator(max_horizon_s=0.030)
    est = walking(42.0, 0.0)
    ex.observe(est)
    assert ex.phase_at(est, 0.020) == 42.0


def test_implausible_steps_do_not_move_the_cadence():
    ex, last = fed(100.0)
    ex.observe(walking(70.0, last.sim_time_s + 0.002))  # a 2 ms jump of ~half a stride
    assert abs(ex.rate_pct_s - 100.0) < 1e-6
