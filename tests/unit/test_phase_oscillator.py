"""Phase oscillator and thigh-angle filter on synthetic thigh signals with known phase."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from exolink.errors import ConfigError, DecodeError
from services.phase.oscillator import (
    InvalidPhaseOutputError,
    OscillatorParams,
    PhaseOscillator,
    PhaseOutput,
)
from services.phase.thigh_angle_filter import InvalidImuSampleError, ThighAngleFilter

FS_HZ = 200.0
G = 9.81
PEAK_PCT = OscillatorParams().peak_flexion_phase_pct


def thigh_from_phase(
    true_phase_pct: np.ndarray, stride_hz: np.ndarray, amp_rad: float, centre_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """θ = c + A·cos(α), α = 2π(φ − peak)/100: the thigh peaks at the oscillator's peak phase."""
    alpha = 2.0 * math.pi * (true_phase_pct - PEAK_PCT) / 100.0
    angle = centre_rad + amp_rad * np.cos(alpha)
    velocity = -amp_rad * 2.0 * math.pi * stride_hz * np.sin(alpha)
    return angle, velocity


def walk(
    duration_s: float, stride_hz: float | np.ndarray, amp_deg: float = 25.0, centre_deg: float = 5.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = int(round(duration_s * FS_HZ))
    t = np.arange(n) / FS_HZ
    f = np.broadcast_to(np.asarray(stride_hz, dtype=float), t.shape)
    cycles = np.concatenate([[0.0], np.cumsum(f[:-1] / FS_HZ)])  # phase-continuous
    true_phase = (100.0 * cycles) % 100.0
    angle, velocity = thigh_from_phase(
        true_phase, f, math.radians(amp_deg), math.radians(centre_deg)
    )
    return t, angle, velocity, true_phase


def run(osc: PhaseOscillator, t: np.ndarray, angle: np.ndarray, velocity: np.ndarray):
    out = [
        osc.update(float(a), float(b), float(c)) for a, b, c in zip(t, angle, velocity, strict=True)
    ]
    phase = np.array([o.phase_pct for o in out])
    standing = np.array([o.standing for o in out])
    confidence = np.array([o.confidence for o in out])
    return phase, standing, confidence


def forward_steps(phase: np.ndarray) -> np.ndarray:
    """Sample-to-sample phase change wrapped into [−50, 50)."""
    return (np.diff(phase) + 50.0) % 100.0 - 50.0


def test_clean_sinusoid_tracks_true_phase_after_convergence():
    # Amplitude and centre deliberately far from the initial trackers.
    t, angle, velocity, truth = walk(20.0, 0.8, amp_deg=15.0, centre_deg=12.0)
    osc = PhaseOscillator()
    phase, standing, confidence = run(osc, t, angle, velocity)
    settled = t > 8.0
    assert not standing[settled].any()
    assert osc.strides_seen >= 10
    r = np.corrcoef(phase[settled], truth[settled])[0, 1]
    assert r > 0.97, r
    err = (phase[settled] - truth[settled] + 50.0) % 100.0 - 50.0
    assert np.sqrt(np.mean(err**2)) < 2.0
    assert (confidence[settled] > 0.9).all()


def test_phase_increases_monotonically_during_steady_walking():
    t, angle, velocity, _ = walk(15.0, 1.0)
    phase, _, _ = run(PhaseOscillator(), t, angle, velocity)
    steps = forward_steps(phase[t > 5.0])
    assert (steps > -1e-9).all(), steps.min()
    # One stride per second at 200 Hz: 0.5 % per sample, so no step is a jump.
    assert steps.max() < 2.0
    assert 9 <= np.sum(np.diff(phase[t > 5.0]) < -50.0) <= 11  # one wrap per stride


def test_speed_change_is_followed():
    # 0.7 -> 1.3 strides/s over two seconds (a body cannot change speed in one sample).
    time_s = np.arange(int(30 * FS_HZ)) / FS_HZ
    stride_hz = np.interp(time_s, [0.0, 11.0, 13.0, 30.0], [0.7, 0.7, 1.3, 1.3])
    t, angle, velocity, truth = walk(30.0, stride_hz)
    phase, standing, _ = run(PhaseOscillator(), t, angle, velocity)
    assert not standing[t > 1.0].any()
    during = (t > 11.0) & (t < 16.0)
    assert np.corrcoef(phase[during], truth[during])[0, 1] > 0.9
    after = t > 16.0  # a few strides after the change
    assert np.corrcoef(phase[after], truth[after])[0, 1] > 0.99
    assert (forward_steps(phase[t > 6.0]) > -1e-9).all()


@pytest.mark.parametrize("stand_angle_deg", [0.0, 20.0, -10.0])
def test_stop_is_detected_within_one_second_and_phase_is_held(stand_angle_deg: float):
    rng = np.random.default_rng(1)
    t, angle, velocity, _ = walk(20.0, 1.0)
    stop_t, go_t = 8.0, 12.0
    stopped = (t >= stop_t) & (t < go_t)
    # Standing still, leg anywhere, with realistic sensor noise.
    angle = angle.copy()
    velocity = velocity.copy()
    angle[stopped] = math.radians(stand_angle_deg) + rng.normal(
        0.0, math.radians(0.3), stopped.sum()
    )
    velocity[stopped] = rng.normal(0.0, 0.03, stopped.sum())
    phase, standing, confidence = run(PhaseOscillator(), t, angle, velocity)

    assert not standing[(t > 2.0) & (t < stop_t)].any()
    first_standing = t[np.argmax(standing & (t >= stop_t))]
    latency_s = first_standing - stop_t
    assert 0.0 <= latency_s < 1.0, latency_s
    held = standing & (t >= stop_t) & (t < go_t)
    assert held.any() and (standing[(t > stop_t + 1.0) & (t < go_t)]).all()
    assert np.ptp(phase[held]) == 0.0
    assert (confidence[held] == 0.0).all()

    resumed = t[np.argmax(~standing & (t >= go_t))]
    assert resumed - go_t < 1.0
    assert not standing[t > go_t + 1.0].any()


def test_standing_from_power_on_is_reported():
    rng = np.random.default_rng(2)
    t = np.arange(int(3 * FS_HZ)) / FS_HZ
    angle = math.radians(3.0) + rng.normal(0.0, math.radians(0.3), t.size)
    velocity = rng.normal(0.0, 0.03, t.size)
    _, standing, confidence = run(PhaseOscillator(), t, angle, velocity)
    assert standing.all()
    assert (confidence == 0.0).all()


def test_bad_samples_are_rejected_and_state_held():
    t, angle, velocity, _ = walk(6.0, 1.0)
    osc = PhaseOscillator()
    last = None
    for a, b, c in zip(t, angle, velocity, strict=True):
        last = osc.update(float(a), float(b), float(c))
    assert last is not None and not last.standing
    for bad in [
        (7.0, math.nan, 0.0),
        (7.0, 0.1, math.inf),
        (math.nan, 0.1, 0.0),
        (1.0, 0.1, 0.0),
        (7.0, 10.0, 0.0),
        (7.0, 0.1, 1e6),
    ]:
        out = osc.update(*bad)
        assert out.phase_pct == last.phase_pct
        assert out.standing == last.standing
        assert out.confidence == 0.0
    # And it carries on normally afterwards.
    nxt = osc.update(float(t[-1]) + 1.0 / FS_HZ, float(angle[0]), float(velocity[0]))
    assert nxt.confidence > 0.0


def test_first_sample_invalid_gives_safe_default():
    out = PhaseOscillator().update(0.0, math.nan, math.nan)
    assert out == PhaseOutput(0.0, True, 0.0)


def test_params_are_validated():
    with pytest.raises(ConfigError):
        OscillatorParams(stop_radius=0.6, resume_radius=0.5)
    with pytest.raises(ConfigError):
        OscillatorParams(peak_flexion_phase_pct=100.0)
    with pytest.raises(ConfigError):
        OscillatorParams(tracker_weight=math.nan)
    for phase, confidence in [(100.0, 1.0), (-0.1, 1.0), (math.nan, 0.0), (50.0, 1.5)]:
        with pytest.raises(InvalidPhaseOutputError):
            PhaseOutput(phase, False, confidence)


_any_float = st.floats(allow_nan=True, allow_infinity=True)
_sample = st.tuples(
    st.one_of(st.floats(0.0, 0.5), _any_float),  # time step (or garbage)
    st.one_of(st.floats(-1.5, 1.5), _any_float),
    st.one_of(st.floats(-10.0, 10.0), _any_float),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(_sample, min_size=1, max_size=200))
def test_output_is_always_valid_and_nan_never_propagates(samples):
    osc = PhaseOscillator()
    t = 0.0
    prev = None
    for dt, angle, velocity in samples:
        t_in = t + dt if math.isfinite(dt) else dt
        out = osc.update(t_in, angle, velocity)
        assert math.isfinite(out.phase_pct) and 0.0 <= out.phase_pct < 100.0
        assert 0.0 <= out.confidence <= 1.0
        if not all(math.isfinite(v) for v in (t_in, angle, velocity)):
            assert out.confidence == 0.0
            if prev is not None:
                assert (out.phase_pct, out.standing) == (prev.phase_pct, prev.standing)
        if math.isfinite(t_in) and t_in >= t:
            t = t_in
        prev = out


# --- thigh angle filter ---------------------------------------------------------------


def _accel(theta: float, extra_x: float = 0.0) -> tuple[float, float, float]:
    return (G * math.sin(theta) + extra_x, G * math.cos(theta), 0.0)


def test_filter_initialises_from_accelerometer():
    f = ThighAngleFilter()
    assert f.update(0.01, (0.0, 0.0, 0.0), _accel(math.radians(17.0))) == pytest.approx(
        math.radians(17.0)
    )


@pytest.mark.parametrize("cutoff_hz", [0.05, 0.5])
def test_filter_error_on_walking_thigh_is_the_low_passed_tilt_error(cutoff_hz: float):
    """A swinging thigh: the gyro is exact, the accelerometer also feels the swing.

    Rigid-body model of an IMU r below the hip: a_x = g·sin θ + r·θ̈, a_y = g·cos θ + r·θ̇².
    A complementary filter passes the tilt error through 1/(1 + s·τ), so its own error
    must be exactly that low-passed error (a lower cutoff trades it for gyro-bias offset).
    """
    dt = 1.0 / FS_HZ
    t = np.arange(int(40 * FS_HZ)) * dt
    w = 2.0 * math.pi * 1.0
    amp, centre, lever = math.radians(25.0), math.radians(5.0), 0.2
    theta = centre + amp * np.cos(w * t)
    rate = -amp * w * np.sin(w * t)
    accel_rate = -amp * w * w * np.cos(w * t)
    a_x = G * np.sin(theta) + lever * accel_rate
    a_y = G * np.cos(theta) + lever * rate**2
    tilt_error = np.arctan2(a_x, a_y) - theta
    f = ThighAngleFilter(cutoff_hz=cutoff_hz)
    est = np.array(
        [f.update(dt, (0.0, 0.0, rate[i]), (a_x[i], a_y[i], 0.0)) for i in range(t.size)]
    )
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    # The continuous-time first-order low-pass, simulated independently by scipy.
    _, predicted, _ = signal.lsim(([1.0], [tau, 1.0]), tilt_error, t, X0=[tilt_error[0] * tau])
    settled = t > 30.0
    err = (est - theta)[settled]
    assert np.abs(err - predicted[settled]).max() < 0.05 * np.abs(err).max()
    if cutoff_hz <= 0.05:
        assert math.degrees(np.abs(err).max()) < 2.0


def test_filter_rejects_gyro_bias_drift():
    dt = 1.0 / FS_HZ
    f = ThighAngleFilter(cutoff_hz=0.5)
    theta = math.radians(10.0)
    for _ in range(int(60 * FS_HZ)):
        est = f.update(dt, (0.0, 0.0, 0.05), _accel(theta))  # 0.05 rad/s bias, still leg
    # Steady-state error of a complementary filter is bias·τ = 0.05/(2π·0.5) ≈ 0.016 rad.
    assert abs(est - theta) < 0.02


def test_filter_rejects_bad_samples_and_keeps_state():
    f = ThighAngleFilter()
    f.update(0.01, (0.0, 0.0, 0.0), _accel(0.2))
    before = f.angle_rad
    for dt, gyro, accel in [
        (0.01, (0.0, 0.0, math.nan), _accel(0.2)),
        (0.01, (0.0, 0.0, 0.0), (math.inf, 9.8, 0.0)),
        (0.0, (0.0, 0.0, 0.0), _accel(0.2)),
        (-0.01, (0.0, 0.0, 0.0), _accel(0.2)),
        (0.01, (0.0, 0.0, 1e9), _accel(0.2)),
        (0.01, (0.0, 0.0), _accel(0.2)),
    ]:
        with pytest.raises(InvalidImuSampleError) as info:
            f.update(dt, gyro, accel)
        assert isinstance(info.value, DecodeError)
        assert f.angle_rad == before
    with pytest.raises(ConfigError):
        ThighAngleFilter(cutoff_hz=0.0)
