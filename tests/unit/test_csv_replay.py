"""CSV replay: IMU synthesis from recorded angles, ground truth, column maps, real data."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from exolink.config import load_config
from exolink.errors import ConfigError
from gaitsim.csv_replay import (
    GAIT_REAL_COLUMNS,
    THIGH_CROSSING_STEP_FRACTION,
    ColumnMap,
    CsvReplaySource,
    speed_from_stride_frequency,
    thigh_crossings,
)
from gaitsim.gait_model import REFERENCE_HEIGHT_M, REFERENCE_SPEED_MPS, G
from gaitsim.imu_synthesis import SENSORS, ImuErrorModel
from gaitsim.synthetic_source import GaitParams, generate
from offline.gait.calibration_plot import compare
from services.imu_bridge import sources
from tests.csv_files import write_csv

IDEAL = ImuErrorModel.ideal()
SYNTH_MAP = {
    "left": {"thigh_pitch": "thigh_lt", "shank_pitch": "shank_lt", "phase": "phase_lt"},
    "right": {"thigh_pitch": "thigh_rt", "shank_pitch": "shank_rt", "phase": "phase_rt"},
    "pelvis_pitch": "pelvis",
}


def angles_csv(path: Path, data: dict[str, np.ndarray]) -> Path:
    """A recording of a synthetic walk: angles in degrees and the true phase."""
    cols = {"time_s": data["t_s"]}
    for side, tag in (("left", "lt"), ("right", "rt")):
        cols[f"thigh_{tag}"] = np.degrees(data[f"{side}_thigh_angle_rad"])
        cols[f"shank_{tag}"] = np.degrees(data[f"{side}_shank_angle_rad"])
        cols[f"phase_{tag}"] = data[f"{side}_phase_pct"]
    cols["pelvis"] = np.degrees(data["pelvis_angle_rad"])
    return write_csv(path, cols)


@pytest.fixture(scope="module")
def synthetic_round_trip(tmp_path_factory):
    """A 200 Hz synthetic recording replayed at 500 Hz, and the model itself at 500 Hz."""
    params = GaitParams(speed_mps=1.0, height_m=1.55)
    low = generate(params, 20.0, 200.0, seed=4, imu_errors=IDEAL)
    high = generate(params, 20.0, 500.0, seed=4, imu_errors=IDEAL)
    path = angles_csv(tmp_path_factory.mktemp("csv") / "walk.csv", low)
    replay = CsvReplaySource(path, SYNTH_MAP, 500.0, imu_errors=IDEAL, height_m=1.55).arrays()
    n = len(replay["t_s"])
    return replay, {k: v[:n] for k, v in high.items()}


def test_replayed_gyro_is_the_analytic_angle_rate(synthetic_round_trip) -> None:
    replay, model = synthetic_round_trip
    for side, segment in SENSORS:
        err = replay[f"{side}_{segment}_gyro"] - model[f"{side}_{segment}_gyro"]
        assert np.abs(err).max() < 2e-3, (side, segment)  # rad/s; cubic-spline error only


def test_replayed_accelerometer_matches_the_model_away_from_the_ends(synthetic_round_trip):
    replay, model = synthetic_round_trip
    inner = (replay["t_s"] > 1.5) & (replay["t_s"] < 18.5)  # the hip envelope ramps at ends
    for side, segment in SENSORS:
        err = (replay[f"{side}_{segment}_accel"] - model[f"{side}_{segment}_accel"])[inner]
        # the only difference is the hip clock: a spline through the thighs' crossings vs
        # the model's
        assert np.sqrt(np.mean(err**2)) < 0.15, (side, segment)
        assert np.abs(err).max() < 0.5, (side, segment)


def test_replayed_truth_matches_the_model(synthetic_round_trip) -> None:
    replay, model = synthetic_round_trip
    for side in ("left", "right"):
        d = (replay[f"{side}_phase_pct"] - model[f"{side}_phase_pct"] + 50) % 100 - 50
        # heel strikes are known to the nearest 200 Hz sample: ≤ 5 ms ≈ 0.5 % of a stride
        assert np.nanmax(np.abs(d)) < 0.6
        assert np.array_equal(replay[f"{side}_walking"], model[f"{side}_walking"])
        np.testing.assert_allclose(
            replay[f"{side}_knee_angle_rad"], model[f"{side}_knee_angle_rad"], atol=1e-6
        )
        hs_replay = np.flatnonzero(replay[f"{side}_heel_strike"])
        hs_model = np.flatnonzero(model[f"{side}_heel_strike"])
        assert len(hs_replay) == len(hs_model)
        assert np.abs(hs_replay - hs_model).max() <= 3  # samples at 500 Hz
    speed = replay["speed_mps"][(replay["t_s"] > 2) & (replay["t_s"] < 18)]
    assert speed == pytest.approx(1.0, abs=0.05)  # cadence law inverted


@pytest.mark.parametrize("speed", [0.5, 1.0, 2.0])
def test_thighs_cross_where_the_replay_assumes_in_the_synthetic_walker(speed) -> None:
    data = generate(
        GaitParams(speed_mps=speed, height_m=1.55), 20.0, 500.0, seed=3, imu_errors=IDEAL
    )
    t = data["t_s"]
    crossings = thigh_crossings(t, data["left_thigh_angle_rad"], data["right_thigh_angle_rad"])
    strikes = np.sort(np.concatenate([t[data["left_heel_strike"]], t[data["right_heel_strike"]]]))
    k = np.searchsorted(strikes, crossings) - 1
    inner = (k >= 0) & (k < len(strikes) - 1)
    k = k[inner]
    fraction = (crossings[inner] - strikes[k]) / (strikes[k + 1] - strikes[k])
    assert len(fraction) > 15  # one crossing per step
    assert np.mean(fraction) == pytest.approx(THIGH_CROSSING_STEP_FRACTION, abs=0.005)
    assert np.std(fraction) < 0.01


def test_thigh_crossings_ignore_noise_while_the_thighs_are_parallel() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0, 10.0, 0.005)
    walking = t < 5.0
    swing = np.where(walking, 0.4 * np.sin(2 * np.pi * t), 0.0)  # one stride per second
    left = swing + rng.normal(0, 0.01, len(t))
    right = -swing + rng.normal(0, 0.01, len(t))
    got = thigh_crossings(t, left, right)
    # two crossings per stride while walking (the first half-swing sets the side), then none
    assert got == pytest.approx(np.arange(1, 10) * 0.5, abs=0.01)


def test_replayed_imu_signals_do_not_depend_on_the_heel_contact_labels(shared, tmp_path):
    """The default hip clock comes from the angles, so moving every heel strike by 20 ms
    changes the truth but not one IMU reading (with the contact clock it would)."""
    path = real_file(shared)
    names = path.read_text().splitlines()[0].split(",")
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    for col in ("contact_lt", "contact_rt", "phase_lt", "phase_rt", "stride_lt", "stride_rt"):
        i = names.index(col)
        table[:, i] = np.roll(table[:, i], 4)  # 4 samples at 200 Hz
    moved = tmp_path / "moved.csv"
    np.savetxt(moved, table, delimiter=",", header=",".join(names), comments="", fmt="%.10g")
    for clock, same in (("thighs", True), ("contacts", False)):
        a = CsvReplaySource(path, None, 500.0, hip_clock=clock).arrays()
        b = CsvReplaySource(moved, None, 500.0, hip_clock=clock).arrays()
        assert not np.allclose(
            np.nan_to_num(a["left_phase_pct"]), np.nan_to_num(b["left_phase_pct"])
        )
        for side, segment in SENSORS:
            key = f"{side}_{segment}_accel"
            assert np.allclose(a[key], b[key], atol=1e-6) is same, (clock, key)
            np.testing.assert_allclose(
                a[f"{side}_{segment}_gyro"], b[f"{side}_{segment}_gyro"], atol=1e-6
            )


def test_an_unknown_hip_clock_is_rejected(tmp_path) -> None:
    data = generate(GaitParams(), 1.0, 100.0, seed=0)
    path = angles_csv(tmp_path / "w.csv", data)
    with pytest.raises(ConfigError, match="hip_clock"):
        CsvReplaySource(path, SYNTH_MAP, hip_clock="heel")


def test_still_recording_reads_gravity_in_the_documented_frames(tmp_path) -> None:
    t = np.arange(0, 2.0, 0.01)
    th, sh = math.radians(20.0), math.radians(-10.0)
    path = write_csv(
        tmp_path / "still.csv",
        {
            "t": t,
            "a": np.full_like(t, th),
            "b": np.full_like(t, sh),
            "c": np.full_like(t, th),
            "d": np.full_like(t, sh),
        },
    )
    cm = {
        "time": "t",
        "angle_unit": "rad",
        "left": {"thigh_pitch": "a", "shank_pitch": "b"},
        "right": {"thigh_pitch": "c", "shank_pitch": "d"},
    }
    d = CsvReplaySource(path, cm, 100.0, imu_errors=IDEAL).arrays()
    np.testing.assert_allclose(
        d["left_thigh_accel"], [[G * math.sin(th), G * math.cos(th), 0]] * len(d["t_s"]), atol=1e-9
    )
    np.testing.assert_allclose(
        d["right_shank_accel"], [[0, G * math.cos(sh), G * math.sin(sh)]] * len(d["t_s"]), atol=1e-9
    )
    np.testing.assert_allclose(d["center_pelvis_accel"], [[0, G, 0]] * len(d["t_s"]), atol=1e-9)
    assert np.abs(d["left_thigh_gyro"]).max() < 1e-12
    # no phase, no contact: nothing is walking, knee = thigh − shank
    assert not d["left_walking"].any() and np.isnan(d["left_phase_pct"]).all()
    assert d["left_knee_angle_rad"] == pytest.approx(th - sh)
    assert (d["left_stride_index"] == -1).all() and not d["left_heel_strike"].any()


def test_custom_map_with_contacts_negation_and_yaml(tmp_path) -> None:
    fs = 100.0
    t = np.arange(0, 6.0, 1 / fs)
    phase_true = (t % 1.0) * 100.0  # one stride per second, heel strikes at whole seconds
    thigh = 0.3 * np.cos(2 * np.pi * t)
    contact = np.where(phase_true < 60.0, 1.0, 0.0)
    path = write_csv(
        tmp_path / "mine.csv",
        {
            "sec": t,
            "hipL": -np.degrees(thigh),
            "kneeL": np.degrees(thigh) + 5,
            "footL": contact,
            "hipR": -np.degrees(thigh),
            "kneeR": np.degrees(thigh) + 5,
            "footR": contact,
        },
    )
    yaml_path = tmp_path / "map.yaml"
    yaml_path.write_text(
        "time: sec\ncontact_threshold: 0.5\n"
        "left: {thigh_pitch: -hipL, shank_pitch: -kneeL, contact: footL}\n"
        "right: {thigh_pitch: -hipR, shank_pitch: -kneeR, contact: footR}\n"
    )
    src = CsvReplaySource(path, yaml_path, 200.0, imu_errors=IDEAL)
    d = src.arrays()
    np.testing.assert_allclose(
        d["left_thigh_angle_rad"], 0.3 * np.cos(2 * np.pi * d["t_s"]), atol=1e-4
    )
    assert d["left_thigh_gyro"][:, 2] == pytest.approx(
        -0.6 * np.pi * np.sin(2 * np.pi * d["t_s"]), abs=2e-3
    )
    # heel strikes at rising edges (t = 1..5 s), phase linear between them, NaN outside
    assert d["t_s"][d["left_heel_strike"]] == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0])
    walking = d["left_walking"]
    assert d["t_s"][walking].min() == pytest.approx(1.0) and d["t_s"][walking].max() < 5.0
    np.testing.assert_allclose(
        d["left_phase_pct"][walking], (d["t_s"][walking] % 1.0) * 100, atol=1e-6
    )
    assert d["left_stride_index"][d["t_s"] >= 5.0].min() == 4


def test_loop_keeps_time_and_strides_increasing(tmp_path) -> None:
    data = generate(GaitParams(), 4.0, 100.0, seed=2, imu_errors=IDEAL)
    path = angles_csv(tmp_path / "w.csv", data)
    once = CsvReplaySource(path, SYNTH_MAP, 100.0)
    assert [once.step() is not None for _ in range(once.n)] == [True] * once.n
    assert once.step() is None
    looped = CsvReplaySource(path, SYNTH_MAP, 100.0, loop=True)
    samples = [looped.step() for _ in range(3 * looped.n)]
    t = np.array([s.t_s for s in samples])
    assert np.all(np.diff(t) > 0) and t[-1] == pytest.approx((3 * looped.n - 1) / 100.0)
    strides = np.array([s.truth["left"].stride_index for s in samples])
    assert np.all(np.diff(strides) >= 0) and strides[-1] > 2 * strides[looped.n - 1]


def test_noise_is_seeded_and_step_matches_arrays(tmp_path) -> None:
    data = generate(GaitParams(), 3.0, 200.0, seed=2, imu_errors=IDEAL)
    path = angles_csv(tmp_path / "w.csv", data)
    a = CsvReplaySource(path, SYNTH_MAP, 250.0, seed=1)
    b = CsvReplaySource(path, SYNTH_MAP, 250.0, seed=1).arrays()
    c = CsvReplaySource(path, SYNTH_MAP, 250.0, seed=2).arrays()
    np.testing.assert_array_equal(a.arrays()["left_shank_accel"], b["left_shank_accel"])
    assert not np.allclose(b["left_shank_accel"], c["left_shank_accel"])
    for k in range(a.n):
        s = a.step()
        assert s.index == k and s.t_s == b["t_s"][k]
        assert s.imu[("right", "thigh")].gyro == tuple(b["right_thigh_gyro"][k])
        assert s.truth["left"].phase_pct == b["left_phase_pct"][k] or (
            math.isnan(s.truth["left"].phase_pct) and math.isnan(b["left_phase_pct"][k])
        )


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda c: c.pop("thigh_lt"), "no column 'thigh_lt'"),
        (lambda c: c["shank_rt"].__setitem__(7, np.nan), "not finite"),
        (lambda c: c["time_s"].__setitem__(3, 0.0), "strictly increasing"),
    ],
)
def test_broken_recordings_fail_loudly(tmp_path, mutate, match) -> None:
    data = generate(GaitParams(), 1.0, 100.0, seed=0)
    cols = {"time_s": data["t_s"].copy()}
    for side, tag in (("left", "lt"), ("right", "rt")):
        cols[f"thigh_{tag}"] = np.degrees(data[f"{side}_thigh_angle_rad"])
        cols[f"shank_{tag}"] = np.degrees(data[f"{side}_shank_angle_rad"])
    mutate(cols)
    path = write_csv(tmp_path / "bad.csv", cols)
    cm = {
        side: {"thigh_pitch": f"thigh_{tag}", "shank_pitch": f"shank_{tag}"}
        for side, tag in (("left", "lt"), ("right", "rt"))
    }
    with pytest.raises(ConfigError, match=match):
        CsvReplaySource(path, cm)


@pytest.mark.parametrize(
    "tree",
    [
        {"left": {"thigh_pitch": "a", "shank_pitch": "b"}},  # no right leg
        {"left": {"thigh_pitch": "a"}, "right": {"thigh_pitch": "a", "shank_pitch": "b"}},
        {
            "left": {"thigh_pitch": "a", "shank_pitch": "b", "ankle": "c"},
            "right": {"thigh_pitch": "a", "shank_pitch": "b"},
        },
        {"time": "t", "units": "deg", "left": {}, "right": {}},
        {
            "angle_unit": "grad",
            "left": {"thigh_pitch": "a", "shank_pitch": "b"},
            "right": {"thigh_pitch": "a", "shank_pitch": "b"},
        },
    ],
)
def test_bad_column_maps_are_rejected(tree) -> None:
    with pytest.raises(ConfigError):
        ColumnMap.from_mapping(tree)


def test_cadence_law_inversion_recovers_the_reference_walker() -> None:
    assert speed_from_stride_frequency(1 / 1.127, REFERENCE_HEIGHT_M) == pytest.approx(
        REFERENCE_SPEED_MPS, rel=1e-9
    )


# --- the real recordings ------------------------------------------------------------------
def real_file(shared: Path, name: str = "healthy_young") -> Path:
    return shared / "data" / "gait-real" / f"{name}.csv"


def test_gait_real_default_map_reproduces_the_file_truth(shared) -> None:
    path = real_file(shared)
    src = CsvReplaySource(path, None, 500.0, imu_errors=IDEAL, height_m=REFERENCE_HEIGHT_M)
    d = src.arrays()
    raw = np.genfromtxt(path, delimiter=",", names=True)
    # output times that are also recorded samples: every 10 ms
    common = np.flatnonzero(
        np.isclose((d["t_s"] * 100) % 1, 0) | np.isclose((d["t_s"] * 100) % 1, 1)
    )
    rows = np.rint(d["t_s"][common] * 200).astype(int)
    for side, tag in (("left", "lt"), ("right", "rt")):
        phase = raw[f"phase_{tag}"][rows]
        got = d[f"{side}_phase_pct"][common]
        assert np.array_equal(np.isnan(got), np.isnan(phase))
        np.testing.assert_allclose(got[~np.isnan(phase)], phase[~np.isnan(phase)], atol=1e-3)
        np.testing.assert_allclose(
            np.degrees(d[f"{side}_knee_angle_rad"][common]),
            raw[f"knee_flexion_{tag}_deg"][rows],
            atol=1e-9,
        )
        ok = raw[f"stride_{tag}"][rows] >= 0
        assert np.array_equal(d[f"{side}_stride_index"][common][ok], raw[f"stride_{tag}"][rows][ok])
    # README: 44 left and 45 right heel strikes
    assert d["left_heel_strike"].sum() == 44 and d["right_heel_strike"].sum() == 45
    # speed by the cadence law at the calibration height ≈ the calibration speed
    assert d["speed_mps"].max() == pytest.approx(REFERENCE_SPEED_MPS, abs=0.02)
    # pelvis pitch = −lumbar flexion
    np.testing.assert_allclose(
        np.degrees(d["pelvis_angle_rad"][common]), -raw["lumbar_flexion_deg"][rows], atol=1e-9
    )


def test_gait_real_replay_from_config_streams_gait_samples(shared) -> None:
    cfg = load_config(
        overrides=[
            "imu_bridge.source=csv",
            f"imu_bridge.csv_path={real_file(shared, 'healthy_old')}",
            "imu_bridge.rate_hz=500",
        ]
    )
    source = sources.open_source(cfg)
    assert source.columns == GAIT_REAL_COLUMNS and source.rate_hz == 500.0
    samples = [source.step() for _ in range(1000)]
    assert all(set(s.imu) == set(SENSORS) and set(s.truth) == {"left", "right"} for s in samples)
    # thigh gyro z is the rate of the recorded thigh pitch
    gz = np.array([s.imu[("left", "thigh")].gyro[2] for s in samples])
    th = np.array([s.truth["left"].thigh_angle_rad for s in samples])
    assert np.corrcoef(gz[1:-1], np.gradient(th, 1 / 500.0)[1:-1])[0, 1] > 0.99


def test_synthetic_mean_curves_correlate_with_healthy_young(shared) -> None:
    cmp = compare([real_file(shared)], duration_s=40.0)
    for joint in ("thigh", "knee"):
        assert cmp.r(cmp.normal, joint) >= 0.9, joint
    assert cmp.real[0].toe_off_pct == pytest.approx(60.5, abs=1.5)  # stance ≈ 60 %
    # the crouch pattern visibly differs: more knee flexion in stance
    stance = slice(10, 50)
    extra = cmp.crouch.mean["knee"][stance] - cmp.real[0].mean["knee"][stance]
    assert extra.mean() > 15.0
