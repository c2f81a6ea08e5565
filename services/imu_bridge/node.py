"""imu_bridge node: streams IMU samples (and, in simulation, ground truth) over Zenoh.

The synthetic source is paced on the wall clock at ``rate_hz``; it starts once the
services named in ``imu_bridge.wait_for`` are alive and stops by itself after the
scenario's duration, which is what ends an ``exo up`` run.
"""

from __future__ import annotations

import logging
import math
import time

from exolink import keys
from exolink.clock import PacedLoop
from exolink.config import ExoConfig
from exolink.errors import ConfigError
from exolink.messages import GaitTruth, ImuSample
from exolink.node import NodeRuntime
from exolink.scenario import Scenario, load_scenario
from services.imu_bridge.synthetic_source import GaitCommand, GaitParams, SyntheticGaitSource

log = logging.getLogger("exo.imu_bridge")

IMU_CHANNELS = (("left", "thigh"), ("left", "shank"), ("right", "thigh"), ("right", "shank"),
                ("center", "pelvis"))


def build_source(config: ExoConfig, scenario: Scenario | None) -> SyntheticGaitSource:
    bridge = config.imu_bridge
    if scenario is not None:
        gait = scenario.gait
        params = GaitParams(speed_mps=gait.speed_mps, height_m=gait.height_m,
                            mass_kg=gait.mass_kg, pattern=gait.pattern)
        timeline = [GaitCommand(t_s=e.t, action=e.action, value=e.value,  # type: ignore[arg-type]
                                duration_s=e.duration_s) for e in scenario.gait_events()]
    else:
        params = GaitParams(speed_mps=bridge.speed_mps, height_m=bridge.height_m,
                            mass_kg=bridge.mass_kg)
        timeline = []
    seed = bridge.seed if bridge.seed is not None else (
        scenario.seed if scenario is not None else config.run.seed)
    return SyntheticGaitSource(params, rate_hz=bridge.rate_hz, seed=seed, timeline=timeline)


class StandingTracker:
    """Collects the true standing intervals (simulation time) per leg for the report."""

    def __init__(self) -> None:
        self.intervals: dict[str, list[list[float]]] = {"left": [], "right": []}
        self._walking: dict[str, bool] = {}

    def update(self, side: str, t_s: float, walking: bool) -> None:
        was = self._walking.get(side)
        if was is True and not walking:
            self.intervals[side].append([t_s, math.nan])
        elif was is False and walking and self.intervals[side]:
            self.intervals[side][-1][1] = t_s
        self._walking[side] = walking


def main(config: ExoConfig) -> int:
    bridge = config.imu_bridge
    if bridge.source != "synthetic":
        raise ConfigError(f"imu source {bridge.source!r} is not available")
    scenario = load_scenario(bridge.scenario) if bridge.scenario else None
    duration_s = bridge.duration_s or (scenario.duration_s if scenario else math.inf)
    source = build_source(config, scenario)

    with NodeRuntime("imu_bridge", config) as rt:
        imu_pubs = {ch: rt.publisher(keys.imu(*ch), ImuSample) for ch in IMU_CHANNELS}
        truth_pubs = {side: rt.publisher(keys.truth(side), GaitTruth)
                      for side in keys.LEG_SIDES}
        rt.ready()
        missing = rt.wait_for_peers(bridge.wait_for, bridge.wait_timeout_s)
        if missing:
            log.error("services never came up: %s", missing)
            rt.metrics["missing_peers"] = missing
            return 3
        log.info("streaming %s at %.0f Hz for %.1f s", scenario.name if scenario else "walking",
                 bridge.rate_hz, duration_s)
        standing = StandingTracker()
        loop = PacedLoop(1.0 / bridge.rate_hz, catch_up=True)
        started = time.monotonic()
        samples = 0
        while not rt.stop_event.is_set():
            sample = source.step()
            if sample.t_s >= duration_s:
                break
            loop.next_tick()
            for channel in IMU_CHANNELS:
                imu = sample.imu[channel]
                imu_pubs[channel].put(ImuSample(side=channel[0], segment=channel[1],
                                                sim_time_s=sample.t_s, gyro=imu.gyro,
                                                accel=imu.accel))
            for side, truth in sample.truth.items():
                truth_pubs[side].put(GaitTruth(
                    side=side, walking=truth.walking, phase_pct=truth.phase_pct,
                    knee_angle_rad=truth.knee_angle_rad,
                    knee_velocity_rad_s=truth.knee_velocity_rad_s,
                    thigh_angle_rad=truth.thigh_angle_rad, sim_time_s=sample.t_s,
                    stride_index=truth.stride_index, heel_strike=truth.heel_strike))
                standing.update(side, sample.t_s, truth.walking)
            samples += 1
        elapsed = time.monotonic() - started
        rt.metrics.update({
            "samples": samples, "wall_s": elapsed, "sim_s": samples / bridge.rate_hz,
            "overruns": loop.stats.overruns, "standing_intervals_s": standing.intervals,
            "scenario": scenario.name if scenario else None,
        })
        log.info("streamed %d samples in %.2f s (%d overruns)", samples, elapsed,
                 loop.stats.overruns)
    return 0
