"""imu_bridge node: streams IMU frames (and, in simulation, ground truth) over Zenoh.

The source (``imu_bridge.source``: synthetic, csv or live; services/imu_bridge/sources.py)
is paced on the wall clock at ``rate_hz × replay_speed`` (not at all with
``as_fast_as_possible``, nor for a self-paced live source); it starts once the services
named in ``imu_bridge.wait_for`` are alive and stops by itself after the scenario's
duration or at the end of the source's stream, which is what ends an ``exo up`` run.
Each sample leaves as one ImuFrame on ``exo/{device}/imu`` with every sensor of that instant
(one message, one wake-up for each reader); a sensor missing from a sample (a dropout
fault) is marked absent in that frame. The truths of both legs leave every
``imu_bridge.truth_batch_samples`` samples, one batch per leg, each truth stamped with
the moment of its sample.
"""

from __future__ import annotations

import logging
import math
import time

from exolink import keys
from exolink.clock import PacedLoop
from exolink.config import ExoConfig
from exolink.messages import IMU_SENSORS, GaitTruth, ImuFrame
from exolink.metrics import StandingTracker
from exolink.node import NodeRuntime
from exolink.scenario import Scenario, load_scenario
from exolink.zenoh_session import TelemetryBatch
from services.imu_bridge.sources import ImuSource, open_source

log = logging.getLogger("exo.imu_bridge")

IMU_CHANNELS = IMU_SENSORS


def _percentiles_us(samples_ns: list[int]) -> dict[str, float] | None:
    if not samples_ns:
        return None
    ordered = sorted(samples_ns)
    return {
        "p50": ordered[len(ordered) // 2] / 1e3,
        "p99": ordered[int(len(ordered) * 0.99)] / 1e3,
        "max": ordered[-1] / 1e3,
    }


def main(config: ExoConfig) -> int:
    bridge = config.imu_bridge
    scenario = load_scenario(bridge.scenario) if bridge.scenario else None
    duration_s = bridge.duration_s or (scenario.duration_s if scenario else math.inf)
    source = open_source(config, scenario)
    try:
        return _stream(config, scenario, source, duration_s)
    finally:
        source.close()


def _stream(
    config: ExoConfig, scenario: Scenario | None, source: ImuSource, duration_s: float
) -> int:
    bridge = config.imu_bridge
    paced = not (bridge.as_fast_as_possible or source.self_paced)
    with NodeRuntime("imu_bridge", config) as rt:
        frame_pub = rt.publisher(rt.keys.imu_frame, ImuFrame)
        truth_pubs = {side: rt.publisher(rt.keys.truth(side), GaitTruth) for side in keys.LEG_SIDES}
        rt.ready()
        missing = rt.wait_for_peers(bridge.wait_for, bridge.wait_timeout_s)
        if missing:
            log.error("services never came up: %s", missing)
            rt.metrics["missing_peers"] = missing
            return 3
        log.info(
            "streaming %s from the %s source at %.0f Hz for %.1f s%s",
            scenario.name if scenario else "walking",
            bridge.source,
            source.rate_hz,
            duration_s,
            "" if paced else " (unpaced)",
        )
        standing = StandingTracker()
        # Truths only feed the emulator's knee playback (which runs a jitter delay late)
        # and the observers: they leave a batch per leg, not a put per sample.
        truths = TelemetryBatch(bridge.truth_batch_samples)
        loop = PacedLoop(1.0 / (source.rate_hz * bridge.replay_speed), catch_up=True)
        started = time.monotonic()
        samples = 0
        missing_samples = dict.fromkeys(IMU_CHANNELS, 0)
        work_ns: list[int] = []
        while not rt.stop_event.is_set():
            sample = source.step()
            if sample is None or sample.t_s >= duration_s:
                break
            if paced:
                loop.next_tick()
            tick_started = time.perf_counter_ns()
            readings = {}
            for channel in IMU_CHANNELS:
                imu = sample.imu.get(channel)
                if imu is None:  # dropout: the sensor delivered nothing for this sample
                    missing_samples[channel] += 1
                else:
                    readings[channel] = (imu.gyro, imu.accel)
            frame_pub.put(ImuFrame.from_sensors(sample.t_s, readings))
            for side, truth in sample.truth.items():
                truths.add(
                    truth_pubs[side],
                    GaitTruth(
                        side=side,
                        walking=truth.walking,
                        phase_pct=truth.phase_pct,
                        knee_angle_rad=truth.knee_angle_rad,
                        knee_velocity_rad_s=truth.knee_velocity_rad_s,
                        thigh_angle_rad=truth.thigh_angle_rad,
                        sim_time_s=sample.t_s,
                        stride_index=truth.stride_index,
                        heel_strike=truth.heel_strike,
                    ),
                )
                standing.update(side, sample.t_s, truth.walking)
            truths.tick()
            samples += 1
            work_ns.append(time.perf_counter_ns() - tick_started)
        truths.flush()
        elapsed = time.monotonic() - started
        rt.metrics.update(
            {
                "samples": samples,
                "wall_s": elapsed,
                "sim_s": samples / source.rate_hz,
                "source": bridge.source,
                "imu_missing_samples": {
                    f"{side}/{segment}": n for (side, segment), n in missing_samples.items()
                },
                "overruns": loop.stats.overruns,
                "max_lateness_ms": loop.stats.max_lateness_s * 1e3,
                "publish_us": _percentiles_us(work_ns),
                "standing_intervals_s": standing.intervals,
                "scenario": scenario.name if scenario else None,
            }
        )
        log.info(
            "streamed %d samples in %.2f s (%d overruns)", samples, elapsed, loop.stats.overruns
        )
    return 0
