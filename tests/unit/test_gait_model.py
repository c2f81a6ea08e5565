"""Gait model: calibration against real data, speed/size laws, analytic derivatives."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.errors import ConfigError
from gaitsim import gait_model as gm
from gaitsim.synthetic_source import GaitParams, ImuErrorModel, generate


def shared_dir() -> Path:
    """The read-only shared folder: $EXO_SHARED_DIR, else the repo's sibling ../shared."""
    env = os.environ.get("EXO_SHARED_DIR")
    return Path(env) if env else Path(__file__).parents[2] / ".." / "shared"


HEALTHY_YOUNG = shared_dir() / "data" / "gait-real" / "healthy_young.csv"
needs_data = pytest.mark.skipif(
    not HEALTHY_YOUNG.is_file(),
    reason=f"real gait data not found at {HEALTHY_YOUNG} (set EXO_SHARED_DIR)",
)


def phase_average(phase: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Mean of values in 100 one-percent phase bins (NaN phase excluded)."""
    ok = ~np.isnan(phase)
    bins = np.floor(phase[ok]).astype(int)
    return np.bincount(bins, values[ok], 100) / np.bincount(bins, None, 100)


@pytest.fixture(scope="module")
def real_means() -> dict[str, np.ndarray]:
    data = np.genfromtxt(HEALTHY_YOUNG, delimiter=",", names=True)
    out = {}
    for joint, col in (("thigh", "thigh_pitch_{}_deg"), ("knee", "knee_flexion_{}_deg")):
        out[joint] = np.mean(
            [phase_average(data[f"phase_{s}"], data[col.format(s)]) for s in ("lt", "rt")], axis=0
        )
    return out


@needs_data
def test_fit_coefficients_reproduces_the_stored_constants() -> None:
    fitted = gm.fit_coefficients(HEALTHY_YOUNG)
    assert fitted["thigh"] == pytest.approx(gm.THIGH_FOURIER, abs=2e-6)
    assert fitted["knee"] == pytest.approx(gm.KNEE_FOURIER, abs=2e-6)


@needs_data
@pytest.mark.parametrize("speed", [0.6, 1.0, 1.6])
def test_generated_mean_curves_correlate_with_healthy_young(real_means, speed) -> None:
    d = generate(GaitParams(speed_mps=speed), 40.0, 200.0, seed=1)
    for joint, key in (("thigh", "thigh_angle_rad"), ("knee", "knee_angle_rad")):
        sim = np.mean(
            [
                phase_average(d[f"{s}_phase_pct"], np.rad2deg(d[f"{s}_{key}"]))
                for s in ("left", "right")
            ],
            axis=0,
        )
        r = np.corrcoef(sim, real_means[joint])[0, 1]
        assert r >= 0.9, f"{joint} at {speed} m/s: r={r:.3f}"


@needs_data
def test_reference_walk_matches_real_range_of_motion(real_means) -> None:
    # At the calibration's Froude speed the synthetic curves should match the data in
    # amplitude too, not just in shape.
    height = 1.55
    v = gm.REFERENCE_FROUDE_SPEED * math.sqrt(gm.G * gm.HIP_HEIGHT_PER_HEIGHT * height)
    d = generate(
        GaitParams(speed_mps=v, height_m=height),
        40.0,
        200.0,
        seed=2,
        imu_errors=ImuErrorModel.ideal(),
    )
    for joint, key in (("thigh", "thigh_angle_rad"), ("knee", "knee_angle_rad")):
        sim = phase_average(d["left_phase_pct"], np.rad2deg(d[f"left_{key}"]))
        rom_sim = sim.max() - sim.min()
        rom_real = real_means[joint].max() - real_means[joint].min()
        assert rom_sim == pytest.approx(rom_real, rel=0.08), joint


def test_reference_speed_is_unit_rom_scale() -> None:
    leg = gm.HIP_HEIGHT_PER_HEIGHT * gm.REFERENCE_HEIGHT_M
    for law in (gm.THIGH_ROM, gm.KNEE_ROM):
        assert law.jet((gm.REFERENCE_SPEED_MPS, 0.0, 0.0), leg, math)[0] == pytest.approx(1.0)


def test_adult_cadence_law_at_reference_height() -> None:
    for v in (0.5, 1.0, 1.5):
        f = gm.stride_frequency_hz(v, gm.REFERENCE_HEIGHT_M)
        assert f == pytest.approx(0.55 + 0.35 * v)


@given(
    v1=st.floats(0.05, 2.5),
    v2=st.floats(0.05, 2.5),
    h=st.floats(0.8, 2.2),
)
def test_cadence_rises_with_speed_and_falls_with_height(v1, v2, h) -> None:
    lo, hi = sorted((v1, v2))
    if hi - lo > 1e-6:
        assert gm.stride_frequency_hz(hi, h) > gm.stride_frequency_hz(lo, h)
    assert gm.stride_frequency_hz(lo, min(h + 0.1, 2.2)) <= gm.stride_frequency_hz(lo, h)


@given(v=st.floats(0.0, 2.5), vd=st.floats(-2, 2), vdd=st.floats(-5, 5), h=st.floats(0.8, 2.2))
def test_rom_law_is_bounded_increasing_and_its_jet_is_the_chain_rule(v, vd, vdd, h) -> None:
    leg = gm.HIP_HEIGHT_PER_HEIGHT * h
    for law in (gm.THIGH_ROM, gm.KNEE_ROM):
        s0, s1, s2 = law.jet((v, vd, vdd), leg, math)
        assert law.s0 <= s0 < law.smax
        eps = 1e-5
        up = law.jet((v + eps, 0, 0), leg, math)[0]
        down = law.jet((v - eps, 0, 0), leg, math)[0]
        ds = (up - down) / (2 * eps)
        dds = (up - 2 * s0 + down) / eps**2
        assert ds > 0
        assert s1 == pytest.approx(ds * vd, abs=1e-6)
        assert s2 == pytest.approx(dds * vd * vd + ds * vdd, abs=1e-3)


@settings(max_examples=60)
@given(phase=st.floats(-3.0, 3.0))
def test_fourier_derivatives_match_finite_differences(phase) -> None:
    shape = gm.GaitShape.for_pattern(gm.PATTERNS["normal"])
    h = 1e-5
    (f, df, ddf), (g, dg, ddg) = gm.eval_curve_pair(shape.pair, phase, math)
    (fp, _, _), (gp, _, _) = gm.eval_curve_pair(shape.pair, phase + h, math)
    (fm, _, _), (gmn, _, _) = gm.eval_curve_pair(shape.pair, phase - h, math)
    assert df == pytest.approx((fp - fm) / (2 * h), abs=1e-5)
    assert dg == pytest.approx((gp - gmn) / (2 * h), abs=1e-5)
    assert ddf == pytest.approx((fp - 2 * f + fm) / h**2, abs=2e-2)
    assert ddg == pytest.approx((gp - 2 * g + gmn) / h**2, abs=2e-2)


def test_fourier_pair_equals_plain_series_and_vectorises() -> None:
    shape = gm.GaitShape.for_pattern(gm.PATTERNS["normal"])
    phases = np.linspace(0.0, 1.0, 37)
    (f, _, _), (g, _, _) = gm.eval_curve_pair(shape.pair, phases, np)

    def series(c: tuple[float, ...], p: np.ndarray) -> np.ndarray:
        n = np.arange(1, (len(c) - 1) // 2 + 1)[:, None]
        a = np.asarray(c[1::2])[:, None]
        b = np.asarray(c[2::2])[:, None]
        return c[0] + (a * np.cos(2 * np.pi * n * p) + b * np.sin(2 * np.pi * n * p)).sum(0)

    np.testing.assert_allclose(
        f + gm.THIGH_FOURIER[0], series(gm.THIGH_FOURIER, phases), atol=1e-12
    )
    np.testing.assert_allclose(g + gm.KNEE_FOURIER[0], series(gm.KNEE_FOURIER, phases), atol=1e-12)
    scalar = [gm.eval_curve_pair(shape.pair, float(p), math)[0][0] for p in phases]
    np.testing.assert_allclose(f, scalar, atol=1e-12)


def test_standing_posture_when_envelope_is_zero() -> None:
    shape = gm.GaitShape.for_pattern(gm.PATTERNS["normal"])
    curve = (0.3, 2.0, -9.0)
    angle = gm.joint_angle(shape.thigh, curve, (1.1, 0.2, 0.0), (0.0, 0.0, 0.0))
    assert angle == (pytest.approx(gm.THIGH_STAND_RAD), 0.0, 0.0)


def test_crouch_pattern_flexes_the_knee() -> None:
    normal = gm.GaitShape.for_pattern(gm.PATTERNS["normal"])
    crouch = gm.GaitShape.for_pattern(gm.PATTERNS["crouch"])
    assert crouch.knee.walk_mean > normal.knee.walk_mean + math.radians(15)
    assert crouch.knee.stand > normal.knee.stand + math.radians(15)


def test_smoothstep_endpoints_are_exact() -> None:
    assert gm.smoothstep5(0.0) == (0.0, 0.0, 0.0)
    assert gm.smoothstep5(1.0) == (1.0, 0.0, 0.0)  # ramps must land exactly


def test_segment_lengths_follow_winter() -> None:
    body = gm.BodySegments.from_height(1.6)
    assert body.thigh_m == pytest.approx(0.245 * 1.6)
    assert body.shank_m == pytest.approx(0.246 * 1.6)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"speed_mps": -0.1},
        {"speed_mps": 2.6},
        {"speed_mps": math.nan},
        {"height_m": 0.5},
        {"height_m": 2.5},
        {"mass_kg": 5.0},
        {"mass_kg": 200.0},
        {"pattern": "hopping"},
    ],
)
def test_gait_params_reject_impossible_values(kwargs) -> None:
    with pytest.raises(ConfigError):
        GaitParams(**kwargs)


def test_gait_params_are_frozen() -> None:
    params = GaitParams()
    with pytest.raises(AttributeError):
        params.speed_mps = 2.0  # type: ignore[misc]
