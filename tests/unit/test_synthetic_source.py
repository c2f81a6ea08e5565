"""Synthetic gait source: reproducibility, ground truth, stop/start, physical consistency."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.errors import ConfigError
from gaitsim.gait_model import G, stride_frequency_hz
from gaitsim.synthetic_source import (
    SENSORS,
    GaitCommand,
    GaitParams,
    ImuErrorModel,
    SyntheticGaitSource,
    generate,
)

IDEAL = ImuErrorModel.ideal()
SIDES = ("left", "right")


def as_arrays(samples) -> dict[str, np.ndarray]:
    """Stack step() samples with the key names of generate()."""
    out = {
        "t_s": np.array([s.t_s for s in samples]),
        "index": np.array([s.index for s in samples]),
        "speed_mps": np.array([s.speed_mps for s in samples]),
    }
    for side, segment in SENSORS:
        out[f"{side}_{segment}_gyro"] = np.array([s.imu[(side, segment)].gyro for s in samples])
        out[f"{side}_{segment}_accel"] = np.array([s.imu[(side, segment)].accel for s in samples])
    for side in SIDES:
        for field, key in (
            ("phase_pct", "phase_pct"),
            ("walking", "walking"),
            ("stride_index", "stride_index"),
            ("heel_strike", "heel_strike"),
            ("knee_angle_rad", "knee_angle_rad"),
            ("knee_velocity_rad_s", "knee_velocity_rad_s"),
            ("thigh_angle_rad", "thigh_angle_rad"),
        ):
            out[f"{side}_{key}"] = np.array([getattr(s.truth[side], field) for s in samples])
    return out


def assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray], atol: float = 1e-9) -> None:
    for key, value in a.items():
        other = b[key]
        if value.dtype == bool or np.issubdtype(value.dtype, np.integer):
            np.testing.assert_array_equal(value, other, err_msg=key)
        else:
            np.testing.assert_allclose(value, other, rtol=0, atol=atol, err_msg=key)


STOP_AND_SPEED = (GaitCommand(2.0, "stop", duration_s=1.0), GaitCommand(4.5, "speed", value=1.5))


def walking_intervals(walking: np.ndarray, t: np.ndarray) -> list[tuple[float, float]]:
    """(first standing sample, first walking sample after it) times of each standing run."""
    change = np.diff(np.concatenate(([0], (~walking).astype(int), [0])))
    starts = np.flatnonzero(change == 1)
    ends = np.flatnonzero(change == -1)  # exclusive
    dt = t[1] - t[0]
    return [(t[a], t[b - 1] + dt) for a, b in zip(starts, ends, strict=True)]


# --- reproducibility ----------------------------------------------------------------------
def test_step_and_generate_give_the_same_samples() -> None:
    params = GaitParams(speed_mps=1.1)
    src = SyntheticGaitSource(params, 250.0, seed=3, timeline=STOP_AND_SPEED)
    streamed = as_arrays([src.step() for _ in range(2000)])
    batch = generate(params, 8.0, 250.0, seed=3, timeline=STOP_AND_SPEED)
    assert_same(streamed, batch)


def test_mixing_step_and_step_many_continues_one_stream() -> None:
    params = GaitParams()
    a = SyntheticGaitSource(params, 200.0, seed=8, timeline=STOP_AND_SPEED)
    first = as_arrays([a.step() for _ in range(300)])
    middle = a.step_many(700)
    last = as_arrays([a.step() for _ in range(300)])
    b = SyntheticGaitSource(params, 200.0, seed=8, timeline=STOP_AND_SPEED).step_many(1300)
    for key in first:
        joined = np.concatenate([first[key], middle[key], last[key]])
        assert_same({key: joined}, {key: b[key]})
    assert a.index == 1300


def test_same_seed_same_samples_different_seed_different() -> None:
    params = GaitParams()
    a = generate(params, 6.0, 200.0, seed=11, timeline=STOP_AND_SPEED)
    b = generate(params, 6.0, 200.0, seed=11, timeline=STOP_AND_SPEED)
    c = generate(params, 6.0, 200.0, seed=12, timeline=STOP_AND_SPEED)
    assert_same(a, b, atol=0.0)
    assert not np.allclose(a["left_thigh_accel"], c["left_thigh_accel"])
    # the seed also drives the gait itself, not just the sensor noise
    assert not np.array_equal(a["left_heel_strike"], c["left_heel_strike"])
    ideal_a = generate(params, 6.0, 200.0, seed=11, imu_errors=IDEAL)
    ideal_c = generate(params, 6.0, 200.0, seed=12, imu_errors=IDEAL)
    assert not np.allclose(ideal_a["left_knee_angle_rad"], ideal_c["left_knee_angle_rad"])


def test_sample_fields_are_plain_python_values() -> None:
    src = SyntheticGaitSource(GaitParams(), 500.0)
    for k in range(3):
        sample = src.step()
        assert sample.index == k and sample.t_s == k / 500.0
        assert set(sample.imu) == set(SENSORS)
        assert set(sample.truth) == set(SIDES)
        for imu in sample.imu.values():
            assert all(type(x) is float for x in imu.gyro + imu.accel)
        for truth in sample.truth.values():
            assert type(truth.phase_pct) is float and type(truth.knee_angle_rad) is float
            assert type(truth.walking) is bool and type(truth.stride_index) is int
        assert type(sample.speed_mps) is float


# --- ground-truth phase -------------------------------------------------------------------
scenario = st.fixed_dictionaries(
    {
        "speed": st.floats(0.3, 2.0),
        "height": st.floats(0.9, 2.0),
        "pattern": st.sampled_from(["normal", "crouch"]),
        "seed": st.integers(0, 2**31),
        "stop_at": st.floats(1.0, 6.0),
        "stop_for": st.floats(1.0, 3.0),
    }
)


@settings(max_examples=25, deadline=None)
@given(sc=scenario)
def test_phase_is_linear_within_strides_and_wraps_at_heel_strike(sc) -> None:
    params = GaitParams(speed_mps=sc["speed"], height_m=sc["height"], pattern=sc["pattern"])
    timeline = [GaitCommand(sc["stop_at"], "stop", duration_s=sc["stop_for"])]
    d = generate(params, 14.0, 200.0, sc["seed"], timeline, imu_errors=IDEAL)
    for side in SIDES:
        phase, walking = d[f"{side}_phase_pct"], d[f"{side}_walking"]
        hs, stride = d[f"{side}_heel_strike"], d[f"{side}_stride_index"]
        assert np.array_equal(np.isnan(phase), ~walking)
        assert np.all((phase[walking] >= 0) & (phase[walking] < 100))
        both = walking[1:] & walking[:-1]
        step = np.diff(phase)
        same = both & (stride[1:] == stride[:-1])
        assert np.all(step[same] > 0), "phase must rise within a stride"
        assert np.all(hs[1:][both & ~same]), "a new stride starts with a heel strike"
        assert np.all(step[both & ~same] < -90), "phase wraps from ~100 to ~0"
        # linear in time: constant increment within each stride
        for k in np.unique(stride[1:][same]):
            inc = step[same & (stride[1:] == k)]
            assert np.ptp(inc) < 1e-9
        # heel-strike samples of walking strides start near 0
        starts = hs & walking
        assert np.all(phase[starts] < 3.0)


def test_contralateral_heel_strike_is_half_a_stride_later() -> None:
    d = generate(GaitParams(), 60.0, 500.0, seed=4, imu_errors=IDEAL)
    at_right_hs = d["left_phase_pct"][d["right_heel_strike"] & d["left_walking"]]
    assert np.all(np.abs(at_right_hs - 50.0) < 4.0)
    assert abs(np.mean(at_right_hs) - 50.0) < 1.0


def stride_times(d: dict[str, np.ndarray], side: str, rate: float) -> np.ndarray:
    """Exact stride times from the phase slope (100 % per stride, linear in time)."""
    phase, stride = d[f"{side}_phase_pct"], d[f"{side}_stride_index"]
    same = (stride[1:] == stride[:-1]) & ~np.isnan(phase[1:]) & ~np.isnan(phase[:-1])
    inc = np.diff(phase)[same]
    ids = stride[1:][same]
    return np.array([100.0 / (rate * inc[ids == k].mean()) for k in np.unique(ids)])


def test_stride_time_variability_is_about_the_documented_cv() -> None:
    d = generate(GaitParams(), 300.0, 100.0, seed=6, imu_errors=IDEAL)
    for side in SIDES:
        times = stride_times(d, side, 100.0)
        assert len(times) > 250
        cv = times.std(ddof=1) / times.mean()
        assert 0.012 < cv < 0.018, cv
        assert times.mean() == pytest.approx(1.0 / stride_frequency_hz(1.0, 1.55), rel=0.01)


@given(v1=st.floats(0.3, 2.3), dv=st.floats(0.15, 1.0), h=st.floats(0.9, 2.0))
@settings(max_examples=15, deadline=None)
def test_faster_walking_has_shorter_strides(v1, dv, h) -> None:
    v2 = min(v1 + dv, 2.5)
    slow = generate(GaitParams(speed_mps=v1, height_m=h), 20.0, 100.0, 1, imu_errors=IDEAL)
    fast = generate(GaitParams(speed_mps=v2, height_m=h), 20.0, 100.0, 1, imu_errors=IDEAL)
    assert stride_times(fast, "left", 100.0).mean() < stride_times(slow, "left", 100.0).mean()


def test_speed_command_changes_cadence_and_reported_speed() -> None:
    timeline = [GaitCommand(10.0, "speed", value=1.8)]
    d = generate(GaitParams(speed_mps=0.7), 20.0, 200.0, 2, timeline, imu_errors=IDEAL)
    t = d["t_s"]
    assert d["speed_mps"][t < 10.0] == pytest.approx(0.7)
    assert d["speed_mps"][t > 11.0] == pytest.approx(1.8)
    assert np.all(np.diff(d["speed_mps"]) >= -1e-12)  # smooth monotone ramp, no overshoot
    hs = t[d["left_heel_strike"]]
    before = np.diff(hs[hs < 10.0]).mean()
    after = np.diff(hs[hs > 12.0]).mean()
    assert after < 0.8 * before


# --- stops --------------------------------------------------------------------------------
@settings(max_examples=20, deadline=None)
@given(sc=scenario)
def test_stop_stands_still_for_the_duration_then_walks_again(sc) -> None:
    rate = 200.0
    params = GaitParams(speed_mps=sc["speed"], height_m=sc["height"], pattern=sc["pattern"])
    t_stop, duration = sc["stop_at"], sc["stop_for"]
    timeline = [GaitCommand(t_stop, "stop", duration_s=duration)]
    d = generate(params, t_stop + duration + 6.0, rate, sc["seed"], timeline, imu_errors=IDEAL)
    t = d["t_s"]
    step_time = 0.5 / stride_frequency_hz(sc["speed"], sc["height"])
    gyros = np.concatenate([d[f"{s}_{g}_gyro"] for s, g in SENSORS], axis=1)
    still = np.all(gyros == 0.0, axis=1) & (d["speed_mps"] == 0.0)
    # Every sensor is exactly still for the requested duration (one interval).
    assert still.sum() / rate == pytest.approx(duration, abs=2.0 / rate)
    first_still = t[still][0]
    # the last heel strike comes within one (possibly long) step, then ≤ 0.5 s of deceleration
    assert t_stop < first_still <= t_stop + 1.25 * step_time + 0.5 + 1.0 / rate
    last_heel_strikes = []
    for side in SIDES:
        walking = d[f"{side}_walking"]
        runs = walking_intervals(walking, t)
        assert walking[0] and walking[-1]
        assert len(runs) == 1, runs
        start, end = runs[0]
        assert t_stop <= start <= first_still + 1.0 / rate
        # standing = (decel ≤ 0.5 s for one leg) + duration + re-acceleration to a heel strike
        assert duration + 0.5 * step_time <= end - start <= duration + 0.5 + 3.0 * step_time
        # accelerometers read exactly 1 g while still, whatever the posture
        for s, g in SENSORS:
            norms = np.linalg.norm(d[f"{s}_{g}_accel"][still], axis=1)
            np.testing.assert_allclose(norms, G, rtol=1e-9)
        # the leg restarts with a real heel strike
        assert d[f"{side}_heel_strike"][np.searchsorted(t, end - 0.5 / rate)]
        last_heel_strikes.append(start)
    # decelerating to standstill takes at most 0.5 s after the first leg's last heel strike
    assert 0.0 < first_still - min(last_heel_strikes) <= 0.5 + 1.0 / rate


def test_default_noise_keeps_standstill_accel_within_one_percent_of_g() -> None:
    d = generate(GaitParams(speed_mps=0.0), 5.0, 500.0, seed=9)
    for s, g in SENSORS:
        norm = np.linalg.norm(d[f"{s}_{g}_accel"], axis=1)
        assert abs(norm.mean() - G) < 0.01 * G
        assert np.percentile(np.abs(norm - G), 95) < 0.02 * G


def test_start_from_standing_with_zero_initial_speed() -> None:
    timeline = [GaitCommand(2.0, "speed", value=1.2)]
    d = generate(GaitParams(speed_mps=0.0), 8.0, 200.0, 5, timeline, imu_errors=IDEAL)
    t = d["t_s"]
    standing = t < 2.0
    for side in SIDES:
        assert not d[f"{side}_walking"][standing].any()
        assert np.isnan(d[f"{side}_phase_pct"][standing]).all()
        assert d[f"{side}_walking"][t > 4.0].all()
    assert np.all(d["speed_mps"][standing] == 0.0)
    assert d["speed_mps"][t > 4.0] == pytest.approx(1.2)
    np.testing.assert_allclose(np.linalg.norm(d["left_thigh_accel"][standing], axis=1), G)


def test_zero_speed_command_stands_until_a_new_speed() -> None:
    timeline = [GaitCommand(2.0, "speed", value=0.0), GaitCommand(6.0, "speed", value=1.0)]
    d = generate(GaitParams(speed_mps=1.3), 10.0, 200.0, 5, timeline, imu_errors=IDEAL)
    t = d["t_s"]
    for side in SIDES:
        runs = walking_intervals(d[f"{side}_walking"], t)
        assert len(runs) == 1
        assert 2.0 <= runs[0][0] < 3.5 and 6.0 < runs[0][1] < 8.0
    forever = generate(GaitParams(), 10.0, 200.0, 5, [GaitCommand(2.0, "speed", value=0.0)])
    assert not forever["left_walking"][forever["t_s"] > 3.5].any()


# --- physical consistency -----------------------------------------------------------------
def cumulative_trapezoid(y: np.ndarray, dt: float) -> np.ndarray:
    return np.concatenate(([0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * dt)))


@pytest.mark.parametrize("pattern", ["normal", "crouch"])
def test_gyro_integrates_back_to_the_segment_angles(pattern) -> None:
    rate = 500.0
    timeline = [*STOP_AND_SPEED, GaitCommand(9.0, "speed", value=0.6)]
    d = generate(GaitParams(pattern=pattern), 14.0, rate, 2, timeline, imu_errors=IDEAL)
    for side in SIDES:
        thigh, shank = d[f"{side}_thigh_angle_rad"], d[f"{side}_shank_angle_rad"]
        from_gyro = thigh[0] + cumulative_trapezoid(d[f"{side}_thigh_gyro"][:, 2], 1 / rate)
        assert np.abs(from_gyro - thigh).max() < math.radians(0.05)
        from_gyro = shank[0] + cumulative_trapezoid(-d[f"{side}_shank_gyro"][:, 0], 1 / rate)
        assert np.abs(from_gyro - shank).max() < math.radians(0.05)
        knee = d[f"{side}_knee_angle_rad"]
        np.testing.assert_allclose(thigh - shank, knee, atol=1e-12)
        rate_from_angle = np.gradient(knee, 1 / rate)
        assert np.abs(rate_from_angle - d[f"{side}_knee_velocity_rad_s"])[1:-1].max() < 0.02
    pelvis = d["pelvis_angle_rad"]
    from_gyro = pelvis[0] + cumulative_trapezoid(d["center_pelvis_gyro"][:, 2], 1 / rate)
    assert np.abs(from_gyro - pelvis).max() < math.radians(0.05)


@pytest.fixture(scope="module")
def fine_walk():
    """1 kHz walk with a stop and a speed change, error-free, plus the source for geometry."""
    src = SyntheticGaitSource(
        GaitParams(speed_mps=1.2), 1000.0, 1, STOP_AND_SPEED, imu_errors=IDEAL
    )
    return src, src.step_many(8000)


@pytest.mark.parametrize("sensor", [("left", "thigh"), ("right", "shank"), ("center", "pelvis")])
def test_accelerometer_matches_the_motion_of_its_mounting_point(fine_walk, sensor) -> None:
    # Rebuild the sensor's world position from the truth angles and the hip path, take its
    # second difference, and compare with what the accelerometer reports.
    src, d = fine_walk
    dt = 1.0 / src.rate_hz
    x = cumulative_trapezoid(d["hip_forward_velocity_mps"], dt)
    y = d["hip_vertical_m"].copy()
    side, segment = sensor
    if segment == "pelvis":
        theta = d["pelvis_angle_rad"]
        r = src.mounting.pelvis_offset_m
        px, py = x - r * np.sin(theta), y + r * np.cos(theta)
    else:
        thigh = d[f"{side}_thigh_angle_rad"]
        theta = d[f"{side}_{segment}_angle_rad"]
        if segment == "thigh":
            r = src.mounting.thigh_fraction * src.body.thigh_m
        else:
            x = x + src.body.thigh_m * np.sin(thigh)
            y = y - src.body.thigh_m * np.cos(thigh)
            r = src.mounting.shank_fraction * src.body.shank_m
        px, py = x + r * np.sin(theta), y - r * np.cos(theta)
    ax = (px[2:] - 2 * px[1:-1] + px[:-2]) / dt**2
    ay = (py[2:] - 2 * py[1:-1] + py[:-2]) / dt**2 + G
    c, s = np.cos(theta[1:-1]), np.sin(theta[1:-1])
    f_anterior, f_proximal = ax * c + ay * s, -ax * s + ay * c
    accel = d[f"{side}_{segment}_accel"][1:-1]
    if segment == "shank":  # z anterior, y proximal, x lateral (left)
        measured_anterior, lateral = accel[:, 2], accel[:, 0]
    else:  # x anterior, y proximal, z lateral (right)
        measured_anterior, lateral = accel[:, 0], accel[:, 2]
    assert np.abs(measured_anterior - f_anterior).max() < 0.03
    assert np.abs(accel[:, 1] - f_proximal).max() < 0.03
    assert np.all(lateral == 0.0)


def test_noise_and_bias_statistics_match_the_error_model() -> None:
    model = ImuErrorModel(
        gyro_noise_rad_s=0.01,
        accel_noise_m_s2=0.1,
        gyro_bias_rad_s=0.02,
        accel_bias_m_s2=0.0,
        misalignment_deg=0.0,
    )
    src = SyntheticGaitSource(GaitParams(speed_mps=0.0), 500.0, 3, imu_errors=model)
    d = src.step_many(5000)
    for key in SENSORS:
        gyro = d[f"{key[0]}_{key[1]}_gyro"]
        np.testing.assert_allclose(
            gyro.mean(axis=0), src.sensor_errors[key].gyro_bias, atol=4 * 0.01 / math.sqrt(5000)
        )
        np.testing.assert_allclose(gyro.std(axis=0), 0.01, rtol=0.05)
        np.testing.assert_allclose(d[f"{key[0]}_{key[1]}_accel"].std(axis=0), 0.1, rtol=0.05)
    biases = [src.sensor_errors[k].gyro_bias for k in SENSORS]
    assert len(set(biases)) == len(SENSORS)


def test_crouch_walks_with_more_knee_flexion() -> None:
    normal = generate(GaitParams(), 10.0, 100.0, 1, imu_errors=IDEAL)
    crouch = generate(GaitParams(pattern="crouch"), 10.0, 100.0, 1, imu_errors=IDEAL)
    assert crouch["left_knee_angle_rad"].min() > normal["left_knee_angle_rad"].min() + 0.25


# --- validation and cost ------------------------------------------------------------------
@pytest.mark.parametrize(
    "factory",
    [
        lambda: SyntheticGaitSource(GaitParams(), rate_hz=5.0),
        lambda: SyntheticGaitSource(GaitParams(), seed=-1),
        lambda: SyntheticGaitSource(GaitParams(), seed=1.5),  # type: ignore[arg-type]
        lambda: SyntheticGaitSource({"speed_mps": 1.0}),  # type: ignore[arg-type]
        lambda: SyntheticGaitSource(
            GaitParams(),
            timeline=[GaitCommand(3, "stop", duration_s=1), GaitCommand(1, "stop", duration_s=1)],
        ),
        lambda: GaitCommand(1.0, "speed"),
        lambda: GaitCommand(1.0, "speed", value=3.0),
        lambda: GaitCommand(1.0, "speed", value=1.0, duration_s=2.0),
        lambda: GaitCommand(1.0, "stop"),
        lambda: GaitCommand(1.0, "stop", duration_s=0.0),
        lambda: GaitCommand(-1.0, "stop", duration_s=1.0),
        lambda: GaitCommand(1.0, "jump", value=1.0),  # type: ignore[arg-type]
        lambda: generate(GaitParams(), 0.0),
        lambda: SyntheticGaitSource(GaitParams()).step_many(0),
    ],
)
def test_invalid_inputs_raise_config_error(factory) -> None:
    with pytest.raises(ConfigError):
        factory()


def test_step_is_cheap_enough_for_500_hz() -> None:
    # Reported cost is ~70 µs of CPU per step on the development box; the bound here only
    # guards against regressions large enough to break real-time streaming at 500 Hz.
    src = SyntheticGaitSource(GaitParams(), 500.0, timeline=STOP_AND_SPEED)
    for _ in range(200):
        src.step()
    best = math.inf
    for _ in range(5):
        start = time.process_time()
        for _ in range(500):
            src.step()
        best = min(best, (time.process_time() - start) / 500)
    assert best < 400e-6, f"step() costs {best * 1e6:.0f} µs"


def test_step_block_gives_exactly_the_samples_of_step() -> None:
    params = GaitParams(speed_mps=1.2)
    streamed = SyntheticGaitSource(params, 500.0, seed=4, timeline=STOP_AND_SPEED)
    blocks = SyntheticGaitSource(params, 500.0, seed=4, timeline=STOP_AND_SPEED)
    one = [streamed.step() for _ in range(1500)]
    other = blocks.step_block(700) + [blocks.step()] + blocks.step_block(799)
    for a, b in zip(one, other, strict=True):
        assert (a.index, a.t_s, a.speed_mps) == (b.index, b.t_s, b.speed_mps)
        assert a.imu == b.imu
        for side in a.truth:
            x, y = a.truth[side], b.truth[side]
            assert (x.walking, x.stride_index, x.heel_strike) == (
                y.walking,
                y.stride_index,
                y.heel_strike,
            )
            assert (x.knee_angle_rad, x.knee_velocity_rad_s, x.thigh_angle_rad) == (
                y.knee_angle_rad,
                y.knee_velocity_rad_s,
                y.thigh_angle_rad,
            )
            assert x.phase_pct == y.phase_pct or (
                x.phase_pct != x.phase_pct and y.phase_pct != y.phase_pct
            )
