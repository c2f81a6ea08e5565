"""Torque law: biological knee-moment profile (Eq. 13), PID loop and the command limiter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.errors import ConfigError, SafetyError
from exolink.knee_moment_profile import (
    KNEE_MOMENT_BUMPS,
    InvalidPhaseError,
    bump_sum,
    normalised_knee_moment,
    plot_profile,
    reference_torque,
)
from services.torque.command_limits import CommandLimiter, LimitedCommand
from services.torque.pid import PidController

GRID = np.linspace(0.0, 100.0, 100_001)
finite = st.floats(allow_nan=False, allow_infinity=False)

# --- knee moment profile ----------------------------------------------------------------


def test_profile_peak_is_one_and_shape_matches_normative_walking():
    m = normalised_knee_moment(GRID)
    assert np.max(np.abs(m)) == pytest.approx(1.0, abs=1e-12)

    def window(lo: float, hi: float) -> np.ndarray:
        return m[(lo <= GRID) & (hi >= GRID)]

    # Early-stance extension peak: the global maximum, at 10–15 %.
    assert 10.0 <= GRID[np.argmax(m)] <= 15.0 and m.max() == pytest.approx(1.0)
    # Mid-stance flexion moment around 35–45 %.
    assert 35.0 <= GRID[np.argmin(window(25.0, 50.0)) + np.searchsorted(GRID, 25.0)] <= 45.0
    assert window(35.0, 45.0).min() < -0.25
    # Smaller extension bump near terminal stance / pre-swing.
    bump = window(50.0, 62.0).max()
    assert 0.1 < bump < 0.5
    # Near zero through mid swing.
    assert np.abs(window(63.0, 82.0)).max() < 0.1
    # Flexion moment in terminal swing decelerating the shank, around 90 %.
    late = window(85.0, 97.0)
    assert late.min() < -0.25
    assert 87.0 <= 85.0 + 12.0 * np.argmin(late) / (late.size - 1) <= 95.0


def test_profile_is_periodic_and_smooth():
    assert normalised_knee_moment(0.0) == normalised_knee_moment(100.0)
    m = normalised_knee_moment(GRID)
    slope = np.diff(m) / np.diff(GRID)
    assert np.abs(slope).max() < 0.5  # per %: no jumps anywhere, including the wrap
    # First difference across the wrap matches the neighbours' (no kink at 0/100).
    assert abs(slope[0] - slope[-1]) < 1e-3


def test_lookup_matches_analytic_bumps():
    scale = np.max(np.abs(bump_sum(np.linspace(0.0, 100.0, 1001))))
    exact = bump_sum(GRID) / scale
    assert np.abs(normalised_knee_moment(GRID) - exact).max() < 2e-4
    assert len(KNEE_MOMENT_BUMPS) >= 4


@given(st.floats(0.0, 100.0))
def test_scalar_and_vector_paths_agree(phase):
    scalar = normalised_knee_moment(phase)
    assert isinstance(scalar, float)
    vector = normalised_knee_moment(np.array([phase]))
    assert scalar == pytest.approx(float(vector[0]), abs=1e-12)
    assert -1.0 <= scalar <= 1.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -0.001, 100.001, 250.0])
def test_unusable_phase_raises_instead_of_returning_zero(bad):
    with pytest.raises(InvalidPhaseError) as info:
        reference_torque(bad, 7.5)
    assert isinstance(info.value, SafetyError) and isinstance(info.value, ValueError)
    with pytest.raises(InvalidPhaseError):
        normalised_knee_moment(np.array([10.0, bad]))


def test_reference_torque_scales_profile_by_gain():
    for phase in (0.0, 12.0, 38.0, 56.3, 91.0, 99.99):
        assert reference_torque(phase, 7.5) == pytest.approx(7.5 * normalised_knee_moment(phase))
    peak = max(reference_torque(float(p), 9.4) for p in np.linspace(0.0, 99.9, 1000))
    assert peak == pytest.approx(9.4)
    for gain in (-1.0, math.nan, math.inf):
        with pytest.raises(ConfigError):
            reference_torque(12.0, gain)


def test_plot_profile_writes_png(tmp_path):
    out = plot_profile(tmp_path / "sub" / "profile.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


# --- PID ----------------------------------------------------------------------------------


class FirstOrderPlant:
    """τ·ẏ = −y + K·u, integrated exactly for a held input (zero-order hold)."""

    def __init__(self, gain: float = 2.0, tau_s: float = 0.05) -> None:
        self.gain, self.tau_s, self.y = gain, tau_s, 0.0

    def step(self, dt_s: float, u: float) -> float:
        a = math.exp(-dt_s / self.tau_s)
        self.y = a * self.y + (1.0 - a) * self.gain * u
        return self.y


def test_pi_removes_steady_state_error_on_first_order_plant():
    dt = 1e-3
    pid = PidController(kp=0.8, ki=40.0, kd=0.0, output_min=-20.0, output_max=20.0)
    plant = FirstOrderPlant()
    y = 0.0
    for _ in range(2000):
        y = plant.step(dt, pid.update(dt, 5.0, y))
    assert abs(5.0 - y) < 1e-3
    # A P-only loop on the same plant keeps the classic 1/(1 + kp·K) error: I is doing the work.
    p_only = PidController(kp=0.8, ki=0.0, kd=0.0, output_min=-20.0, output_max=20.0)
    plant, y = FirstOrderPlant(), 0.0
    for _ in range(2000):
        y = plant.step(dt, p_only.update(dt, 5.0, y))
    assert 5.0 - y == pytest.approx(5.0 / (1.0 + 0.8 * 2.0), rel=1e-3)


def _naive_pi(kp: float, ki: float, lo: float, hi: float):
    """A PI with no anti-windup at all, to show the test below can tell the difference."""
    integral = 0.0

    def update(dt: float, setpoint: float, measurement: float) -> float:
        nonlocal integral
        error = setpoint - measurement
        integral += ki * error * dt
        return min(max(kp * error + integral, lo), hi)

    return update


def _saturate_then_recover(update) -> list[float]:
    dt = 1e-3
    plant = FirstOrderPlant(gain=1.0)
    y = 0.0
    for _ in range(5000):  # 5 s asking for 50 from a plant that can give at most 10
        y = plant.step(dt, update(dt, 50.0, y))
    outputs = []
    for _ in range(1500):  # then a reachable set-point
        u = update(dt, 2.0, y)
        y = plant.step(dt, u)
        outputs.append(u)
    return outputs


def test_integrator_does_not_wind_up_while_saturated():
    pid = PidController(kp=0.8, ki=40.0, kd=0.0, output_min=-10.0, output_max=10.0)
    outputs = _saturate_then_recover(pid.update)
    # A controller that never saturated, started from the same plant state.
    plant = FirstOrderPlant(gain=1.0)
    plant.y = 10.0
    fresh = PidController(kp=0.8, ki=40.0, kd=0.0, output_min=-10.0, output_max=10.0)
    reference = []
    for _ in range(1500):
        u = fresh.update(1e-3, 2.0, plant.y)
        plant.step(1e-3, u)
        reference.append(u)
    # It leaves saturation at once and behaves as if the saturation never happened.
    assert outputs[1] < 10.0
    assert np.abs(np.array(outputs) - np.array(reference)).max() < 0.5
    assert abs(outputs[-1] - 2.0) < 1e-2  # plant gain 1: u = y = 2 at rest
    # Without anti-windup the same run is still pinned at the limit 0.5 s later.
    naive = _saturate_then_recover(_naive_pi(0.8, 40.0, -10.0, 10.0))
    assert all(u == 10.0 for u in naive[:500])


def test_derivative_acts_on_measurement_and_filter_converges():
    pid = PidController(kp=0.0, ki=0.0, kd=1.0, output_min=-100.0, output_max=100.0)
    pid.update(1e-3, 0.0, 0.0)
    assert pid.update(1e-3, 50.0, 0.0) == 0.0  # set-point step: no derivative kick
    filtered = PidController(
        kp=0.0, ki=0.0, kd=0.5, output_min=-100.0, output_max=100.0, derivative_filter_hz=20.0
    )
    out = 0.0
    for i in range(1000):  # measurement ramp of 3 units/s
        out = filtered.update(1e-3, 0.0, 3.0 * i * 1e-3)
    assert out == pytest.approx(-1.5, rel=1e-6)


def test_feedforward_passes_through_and_reset_clears_state():
    pid = PidController(kp=1.0, ki=10.0, kd=0.1, output_min=-5.0, output_max=5.0)
    assert pid.update(0.01, 1.0, 1.0, feedforward=2.5) == 2.5
    for _ in range(10):
        pid.update(0.01, 1.0, 0.0)
    assert pid.integral != 0.0
    pid.reset()
    assert pid.integral == 0.0 and pid.last_output == 0.0
    assert pid.update(0.01, 1.0, 1.0) == 0.0


def test_pid_rejects_bad_input_and_keeps_state():
    pid = PidController(kp=1.0, ki=10.0, kd=0.0, output_min=-5.0, output_max=5.0)
    pid.update(0.01, 1.0, 0.0)
    before = pid.integral
    for args in [
        (0.0, 1.0, 0.0),
        (-0.01, 1.0, 0.0),
        (math.nan, 1.0, 0.0),
        (0.01, math.nan, 0.0),
        (0.01, 1.0, math.inf),
        (0.01, 1.0, 0.0, math.nan),
    ]:
        with pytest.raises(SafetyError):
            pid.update(*args)
    assert pid.integral == before
    for kwargs in [
        dict(kp=-1.0),
        dict(ki=math.nan),
        dict(output_min=5.0, output_max=5.0),
        dict(derivative_filter_hz=0.0),
        dict(output_max=math.inf),
    ]:
        params = dict(kp=1.0, ki=1.0, kd=0.0, output_min=-1.0, output_max=1.0) | kwargs
        with pytest.raises(ConfigError):
            PidController(**params)


gain = st.floats(0.0, 1e300)


@settings(max_examples=300, deadline=None)
@given(
    kp=gain,
    ki=gain,
    kd=gain,
    limits=st.tuples(finite, finite).filter(lambda ab: ab[0] < ab[1]),
    filter_hz=st.one_of(st.none(), st.floats(1e-3, 1e4)),
    steps=st.lists(
        st.tuples(st.floats(1e-9, 1e3), finite, finite, finite), min_size=1, max_size=30
    ),
)
def test_pid_output_always_within_limits(kp, ki, kd, limits, filter_hz, steps):
    pid = PidController(kp, ki, kd, limits[0], limits[1], derivative_filter_hz=filter_hz)
    for dt, setpoint, measurement, ff in steps:
        out = pid.update(dt, setpoint, measurement, ff)
        assert limits[0] <= out <= limits[1]
        assert min(limits[0], 0.0) <= pid.integral <= max(limits[1], 0.0)


# --- command limiter -------------------------------------------------------------------------


def test_limiter_clamps_magnitude_and_ramps_both_ways():
    lim = CommandLimiter(max_abs_nm=10.0, max_rate_nm_per_s=1000.0)
    outs = [lim.apply(1e-3, 30.0) for _ in range(12)]
    assert [o.torque_nm for o in outs[:3]] == pytest.approx([1.0, 2.0, 3.0])
    assert all(o.clamped_abs and o.clamped_rate for o in outs[:9])
    assert outs[10].torque_nm == 10.0 and outs[11].clamped_abs and not outs[11].clamped_rate
    down = lim.apply(1e-3, -10.0)  # a drop is rate-limited too
    assert down.torque_nm == pytest.approx(9.0) and down.clamped_rate and not down.clamped_abs
    assert lim.apply(0.0, 0.0).torque_nm == pytest.approx(9.0)  # dt = 0: no change at all


def test_non_finite_request_drops_to_zero_at_once_and_is_flagged():
    lim = CommandLimiter(max_abs_nm=10.0, max_rate_nm_per_s=100.0)
    for _ in range(200):
        lim.apply(1e-3, 8.0)
    assert lim.last_nm == pytest.approx(8.0)
    for bad in (math.nan, math.inf, -math.inf):
        out = lim.apply(1e-3, bad)
        assert out == LimitedCommand(0.0, False, False, non_finite=True)
        assert lim.last_nm == 0.0
    assert lim.apply(1e-3, 8.0).torque_nm == pytest.approx(0.1)  # ramps up again from 0


def test_limited_command_refuses_non_finite_torque():
    with pytest.raises(SafetyError):
        LimitedCommand(math.nan, False, False)


def test_force_zero_bypasses_rate_limit():
    lim = CommandLimiter(max_abs_nm=10.0, max_rate_nm_per_s=100.0)
    for _ in range(200):
        lim.apply(1e-3, -8.0)
    out = lim.force_zero()
    assert out.torque_nm == 0.0 and out.forced_zero and lim.last_nm == 0.0
    assert lim.apply(1e-3, -8.0).torque_nm == pytest.approx(-0.1)


def test_limiter_rejects_bad_dt_and_config():
    lim = CommandLimiter(max_abs_nm=10.0, max_rate_nm_per_s=100.0)
    lim.apply(0.01, 1.0)
    for dt in (-1e-3, math.nan, math.inf):
        with pytest.raises(SafetyError):
            lim.apply(dt, 5.0)
    assert lim.last_nm == pytest.approx(1.0)
    for args in [(0.0, 1.0), (1.0, 0.0), (math.inf, 1.0), (1.0, math.nan), (-1.0, 1.0)]:
        with pytest.raises(ConfigError):
            CommandLimiter(*args)


_request = st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf]))


@settings(max_examples=300, deadline=None)
@given(
    max_abs=st.floats(1e-3, 1e3),
    max_rate=st.floats(1e-3, 1e6),
    steps=st.lists(
        st.tuples(st.floats(0.0, 10.0), _request, st.booleans()), min_size=1, max_size=60
    ),
)
def test_limiter_invariants(max_abs, max_rate, steps):
    lim = CommandLimiter(max_abs, max_rate)
    prev = 0.0
    for dt, request, force in steps:
        out = lim.force_zero() if force else lim.apply(dt, request)
        assert math.isfinite(out.torque_nm)
        assert abs(out.torque_nm) <= max_abs
        if force or not math.isfinite(request):
            assert out.torque_nm == 0.0
            assert out.forced_zero == force and out.non_finite == (not force)
        else:
            step = abs(out.torque_nm - prev)
            assert step <= max_rate * dt * (1.0 + 1e-12) + 1e-12 * max_abs
            assert out.clamped_abs == (abs(request) > max_abs)
            if not out.clamped_rate:
                assert out.torque_nm == max(-max_abs, min(max_abs, request))
        prev = out.torque_nm
