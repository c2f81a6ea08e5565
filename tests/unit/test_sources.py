"""IMU source layer: registry, config, scenario sensor faults, live driver and live source."""

from __future__ import annotations

import gc
import io
import math
import warnings

import numpy as np
import pytest

from exolink.config import load_config
from exolink.errors import ConfigError, DecodeError, ExoError, StaleDataError
from exolink.scenario import Scenario
from gaitsim.imu_synthesis import SENSORS, rotation_about_axis
from gaitsim.sensor_faults import (
    SPIKE_PROBABILITY,
    SensorFault,
    SensorFaultInjector,
    faults_from_scenario,
)
from gaitsim.synthetic_source import GaitParams, SyntheticGaitSource, generate
from services.imu_bridge import sources
from services.imu_bridge.live_driver import (
    ImuReading,
    LiveImuSource,
    SerialLineImuDriver,
    checksum,
    format_line,
    open_port,
    parse_line,
)


def scenario(events: list[dict], **extra: object) -> Scenario:
    return Scenario.model_validate({"name": "t", "description": "t", "events": events, **extra})


def as_arrays(samples: list) -> dict[str, np.ndarray]:
    """Stream samples as arrays; an absent (dropped-out) sensor becomes NaN + present False."""
    out: dict[str, np.ndarray] = {"t_s": np.array([s.t_s for s in samples])}
    for side, segment in SENSORS:
        rows = [s.imu.get((side, segment)) for s in samples]
        out[f"{side}_{segment}_present"] = np.array([r is not None for r in rows])
        nan3 = (math.nan,) * 3
        out[f"{side}_{segment}_gyro"] = np.array([r.gyro if r else nan3 for r in rows])
        out[f"{side}_{segment}_accel"] = np.array([r.accel if r else nan3 for r in rows])
    return out


# --- registry and config ------------------------------------------------------------------
def test_builtin_sources_are_registered_and_importable() -> None:
    assert {"synthetic", "csv", "live"} <= set(sources.available_sources())
    for name in ("synthetic", "csv", "live"):
        assert hasattr(sources.source_class(name), "from_config")


def test_unknown_source_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="synthetic"):
        sources.source_class("teleport")


def test_a_source_whose_module_fails_to_import_is_not_available(monkeypatch) -> None:
    monkeypatch.setitem(sources.SOURCES, "broken", ("services.imu_bridge.no_such_module", "X"))
    with pytest.raises(ConfigError, match="'broken' is not available"):
        sources.source_class("broken")
    monkeypatch.setitem(sources.SOURCES, "misnamed", ("services.imu_bridge.sources", "Nope"))
    with pytest.raises(ConfigError, match="not available"):
        sources.source_class("misnamed")


@pytest.mark.parametrize(
    "override",
    [
        "imu_bridge.source=teleport",
        "imu_bridge.replay_speed=0",
        "imu_bridge.replay_speed=-1",
        "imu_bridge.live_timeout_s=0",
        "imu_bridge.csv_pathh=x.csv",
    ],
)
def test_bad_bridge_config_is_rejected(override: str) -> None:
    with pytest.raises(ConfigError):
        load_config(overrides=[override])


def test_bridge_config_defaults_keep_the_synthetic_real_time_stream() -> None:
    bridge = load_config().imu_bridge
    assert bridge.source == "synthetic" and bridge.replay_speed == 1.0
    assert bridge.as_fast_as_possible is False and bridge.loop is False


def test_synthetic_source_from_config_is_the_seeded_model() -> None:
    cfg = load_config(
        overrides=["imu_bridge.seed=5", "imu_bridge.speed_mps=1.2", "imu_bridge.rate_hz=250"]
    )
    source = sources.open_source(cfg)
    assert isinstance(source, sources.ImuSource)
    assert source.rate_hz == 250.0 and source.self_paced is False
    direct = SyntheticGaitSource(GaitParams(speed_mps=1.2), 250.0, seed=5)
    for _ in range(50):
        assert source.step() == direct.step()


def test_scenario_drives_the_synthetic_source_and_its_seed() -> None:
    sc = scenario(
        [{"t": 1.0, "action": "stop", "duration_s": 1.0}],
        seed=9,
        gait={"speed_mps": 1.3, "pattern": "crouch"},
    )
    source = sources.open_source(load_config(), sc)
    assert source.inner.seed == 9 and source.inner.params.pattern == "crouch"
    walking = [source.step().truth["left"].walking for _ in range(2000)]
    assert not all(walking)  # the stop was executed


def test_csv_and_live_refuse_scenarios_that_command_the_gait(tmp_path) -> None:
    sc = scenario([{"t": 1.0, "action": "speed", "value": 1.5}])
    for name in ("csv", "live"):
        cfg = load_config(overrides=[f"imu_bridge.source={name}"])
        with pytest.raises(ConfigError, match="cannot execute"):
            sources.open_source(cfg, sc)


def test_csv_and_live_need_their_inputs() -> None:
    with pytest.raises(ConfigError, match="csv_path"):
        sources.open_source(load_config(overrides=["imu_bridge.source=csv"]))
    with pytest.raises(ConfigError, match="live_port"):
        sources.open_source(load_config(overrides=["imu_bridge.source=live"]))


def test_live_source_from_config_reads_a_file(tmp_path) -> None:
    path = tmp_path / "imu.txt"
    path.write_bytes(
        b"".join(
            format_line(ImuReading(0.01 * k, side, seg, (0.0, 0.0, 0.1 * k), (0.0, 9.81, 0.0)))
            for k in range(3)
            for side, seg in SENSORS
        )
    )
    cfg = load_config(overrides=["imu_bridge.source=live", f"imu_bridge.live_port={path}"])
    source = sources.open_source(cfg)
    try:
        assert source.self_paced is True
        frames = [source.step() for _ in range(4)]
    finally:
        source.close()
    assert frames[3] is None
    assert [f.t_s for f in frames[:3]] == pytest.approx([0.0, 0.01, 0.02])
    assert set(frames[2].imu) == set(SENSORS) and frames[2].truth == {}
    assert frames[2].imu[("left", "thigh")].gyro[2] == pytest.approx(0.2)


# --- scenario fault events ----------------------------------------------------------------
@pytest.mark.parametrize(
    "event",
    [
        {"t": 1.0, "action": "imu_fault", "side": "left", "segment": "thigh", "duration_s": 1.0},
        {"t": 1.0, "action": "imu_fault", "side": "left", "segment": "thigh", "fault": "nan"},
        {
            "t": 1.0,
            "action": "imu_fault",
            "side": "center",
            "segment": "thigh",
            "fault": "nan",
            "duration_s": 1.0,
        },
        {
            "t": 1.0,
            "action": "imu_fault",
            "side": "left",
            "segment": "knee",
            "fault": "nan",
            "duration_s": 1.0,
        },
        {
            "t": 1.0,
            "action": "imu_fault",
            "side": "left",
            "segment": "thigh",
            "fault": "melt",
            "duration_s": 1.0,
        },
        {"t": 1.0, "action": "speed", "value": 1.0, "fault": "nan"},
    ],
)
def test_invalid_fault_events_are_rejected(event: dict) -> None:
    with pytest.raises(ValueError):
        scenario([event])


def test_fault_events_become_sensor_faults_in_time_order() -> None:
    sc = scenario(
        [
            {
                "t": 3.0,
                "action": "imu_fault",
                "side": "center",
                "segment": "pelvis",
                "fault": "spike",
                "duration_s": 0.5,
            },
            {
                "t": 1.0,
                "action": "imu_fault",
                "side": "right",
                "segment": "shank",
                "fault": "dropout",
                "duration_s": 0.2,
            },
            {"t": 2.0, "action": "stop", "duration_s": 1.0},
        ]
    )
    assert faults_from_scenario(sc) == [
        SensorFault(1.0, "right", "shank", "dropout", 0.2),
        SensorFault(3.0, "center", "pelvis", "spike", 0.5),
    ]
    assert [e.action for e in sc.gait_events()] == ["stop"]  # faults are not gait commands
    assert faults_from_scenario(None) == []


# --- the fault injector -------------------------------------------------------------------
FAULTS = [
    SensorFault(0.5, "right", "thigh", "dropout", 0.3),
    SensorFault(0.6, "right", "thigh", "nan", 0.5),  # overlaps: NaN after the dropout ends
    SensorFault(0.4, "left", "shank", "stuck", 0.4),
    SensorFault(0.2, "center", "pelvis", "spike", 1.0),
    SensorFault(1.0, "left", "thigh", "nan", 0.25),
]


def faulty_stream(seed: int, n: int = 800, rate: float = 500.0) -> list:
    injector = SensorFaultInjector(FAULTS, rate, seed)
    src = SyntheticGaitSource(GaitParams(), rate, seed=1)
    return [injector.apply(src.step()) for _ in range(n)]


def test_each_fault_does_what_it_says_in_its_window_only() -> None:
    rate = 500.0
    clean = generate(GaitParams(), 800 / rate, rate, seed=1)
    got = as_arrays(faulty_stream(seed=3))
    t = got["t_s"]

    def window(t0: float, d: float) -> np.ndarray:
        return (t >= t0) & (t < t0 + d)

    drop = window(0.5, 0.3)
    assert not got["right_thigh_present"][drop].any() and got["right_thigh_present"][~drop].all()
    nan_after = window(0.8, 0.3)
    assert np.isnan(got["right_thigh_gyro"][nan_after]).all()
    stuck = window(0.4, 0.4)
    first = np.flatnonzero(stuck)[0]
    assert (got["left_shank_gyro"][stuck] == clean["left_shank_gyro"][first]).all()
    assert (got["left_shank_accel"][stuck] == clean["left_shank_accel"][first]).all()
    spikes = window(0.2, 1.0)
    hit = np.any(got["center_pelvis_gyro"] != clean["center_pelvis_gyro"], axis=1)
    assert not hit[~spikes].any()
    assert 0.3 * SPIKE_PROBABILITY < hit[spikes].mean() < 3 * SPIKE_PROBABILITY
    assert np.abs(got["center_pelvis_gyro"][hit] - clean["center_pelvis_gyro"][hit]).max() > 5
    # untouched sensors and everything outside the windows are bit-identical
    outside = ~(window(0.2, 1.0) | window(0.4, 0.4) | window(0.5, 0.6) | window(1.0, 0.25))
    for side, segment in SENSORS:
        np.testing.assert_array_equal(
            got[f"{side}_{segment}_gyro"][outside], clean[f"{side}_{segment}_gyro"][outside]
        )


def test_faults_never_touch_ground_truth() -> None:
    src = SyntheticGaitSource(GaitParams(), 500.0, seed=1)
    clean = [src.step() for _ in range(800)]
    for a, b in zip(faulty_stream(seed=3), clean, strict=True):
        assert a.truth == b.truth and a.t_s == b.t_s and a.speed_mps == b.speed_mps


def test_streaming_and_array_injection_agree() -> None:
    rate = 500.0
    streamed = as_arrays(faulty_stream(seed=3))
    batch = SensorFaultInjector(FAULTS, rate, 3).apply_arrays(
        generate(GaitParams(), 800 / rate, rate, seed=1)
    )
    for key, value in streamed.items():
        np.testing.assert_array_equal(value, batch[key], err_msg=key)


def test_apply_arrays_leaves_its_input_alone() -> None:
    data = generate(GaitParams(), 2.0, 200.0, seed=1)
    before = data["right_thigh_gyro"].copy()
    SensorFaultInjector(FAULTS, 200.0, 0).apply_arrays(data)
    np.testing.assert_array_equal(data["right_thigh_gyro"], before)


def test_fault_draws_are_reproducible_and_seeded() -> None:
    a = as_arrays(faulty_stream(seed=3))["center_pelvis_gyro"]
    b = as_arrays(faulty_stream(seed=3))["center_pelvis_gyro"]
    c = as_arrays(faulty_stream(seed=4))["center_pelvis_gyro"]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"side": "left", "segment": "pelvis"},
        {"kind": "melt"},
        {"duration_s": 0.0},
        {"t_s": -1.0},
        {"duration_s": math.inf},
    ],
)
def test_invalid_faults_raise_config_error(kwargs: dict) -> None:
    base = {"t_s": 1.0, "side": "left", "segment": "thigh", "kind": "nan", "duration_s": 1.0}
    with pytest.raises(ConfigError):
        SensorFault(**{**base, **kwargs})


def test_open_source_applies_the_scenario_faults() -> None:
    sc = scenario(
        [
            {
                "t": 0.1,
                "action": "imu_fault",
                "side": "left",
                "segment": "thigh",
                "fault": "dropout",
                "duration_s": 0.1,
            }
        ]
    )
    source = sources.open_source(load_config(overrides=["imu_bridge.rate_hz=500"]), sc)
    assert isinstance(source, sources.FaultInjectingSource)
    present = [("left", "thigh") in source.step().imu for _ in range(150)]
    assert present == [True] * 50 + [False] * 50 + [True] * 50


# --- live driver --------------------------------------------------------------------------
READINGS = [
    ImuReading(0.002 * k, side, seg, (0.1 * k, -0.2, 0.3), (1.0, 9.81, -0.5 * k))
    for k in range(4)
    for side, seg in SENSORS
]


def stream_of(readings: list[ImuReading], *, with_checksum: bool = True) -> io.BytesIO:
    return io.BytesIO(b"".join(format_line(r, with_checksum=with_checksum) for r in readings))


def test_line_format_round_trips_exactly() -> None:
    with SerialLineImuDriver(stream_of(READINGS)) as driver:
        got = [driver.read() for _ in range(len(READINGS))]
        assert driver.read() is None  # end of stream
    assert got == READINGS


def test_checksum_is_the_xor_of_the_payload() -> None:
    line = format_line(READINGS[0])
    payload, _, check = line.strip().partition(b"*")
    assert int(check, 16) == checksum(payload)
    assert checksum(b"AB") == 0x41 ^ 0x42
    assert parse_line(payload + b"\r\n") == READINGS[0]  # checksum optional, CRLF fine


@pytest.mark.parametrize(
    "line",
    [
        b"0.1,left,thigh,1,2,3,4,5",  # 8 fields
        b"0.1,left,thigh,1,2,x,4,5,6",  # not a number
        b"0.1,left,thigh,1,2,3,4,5,inf",  # infinite
        b"0.1,left,thigh,1,2,3,4,5,6*00",  # wrong checksum
        b"0.1,left,thigh,1,2,3,4,5,6*zz",  # not hex
        b"0.1,left,th\xffigh,1,2,3,4,5,6",  # not ASCII
    ],
)
def test_malformed_lines_raise_decode_error(line: bytes) -> None:
    with pytest.raises(DecodeError):
        parse_line(line)


def test_driver_skips_and_counts_malformed_and_unknown_sensors_or_is_strict() -> None:
    good = format_line(READINGS[0])
    data = (
        b"# a comment\n\n"
        + b"garbage\n"
        + b"0.0,left,knee,1,2,3,4,5,6\n"
        + good
        + b"nan,left,thigh,1,2,3,4,5,6\n"
    )
    with SerialLineImuDriver(io.BytesIO(data)) as driver:
        assert driver.read() == READINGS[0]
        assert driver.read() is None
        assert driver.malformed == 3
    with (
        SerialLineImuDriver(io.BytesIO(data), skip_malformed=False) as strict,
        pytest.raises(DecodeError),
    ):
        strict.read()


def test_nan_channels_pass_through_as_fault_markers() -> None:
    with SerialLineImuDriver(io.BytesIO(b"0.5,right,shank,nan,0,0,0,9.81,0\n")) as driver:
        reading = driver.read()
    assert math.isnan(reading.gyro[0]) and reading.accel[1] == 9.81


def test_device_time_must_not_go_backwards_per_sensor() -> None:
    lines = [
        ImuReading(0.2, "left", "thigh", (0, 0, 0), (0, 9.8, 0)),
        ImuReading(0.1, "right", "thigh", (0, 0, 0), (0, 9.8, 0)),  # other sensor: fine
        ImuReading(0.1, "left", "thigh", (0, 0, 0), (0, 9.8, 0)),
    ]
    with SerialLineImuDriver(stream_of(lines), skip_malformed=False) as driver:
        driver.read()
        driver.read()
        with pytest.raises(DecodeError, match="backwards"):
            driver.read()


def test_rotations_map_device_axes_into_our_sensor_frame() -> None:
    # A thigh IMU mounted with its x and y swapped and z flipped: a 180° turn about x+y.
    r = rotation_about_axis((1.0, 1.0, 0.0), math.pi)
    raw = ImuReading(0.0, "left", "thigh", (0.0, 0.0, -1.5), (9.81, 0.0, 0.0))
    with SerialLineImuDriver(stream_of([raw]), rotations={("left", "thigh"): r}) as driver:
        got = driver.read()
    assert got.gyro == pytest.approx((0.0, 0.0, 1.5), abs=1e-12)
    assert got.accel == pytest.approx((0.0, 9.81, 0.0), abs=1e-12)
    with pytest.raises(ConfigError):
        SerialLineImuDriver(io.BytesIO(), rotations={("left", "knee"): r})


def test_partial_lines_are_joined_across_timeouts() -> None:
    class Trickle(io.RawIOBase):
        """A port that delivers a line in pieces, with empty reads (timeouts) in between."""

        def __init__(self, pieces: list[bytes]) -> None:
            self.pieces = list(pieces)

        def readline(self, size: int = -1) -> bytes:
            return self.pieces.pop(0) if self.pieces else b""

    line = format_line(READINGS[5])
    port = Trickle([line[:10], b"", line[10:25], line[25:]])
    with SerialLineImuDriver(port, eof_on_empty=False, timeout_s=0.5) as driver:
        assert driver.read() == READINGS[5]
        with pytest.raises(StaleDataError):
            driver.read(timeout_s=0.02)  # nothing more arrives


def test_close_is_idempotent_and_a_leaked_driver_warns() -> None:
    stream = stream_of(READINGS)
    driver = SerialLineImuDriver(stream)
    driver.close()
    driver.close()
    assert driver.closed and stream.closed
    with pytest.raises(ExoError, match="closed"):
        driver.read()
    with pytest.warns(ResourceWarning, match="not closed"):
        SerialLineImuDriver(stream_of(READINGS))
        gc.collect()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with SerialLineImuDriver(stream_of(READINGS)):
            pass
        gc.collect()


def test_open_port_on_a_missing_path_is_a_config_error(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot be opened"):
        open_port(str(tmp_path / "ttyNONE"), 115200, 0.1)


# --- live source --------------------------------------------------------------------------
def test_live_source_groups_frames_and_leaves_out_silent_sensors() -> None:
    readings = [r for r in READINGS if not (r.t_s == pytest.approx(0.002) and r.side == "right")]
    with SerialLineImuDriver(stream_of(readings)) as driver:
        source = LiveImuSource(driver, 500.0)
        frames = []
        while (f := source.step()) is not None:
            frames.append(f)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.t_s for f in frames] == pytest.approx([0.0, 0.002, 0.004, 0.006])
    assert set(frames[1].imu) == {("left", "thigh"), ("left", "shank"), ("center", "pelvis")}
    assert all(set(f.imu) == set(SENSORS) for f in frames if f.index != 1)
    assert math.isnan(frames[0].speed_mps) and frames[0].truth == {}


def test_live_source_drops_late_readings() -> None:
    late = ImuReading(0.0, "right", "thigh", (9.0, 9.0, 9.0), (0.0, 9.81, 0.0))
    readings = READINGS[:10] + [late] + READINGS[10:]  # t=0 reading after t=0.002 frame
    expected = [("left", "thigh"), ("left", "shank")]
    with SerialLineImuDriver(stream_of(readings)) as driver:
        source = LiveImuSource(driver, 500.0, expected=tuple(expected))
        frames = []
        while (f := source.step()) is not None:
            frames.append(f)
    assert all(f.imu[("left", "thigh")].gyro[0] != 9.0 for f in frames)
    assert np.all(np.diff([f.t_s for f in frames]) > 0)
    assert source.late >= 1


class SourceWithoutClose:
    """A source written before ``close`` was part of the ImuSource protocol."""

    rate_hz = 200.0
    self_paced = False

    @classmethod
    def from_config(cls, config, scenario):
        return cls()

    def step(self):
        return None


def test_a_source_without_close_is_refused_with_what_it_lacks(monkeypatch) -> None:
    monkeypatch.setitem(sources.SOURCES, "synthetic", (__name__, "SourceWithoutClose"))
    with pytest.raises(ConfigError, match=r"'synthetic' \(SourceWithoutClose\) lacks close"):
        sources.open_source(load_config(None, []))


def test_every_builtin_source_has_close() -> None:
    for name in sources.SOURCES:
        assert callable(getattr(sources.source_class(name), "close", None)), name
