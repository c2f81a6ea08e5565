"""CSV replay of partial recordings: one leg, thigh only, no truth, NaN gaps, other rates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exolink.config import load_config
from exolink.errors import ConfigError
from exolink.messages import GaitTruth, ImuFrame
from gaitsim.csv_replay import (
    ColumnMap,
    CsvReplaySource,
    lone_thigh_crossings,
    thigh_crossings,
)
from gaitsim.imu_synthesis import SENSORS
from gaitsim.synthetic_source import GaitParams, generate
from services.imu_bridge import sources
from tests.csv_files import write_csv

TAGS = {"left": "lt", "right": "rt"}
COLUMNS = ("thigh", "shank", "contact", "phase")


@pytest.fixture(scope="module")
def walk() -> dict[str, np.ndarray]:
    """Columns of an 8-s synthetic walk at 200 Hz in the gait-real layout."""
    data = generate(GaitParams(speed_mps=1.0), 8.0, 200.0, seed=5)
    cols = {"time_s": data["t_s"]}
    for side, tag in TAGS.items():
        phase = data[f"{side}_phase_pct"]
        cols[f"thigh_pitch_{tag}_deg"] = np.degrees(data[f"{side}_thigh_angle_rad"])
        cols[f"shank_pitch_{tag}_deg"] = np.degrees(data[f"{side}_shank_angle_rad"])
        cols[f"contact_{tag}"] = np.where(np.nan_to_num(phase, nan=99.0) < 60.0, 1000.0, 0.0)
        cols[f"phase_{tag}"] = phase
    return cols


def column(kind: str, tag: str) -> str:
    return {"thigh": "thigh_pitch_{}_deg", "shank": "shank_pitch_{}_deg"}.get(
        kind, kind + "_{}"
    ).format(tag)


def partial(walk: dict[str, np.ndarray], state: dict[tuple[str, str], str]) -> dict:
    """The walk with each (side, kind) column ``kept``, ``absent`` or ``nan``."""
    cols = dict(walk)
    for (side, kind), how in state.items():
        name = column(kind, TAGS[side])
        if how == "absent":
            del cols[name]
        elif how == "nan":
            cols[name] = np.full_like(cols[name], np.nan)
    return cols


STATES = st.fixed_dictionaries(
    {(side, kind): st.sampled_from(("kept", "absent", "nan")) for side in TAGS for kind in COLUMNS}
)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(state=STATES)
def test_any_subset_of_columns_replays_what_it_has_and_no_more(walk, tmp_path, state) -> None:
    path = write_csv(tmp_path / "partial.csv", partial(walk, state))
    has = {key: how == "kept" for key, how in state.items()}
    if not (has[("left", "thigh")] or has[("right", "thigh")]):
        with pytest.raises(ConfigError, match="nothing to replay.*time_s"):
            CsvReplaySource(path, None, 200.0)
        return
    full = CsvReplaySource(write_csv(tmp_path / "full.csv", walk), None, 200.0).arrays()
    src = CsvReplaySource(path, None, 200.0)
    d = src.arrays()
    for side in TAGS:
        expect = {
            "thigh": has[(side, "thigh")],
            "shank": has[(side, "thigh")] and has[(side, "shank")],
        }
        for segment, present in expect.items():
            mask = d[f"{side}_{segment}_present"]
            assert mask.all() if present else not mask.any(), (side, segment)
            gyro = d[f"{side}_{segment}_gyro"]
            if present:  # the gyro is the angle rate: the same as from the full file
                np.testing.assert_array_equal(gyro, full[f"{side}_{segment}_gyro"])
            else:
                assert np.isnan(gyro).all() and np.isnan(d[f"{side}_{segment}_accel"]).all()
        assert set(src.leg_data[side].segments) == {k for k, v in expect.items() if v}
        truth = has[(side, "phase")] or has[(side, "contact")]
        assert d[f"{side}_walking"].any() == truth
        assert (src.leg_data[side].truth is not None) == truth
        if not expect["thigh"]:
            assert np.isnan(d[f"{side}_thigh_angle_rad"]).all()
    # streaming drops the sensors the arrays mark absent, as a dropout fault does
    sample = src.step()
    assert set(sample.imu) == {key for key in SENSORS if d[f"{key[0]}_{key[1]}_present"][0]}


def test_one_leg_thigh_only_streams_from_the_bridge_without_the_absent_sensors(
    walk, tmp_path
) -> None:
    cols = {"time_s": walk["time_s"], "thigh_pitch_lt_deg": walk["thigh_pitch_lt_deg"]}
    cols["phase_lt"] = walk["phase_lt"]
    path = write_csv(tmp_path / "left_thigh.csv", cols)
    cfg = load_config(
        overrides=["imu_bridge.source=csv", f"imu_bridge.csv_path={path}", "imu_bridge.rate_hz=500"]
    )
    source = sources.open_source(cfg)
    samples = [source.step() for _ in range(600)]
    assert all(set(s.imu) == {("left", "thigh"), ("center", "pelvis")} for s in samples)
    assert not any(math.isnan(v) for s in samples for v in s.imu[("left", "thigh")].gyro)
    assert math.isnan(samples[0].truth["right"].phase_pct)
    # what the node publishes: the frame marks the other sensors absent
    s = samples[-1]
    frame = ImuFrame.from_sensors(s.t_s, {k: (v.gyro, v.accel) for k, v in s.imu.items()})
    assert frame.reading("left", "thigh") is not None
    assert all(frame.reading(*key) is None for key in SENSORS if key not in s.imu)
    # ... and every leg's truth is a valid GaitTruth: no knee in the file streams a knee
    # held straight (the arrays keep NaN)
    for sample in samples:
        for side, truth in sample.truth.items():
            GaitTruth.decode(
                GaitTruth(
                    side=side,
                    walking=truth.walking,
                    phase_pct=truth.phase_pct,
                    knee_angle_rad=truth.knee_angle_rad,
                    knee_velocity_rad_s=truth.knee_velocity_rad_s,
                    thigh_angle_rad=truth.thigh_angle_rad,
                    sim_time_s=sample.t_s,
                ).encode()
            )
    assert samples[0].truth["left"].knee_angle_rad == 0.0


def test_short_nan_gaps_are_bridged_and_long_ones_read_as_absent(walk, tmp_path) -> None:
    full = CsvReplaySource(write_csv(tmp_path / "full.csv", walk), None, 200.0).arrays()
    cols = {k: v.copy() for k, v in walk.items()}
    cols["shank_pitch_rt_deg"][400:404] = np.nan  # 4 samples = 20 ms
    cols["thigh_pitch_lt_deg"][800:900] = np.nan  # 0.5 s
    src = CsvReplaySource(write_csv(tmp_path / "gaps.csv", cols), None, 200.0)
    d = src.arrays()
    assert d["right_shank_present"].all()
    near = slice(395, 410)
    np.testing.assert_allclose(
        d["right_shank_angle_rad"][near],
        full["right_shank_angle_rad"][near],
        atol=math.radians(0.5),
    )
    gap = ~d["left_thigh_present"]
    t = d["t_s"]
    assert t[gap].min() > t[799] and t[gap].max() < t[900] and gap.sum() == 100
    # the left shank rides on the left thigh: absent with it; the rest is untouched
    np.testing.assert_array_equal(d["left_shank_present"], d["left_thigh_present"])
    assert (
        np.isnan(d["left_thigh_gyro"][gap]).all() and np.isnan(d["left_knee_angle_rad"][gap]).all()
    )
    assert d["right_thigh_present"].all()
    for k in range(len(t)):
        sample = src.step()
        assert (("left", "thigh") in sample.imu) == d["left_thigh_present"][k]


@pytest.mark.parametrize("factor", [0.5, 5.0])
def test_other_input_rates_are_read_from_the_time_column(walk, tmp_path, factor) -> None:
    """100 Hz (every second row) and 1000 Hz (spline-upsampled) versions of one walk
    replay to the same angles and truth as the 200 Hz original."""
    t = walk["time_s"]
    if factor < 1:
        cols = {k: v[::2] for k, v in walk.items()}
    else:
        from scipy.interpolate import CubicSpline

        t_hi = np.arange(round(t[-1] * 1000) + 1) / 1000.0
        cols = {"time_s": t_hi}
        src_rows = np.clip(np.searchsorted(t, t_hi + 1e-9) - 1, 0, len(t) - 1)
        for name, values in walk.items():
            if name.startswith(("thigh", "shank")):
                cols[name] = CubicSpline(t, values)(t_hi)
            elif name.startswith("contact"):
                cols[name] = values[src_rows]
    src = CsvReplaySource(write_csv(tmp_path / "rate.csv", cols), None, 500.0)
    base = CsvReplaySource(write_csv(tmp_path / "base.csv", walk), None, 500.0).arrays()
    assert src.source_rate_hz == pytest.approx(200.0 * factor)
    n = min(src.n, len(base["t_s"]))  # the files end a sample apart
    d = {k: v[:n] for k, v in src.arrays().items()}
    base = {k: v[:n] for k, v in base.items()}
    inner = (d["t_s"] > 0.5) & (d["t_s"] < 7.0)
    for side in TAGS:
        err = d[f"{side}_thigh_angle_rad"][inner] - base[f"{side}_thigh_angle_rad"][inner]
        assert np.abs(err).max() < math.radians(0.5 if factor < 1 else 1e-3)
        dp = (d[f"{side}_phase_pct"] - base[f"{side}_phase_pct"] + 50) % 100 - 50
        both = inner & ~np.isnan(dp)
        assert both.sum() > 0.7 * inner.sum() and np.abs(dp[both]).max() < 1.5


@pytest.mark.parametrize(
    "time, match",
    [
        (lambda t: np.concatenate((t[:10], t[9:])), "strictly increasing.*rows \\[12\\]"),
        (lambda t: np.cumsum(np.random.default_rng(0).uniform(0.001, 0.02, len(t))), "rate"),
        (lambda t: t * 1000.0, "outside .* Hz"),
    ],
)
def test_an_unresolvable_time_column_names_the_file_and_the_problem(
    walk, tmp_path, time, match
) -> None:
    cols = {k: v[: len(walk["time_s"])] for k, v in walk.items()}
    t = time(walk["time_s"])
    cols = {k: np.resize(v, len(t)) for k, v in cols.items()}
    cols["time_s"] = t
    path = write_csv(tmp_path / "clock.csv", cols)
    with pytest.raises(ConfigError, match=match) as err:
        CsvReplaySource(path, None, 200.0)
    assert "clock.csv" in str(err.value)


def test_no_time_column_says_what_the_layout_is(walk, tmp_path) -> None:
    cols = {k: v for k, v in walk.items() if k != "time_s"}
    with pytest.raises(ConfigError, match="no column 'time_s'.*thigh_pitch_<lt\\|rt>_deg"):
        CsvReplaySource(write_csv(tmp_path / "untimed.csv", cols), None, 200.0)


def test_a_written_map_declares_a_missing_leg_or_shank_with_null(walk, tmp_path) -> None:
    path = write_csv(tmp_path / "w.csv", walk)
    tree = {
        "left": {"thigh_pitch": "thigh_pitch_lt_deg", "shank_pitch": None, "phase": "phase_lt"},
        "right": None,
    }
    d = CsvReplaySource(path, ColumnMap.from_mapping(tree), 200.0).arrays()
    assert d["left_thigh_present"].all() and not d["left_shank_present"].any()
    assert not d["right_thigh_present"].any() and np.isnan(d["left_knee_angle_rad"]).all()
    with pytest.raises(ConfigError, match="at least one leg"):
        ColumnMap.from_mapping({"left": None, "right": None})


def test_a_lone_thigh_times_the_hip_where_both_thighs_would(walk) -> None:
    """θ(t) against θ(t − T/2) crosses where the two thighs of a symmetric walk cross."""
    from scipy.interpolate import CubicSpline

    t = walk["time_s"]
    left, right = np.radians(walk["thigh_pitch_lt_deg"]), np.radians(walk["thigh_pitch_rt_deg"])
    both = thigh_crossings(t, left, right)
    for angle in (left, right):
        lone = lone_thigh_crossings(t, CubicSpline(t, angle))
        assert len(lone) >= len(both) - 2
        nearest = np.abs(both[:, None] - lone[None, :]).min(axis=0)
        assert nearest.max() < 0.02  # s; a step is about 0.5 s


def test_a_lone_thigh_on_gait_real_keeps_the_hip_within_30_ms(shared) -> None:
    from scipy.interpolate import CubicSpline

    for stem in ("healthy_young", "healthy_middle", "healthy_old"):
        raw = np.genfromtxt(
            shared / "data" / "gait-real" / f"{stem}.csv", delimiter=",", names=True
        )
        t = raw["time_s"]
        thighs = [np.radians(raw[f"thigh_pitch_{tag}_deg"]) for tag in ("lt", "rt")]
        both = thigh_crossings(t, *thighs)
        for angle in thighs:
            lone = lone_thigh_crossings(t, CubicSpline(t, angle))
            nearest = np.abs(both[:, None] - lone[None, :]).min(axis=0)
            assert len(lone) >= len(both) - 2 and nearest.max() < 0.03, stem


def test_empty_fields_are_values_that_were_not_recorded(walk, tmp_path) -> None:
    lines = ["time_s,thigh_pitch_lt_deg,shank_pitch_lt_deg,phase_lt"]
    for t, th, ph in zip(walk["time_s"], walk["thigh_pitch_lt_deg"], walk["phase_lt"], strict=True):
        lines.append(f"{t:.6f},{th:.6f},,{'' if math.isnan(ph) else f'{ph:.4f}'}")
    path = tmp_path / "sheet.csv"
    path.write_text("\n".join(lines) + "\n")
    src = CsvReplaySource(path, None, 200.0)
    assert src.leg_data["left"].segments == ("thigh",) and src.leg_data["left"].truth == "phase"
    path.write_text(path.read_text().replace(",,", ",x,", 1))
    with pytest.raises(ConfigError, match="not numeric"):
        CsvReplaySource(path, None, 200.0)
