"""IMU synthesis: frame conventions, rigid-body accelerations, sensor error model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.errors import ConfigError
from gaitsim.gait_model import BodySegments, G
from gaitsim.imu_synthesis import (
    SENSORS,
    ImuErrorModel,
    ImuMounting,
    SensorErrors,
    SensorModel,
    draw_sensor_errors,
    ideal_vectors,
    rotation_about_axis,
    sagittal_readings,
)

angles = st.floats(-math.pi, math.pi)
STILL = (0.0, 0.0)


def still(theta: float) -> tuple[float, float, float]:
    return (theta, 0.0, 0.0)


def readings_at_rest(thigh: float, shank: float, pelvis: float):
    body = BodySegments.from_height(1.5)
    legs = ((still(thigh), still(shank)), (still(thigh), still(shank)))
    return sagittal_readings(STILL, still(pelvis), legs, body, ImuMounting(), math)


@given(thigh=angles, shank=angles, pelvis=angles)
def test_at_rest_the_accelerometer_reads_the_documented_gravity_vector(thigh, shank, pelvis):
    r = readings_at_rest(thigh, shank, pelvis)
    expected = {
        "thigh": (G * math.sin(thigh), G * math.cos(thigh), 0.0),
        "shank": (0.0, G * math.cos(shank), G * math.sin(shank)),
        "pelvis": (G * math.sin(pelvis), G * math.cos(pelvis), 0.0),
    }
    for (_, segment), (omega, fe, fn) in zip(SENSORS, r, strict=True):
        gyro, accel = ideal_vectors(segment, omega, fe, fn)
        assert gyro == (0.0, 0.0, 0.0)
        assert accel == pytest.approx(expected[segment], abs=1e-12)


@given(
    thigh=angles,
    shank=angles,
    pelvis=angles,
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: sum(x * x for x in a) > 1e-3),
    angle_deg=st.floats(0, 20),
)
def test_at_rest_accel_norm_is_one_g_for_any_pitch_and_misalignment(
    thigh, shank, pelvis, axis, angle_deg
):
    rotation = rotation_about_axis(axis, math.radians(angle_deg))
    errors = SensorErrors(rotation, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for (_, segment), (omega, fe, fn) in zip(
        SENSORS, readings_at_rest(thigh, shank, pelvis), strict=True
    ):
        _, accel = SensorModel(segment, errors, ImuErrorModel.ideal()).measure(omega, fe, fn, None)
        assert math.hypot(*accel) == pytest.approx(G, rel=1e-12)


def test_gyro_signs_follow_the_frame_conventions() -> None:
    # Thigh and pelvis z point right (= world +Z): gyro_z = +θ̇. Shank x points left: −θ̇.
    assert ideal_vectors("thigh", 2.0, 0.0, 0.0)[0] == (0.0, 0.0, 2.0)
    assert ideal_vectors("pelvis", 2.0, 0.0, 0.0)[0] == (0.0, 0.0, 2.0)
    assert ideal_vectors("shank", 2.0, 0.0, 0.0)[0] == (-2.0, 0.0, 0.0)


def test_swinging_thigh_feels_tangential_and_centripetal_acceleration() -> None:
    # Vertical thigh, hip fixed, swinging forward (θ̇ > 0) and speeding up (θ̈ > 0): the sensor
    # accelerates forward (anterior x) by d·θ̈ and towards the hip (proximal y) by d·θ̇².
    body = BodySegments.from_height(1.5)
    mounting = ImuMounting(thigh_fraction=0.5)
    d = 0.5 * body.thigh_m
    omega, alpha = 3.0, 10.0
    legs = (((0.0, omega, alpha), still(0.0)), (still(0.0), still(0.0)))
    (w, fe, fn) = sagittal_readings(STILL, still(0.0), legs, body, mounting, math)[0]
    assert w == omega
    assert fe == pytest.approx(d * alpha)
    assert fn == pytest.approx(G + d * omega * omega)


def _sinusoid(a: float, b: float, w: float, p: float):
    """x(t) = a + b·sin(w t + p) with exact derivatives, independent of the model's jets."""

    def f(t: float) -> tuple[float, float, float]:
        s, c = math.sin(w * t + p), math.cos(w * t + p)
        return (a + b * s, b * w * c, -b * w * w * s)

    return f


motion = st.tuples(
    st.floats(-0.5, 0.5), st.floats(0.0, 0.8), st.floats(1.0, 40.0), st.floats(0.0, 6.3)
)


@settings(max_examples=60)
@given(
    hip_x=motion,
    hip_y=motion,
    thigh=motion,
    shank=motion,
    pelvis=motion,
    fractions=st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(-0.2, 0.2)),
    t=st.floats(0.0, 2.0),
)
def test_accelerometer_is_the_second_derivative_of_the_sensor_position(
    hip_x, hip_y, thigh, shank, pelvis, fractions, t
):
    body = BodySegments.from_height(1.4)
    mounting = ImuMounting(*fractions)
    hx, hy = _sinusoid(*hip_x), _sinusoid(*hip_y)
    th, sh, pe = _sinusoid(*thigh), _sinusoid(*shank), _sinusoid(*pelvis)

    def positions(tt: float) -> list[tuple[float, float]]:
        x, y = hx(tt)[0], hy(tt)[0]
        a_t, a_s, a_p = th(tt)[0], sh(tt)[0], pe(tt)[0]
        d_t = mounting.thigh_fraction * body.thigh_m
        d_s = mounting.shank_fraction * body.shank_m
        kx, ky = x + body.thigh_m * math.sin(a_t), y - body.thigh_m * math.cos(a_t)
        thigh_p = (x + d_t * math.sin(a_t), y - d_t * math.cos(a_t))
        shank_p = (kx + d_s * math.sin(a_s), ky - d_s * math.cos(a_s))
        d_p = mounting.pelvis_offset_m
        pelvis_p = (x - d_p * math.sin(a_p), y + d_p * math.cos(a_p))
        return [thigh_p, shank_p, pelvis_p]

    h = 2e-5  # truncation ~h²·x''''/12 and round-off ~eps·x/h² both stay < 1e-5
    p0, pp, pm = positions(t), positions(t + h), positions(t - h)
    legs = ((th(t), sh(t)), (th(t), sh(t)))
    out = sagittal_readings((hx(t)[2], hy(t)[2]), pe(t), legs, body, mounting, math)
    for k, (reading, angle) in enumerate(zip((out[0], out[1], out[4]), (th, sh, pe), strict=True)):
        ax = (pp[k][0] - 2 * p0[k][0] + pm[k][0]) / h**2
        ay = (pp[k][1] - 2 * p0[k][1] + pm[k][1]) / h**2 + G
        c, s = math.cos(angle(t)[0]), math.sin(angle(t)[0])
        assert reading[0] == angle(t)[1]
        assert reading[1] == pytest.approx(ax * c + ay * s, abs=2e-3)
        assert reading[2] == pytest.approx(-ax * s + ay * c, abs=2e-3)


@given(
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: sum(x * x for x in a) > 1e-3),
    angle_deg=st.floats(0, 20),
)
def test_rotation_is_proper_with_the_requested_angle(axis, angle_deg) -> None:
    r = np.array(rotation_about_axis(axis, math.radians(angle_deg)))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    angle = math.degrees(math.acos(min(1.0, (np.trace(r) - 1) / 2)))
    assert angle == pytest.approx(angle_deg, abs=1e-5)


@pytest.mark.parametrize("segment", ["thigh", "shank", "pelvis"])
def test_sensor_model_is_rotation_plus_bias_plus_noise(segment) -> None:
    rng = np.random.default_rng(4)
    model = ImuErrorModel(gyro_noise_rad_s=0.01, accel_noise_m_s2=0.1, misalignment_deg=5.0)
    errors = draw_sensor_errors(model, rng)
    omega, fe, fn = 1.3, -2.0, 9.0
    noise = rng.standard_normal(6)
    gyro, accel = SensorModel(segment, errors, model).measure(omega, fe, fn, list(noise))
    ideal_g, ideal_a = ideal_vectors(segment, omega, fe, fn)
    r = np.array(errors.rotation)
    np.testing.assert_allclose(gyro, r @ ideal_g + errors.gyro_bias + 0.01 * noise[:3], atol=1e-12)
    np.testing.assert_allclose(accel, r @ ideal_a + errors.accel_bias + 0.1 * noise[3:], atol=1e-12)


def test_sensor_errors_are_seeded_and_scale_with_the_model() -> None:
    model = ImuErrorModel()
    a = draw_sensor_errors(model, np.random.default_rng(1))
    b = draw_sensor_errors(model, np.random.default_rng(1))
    c = draw_sensor_errors(model, np.random.default_rng(2))
    assert a == b
    assert a != c
    r = np.array(a.rotation)
    assert math.degrees(math.acos((np.trace(r) - 1) / 2)) == pytest.approx(1.0)
    ideal = draw_sensor_errors(ImuErrorModel.ideal(), np.random.default_rng(1))
    assert ideal.rotation == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    assert ideal.gyro_bias == (0.0, 0.0, 0.0) and ideal.accel_bias == (0.0, 0.0, 0.0)


def test_readings_vectorise_identically() -> None:
    body = BodySegments.from_height(1.5)
    t = np.linspace(0, 1, 11)
    thigh = (0.3 * np.sin(6 * t), 1.8 * np.cos(6 * t), -10.8 * np.sin(6 * t))
    shank = (0.2 * np.cos(6 * t), -1.2 * np.sin(6 * t), -7.2 * np.cos(6 * t))
    hip = (0.5 * np.sin(12 * t), 2.0 * np.cos(12 * t))
    vec = sagittal_readings(hip, thigh, ((thigh, shank), (shank, thigh)), body, ImuMounting(), np)
    for i in range(len(t)):
        th = tuple(float(x[i]) for x in thigh)
        sh = tuple(float(x[i]) for x in shank)
        sc = sagittal_readings(
            (float(hip[0][i]), float(hip[1][i])),
            th,
            ((th, sh), (sh, th)),
            body,
            ImuMounting(),
            math,
        )
        for s_read, v_read in zip(sc, vec, strict=True):
            assert s_read == pytest.approx([float(v[i]) for v in v_read], abs=1e-12)


@pytest.mark.parametrize(
    "factory",
    [
        lambda: ImuMounting(thigh_fraction=1.5),
        lambda: ImuMounting(shank_fraction=-0.1),
        lambda: ImuMounting(pelvis_offset_m=1.0),
        lambda: ImuErrorModel(gyro_noise_rad_s=-1.0),
        lambda: ImuErrorModel(accel_bias_m_s2=math.inf),
        lambda: ImuErrorModel(misalignment_deg=45.0),
        lambda: rotation_about_axis((0.0, 0.0, 0.0), 0.1),
    ],
)
def test_invalid_sensor_configuration_is_rejected(factory) -> None:
    with pytest.raises(ConfigError):
        factory()
