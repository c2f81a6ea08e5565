"""Replay the IMU topics of an MCAP recording made by ``exo record`` as an ImuSource.

``imu_bridge.source: mcap`` with ``imu_bridge.mcap_path``. The recording's
``exo/{device}/imu`` frames (or, in recordings made before ImuFrame, its per-sensor
``.../{side}/imu/{segment}`` samples) and ``.../sim/truth/{side}`` messages are grouped
by their sample time, rebased so that the first sample is at t = 0, and yielded in
strictly increasing time order. A sensor absent from a sample (a recorded dropout)
stays absent, as it was live.

Readings are the recorded float32 values, so the republished IMU payloads carry the
same bits as the recorded ones (only the header's sequence numbers and stamps are
new). Pacing is the node's: ``rate_hz`` is the recording's own sample rate (median
interval), multiplied by ``replay_speed``, or none with ``as_fast_as_possible``.
``loop`` starts over at the end with time still increasing. Truth is replayed when
recorded; the recording has no body speed, so ``speed_mps`` is NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from exolink import keys
from exolink.config import ExoConfig
from exolink.errors import ConfigError
from exolink.messages import IMU_SENSORS, GaitTruth, ImuFrame, ImuSample
from exolink.scenario import Scenario
from gaitsim.synthetic_source import GaitSample, LegTruth, SegmentImu, reject_gait_events


@dataclass
class _Slot:
    imu: dict[tuple[str, str], SegmentImu] = field(default_factory=dict)
    truth: dict[str, LegTruth] = field(default_factory=dict)


def load_samples(path: Path, device: str | None = None) -> list[tuple[float, _Slot]]:
    """(recorded sim time, sensors and truth of that sample), sorted by time, of
    ``device`` (None: the recording's only device; one of several must be named)."""
    from exolink.recording.reading import iter_messages

    slots: dict[float, _Slot] = {}
    seen: set[str] = set()
    for msg in iter_messages(path, tolerant=True):
        owner, below = keys.split_device(msg.topic)
        if not msg.is_exo_message or not (
            below == "imu" or "/imu/" in below or below.startswith("sim/truth/")
        ):
            continue
        owner = owner or keys.DEFAULT_DEVICE
        if device is not None and owner != device:
            continue
        seen.add(owner)
        if len(seen) > 1:
            raise ConfigError(
                f"{path} holds the IMU streams of devices {', '.join(sorted(seen))}: "
                "name one with imu_bridge.mcap_device"
            )
        m = msg.message()
        if isinstance(m, ImuFrame):
            slot = slots.setdefault(m.sim_time_s, _Slot())
            for side, segment in IMU_SENSORS:
                reading = m.reading(side, segment)
                if reading is not None:
                    slot.imu[(side, segment)] = SegmentImu(*reading)
        elif isinstance(m, ImuSample):
            slot = slots.setdefault(m.sim_time_s, _Slot())
            slot.imu[(m.side, m.segment)] = SegmentImu(m.gyro, m.accel)
        elif isinstance(m, GaitTruth):
            slot = slots.setdefault(m.sim_time_s, _Slot())
            slot.truth[m.side] = LegTruth(
                m.phase_pct if m.walking else math.nan,
                m.knee_angle_rad,
                m.knee_velocity_rad_s,
                m.thigh_angle_rad,
                m.walking,
                m.stride_index,
                m.heel_strike,
            )
    return sorted(slots.items())


class McapReplaySource:
    """An ``exo record`` MCAP's IMU stream, one recorded sample per step."""

    self_paced = False

    def __init__(self, samples: list[tuple[float, _Slot]], loop: bool = False) -> None:
        if len(samples) < 2:
            raise ConfigError("the MCAP recording holds fewer than two IMU samples")
        self._times = [t for t, _ in samples]
        self._slots = [slot for _, slot in samples]
        intervals = sorted(b - a for a, b in zip(self._times, self._times[1:], strict=False))
        period = intervals[len(intervals) // 2]
        self.rate_hz = 1.0 / period
        self.loop = loop
        self._span = self._times[-1] - self._times[0] + period
        self._k = 0

    @classmethod
    def from_config(cls, config: ExoConfig, scenario: Scenario | None) -> McapReplaySource:
        bridge = config.imu_bridge
        if not bridge.mcap_path:
            raise ConfigError("imu_bridge.source 'mcap' needs imu_bridge.mcap_path")
        path = Path(bridge.mcap_path)
        if not path.is_file():
            raise ConfigError(f"MCAP recording {path} does not exist")
        reject_gait_events("mcap", scenario)
        samples = load_samples(path, bridge.mcap_device)
        if not samples and bridge.mcap_device is not None:
            raise ConfigError(f"{path} holds no IMU stream of device {bridge.mcap_device!r}")
        return cls(samples, loop=bridge.loop)

    def close(self) -> None:
        """The recording was read whole at start-up: nothing is held open."""

    def step(self) -> GaitSample | None:
        k = self._k
        passes, i = divmod(k, len(self._slots))
        if passes and not self.loop:
            return None
        self._k = k + 1
        slot = self._slots[i]
        t_s = self._times[i] - self._times[0] + passes * self._span
        return GaitSample(k, t_s, dict(slot.imu), dict(slot.truth), math.nan)
