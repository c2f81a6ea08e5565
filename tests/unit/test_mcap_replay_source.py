"""imu_bridge's ``mcap`` source replays an ``exo record`` recording's IMU stream."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from deploy.recording.core import RecordingCore
from exolink import keys
from exolink.config import ExoConfig
from exolink.errors import ConfigError
from exolink.messages import GaitTruth, ImuFrame, ImuSample, PhaseEstimate
from services.imu_bridge.node import IMU_CHANNELS
from services.imu_bridge.sources import SyntheticImuSource, open_source

DEVICE_KEYS = keys.for_device()

N = 300
RATE_HZ = ExoConfig().imu_bridge.rate_hz  # what _record records at


def _record(path: Path, frames: bool = True) -> list:
    """What imu_bridge publishes for N synthetic samples, recorded; sample 7 lacks a sensor.

    ``frames``: one ImuFrame per sample (today's bridge); else one ImuSample per sensor
    (recordings made before ImuFrame)."""
    source = SyntheticImuSource.from_config(ExoConfig(), None)
    samples = [source.step() for _ in range(N)]
    with path.open("wb") as stream:
        writer = Writer(stream, chunk_size=8192, compression=CompressionType.LZ4)
        writer.start()
        core = RecordingCore(writer)
        seq: dict[str, int] = {}
        t_ns = 1_000
        for k, sample in enumerate(samples):
            if frames:
                readings = {
                    ch: (imu.gyro, imu.accel)
                    for ch, imu in sample.imu.items()
                    if not (k == 7 and ch == ("right", "shank"))
                }
                t_ns += 1
                core.on_payload(
                    DEVICE_KEYS.imu_frame,
                    ImuFrame.from_sensors(sample.t_s + 12.5, readings).encode_with(
                        k + 1, t_ns, t_ns
                    ),
                    t_ns,
                )
            for side, segment in IMU_CHANNELS if not frames else ():
                if k == 7 and (side, segment) == ("right", "shank"):
                    continue
                imu = sample.imu[(side, segment)]
                key = DEVICE_KEYS.imu(side, segment)
                seq[key] = seq.get(key, 0) + 1
                t_ns += 1
                core.on_payload(
                    key,
                    ImuSample(
                        side=side,
                        segment=segment,
                        sim_time_s=sample.t_s + 12.5,
                        gyro=imu.gyro,
                        accel=imu.accel,
                    ).encode_with(seq[key], t_ns, t_ns),
                    t_ns,
                )
            for side, truth in sample.truth.items():
                t_ns += 1
                core.on_payload(
                    DEVICE_KEYS.truth(side),
                    GaitTruth(
                        side=side,
                        walking=truth.walking,
                        phase_pct=truth.phase_pct,
                        knee_angle_rad=truth.knee_angle_rad,
                        knee_velocity_rad_s=truth.knee_velocity_rad_s,
                        thigh_angle_rad=truth.thigh_angle_rad,
                        sim_time_s=sample.t_s + 12.5,
                        stride_index=truth.stride_index,
                        heel_strike=truth.heel_strike,
                    ).encode_with(k + 1, t_ns, t_ns),
                    t_ns,
                )
            core.on_payload(
                DEVICE_KEYS.phase("left"),
                PhaseEstimate(side="left").encode_with(k + 1, t_ns, t_ns),
                t_ns,
            )
        writer.finish()
    return samples


def _config(path: Path, **bridge: object) -> ExoConfig:
    return ExoConfig.model_validate(
        {"imu_bridge": {"source": "mcap", "mcap_path": str(path), **bridge}}
    )


@pytest.mark.parametrize("frames", [True, False], ids=["imu-frames", "per-sensor-samples"])
def test_replays_recorded_samples_in_order_with_monotonic_time(
    tmp_path: Path, frames: bool
) -> None:
    path = tmp_path / "walk.mcap"
    originals = _record(path, frames)
    source = open_source(_config(path))
    assert source.rate_hz == pytest.approx(RATE_HZ)
    replayed = []
    while (sample := source.step()) is not None:
        replayed.append(sample)
    assert len(replayed) == N
    times = np.array([s.t_s for s in replayed])
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    np.testing.assert_allclose(times, [s.t_s for s in originals], atol=1e-9)
    f32 = np.float32
    for original, sample in zip(originals, replayed, strict=True):
        for channel in IMU_CHANNELS:
            if sample.index == 7 and channel == ("right", "shank"):
                assert channel not in sample.imu  # the recorded dropout stays a dropout
                continue
            got = sample.imu[channel]
            want = original.imu[channel]
            assert [f32(v) for v in got.gyro] == [f32(v) for v in want.gyro]
            assert [f32(v) for v in got.accel] == [f32(v) for v in want.accel]
        for side, truth in original.truth.items():
            assert sample.truth[side].walking == truth.walking
            assert sample.truth[side].stride_index == truth.stride_index
        assert math.isnan(sample.speed_mps)


def test_loop_keeps_time_increasing(tmp_path: Path) -> None:
    path = tmp_path / "walk.mcap"
    _record(path)
    source = open_source(_config(path, loop=True))
    times = [source.step().t_s for _ in range(2 * N + 5)]  # type: ignore[union-attr]
    assert np.all(np.diff(times) > 0)
    assert times[N] == pytest.approx(N / RATE_HZ)


def test_missing_recording_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        open_source(_config(tmp_path / "nope.mcap"))
    with pytest.raises(ConfigError, match="mcap_path"):
        open_source(ExoConfig.model_validate({"imu_bridge": {"source": "mcap"}}))
