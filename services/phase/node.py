"""Phase service node: IMU samples in, one PhaseEstimate per thigh sample out, per leg."""

from __future__ import annotations

import logging
import threading
import time

from exolink import keys
from exolink.config import ExoConfig
from exolink.messages import GaitState, ImuSample, PhaseEstimate
from exolink.node import NodeRuntime
from exolink.zenoh_session import TypedPublisher
from services.phase.estimators import LegPhaseEstimator, create_estimator

log = logging.getLogger("exo.phase")


class LegPipeline:
    """One leg: estimator + publisher. Zenoh delivers a key's samples in order on one thread."""

    def __init__(self, side: str, estimator: LegPhaseEstimator,
                 publisher: TypedPublisher[PhaseEstimate]) -> None:
        self.side = side
        self.estimator = estimator
        self.publisher = publisher
        self.compute_ns: list[int] = []
        self._lock = threading.Lock()

    def on_imu(self, sample: ImuSample) -> None:
        with self._lock:
            started = time.perf_counter_ns()
            output = self.estimator.update(sample.sim_time_s, sample.segment, sample.gyro,
                                           sample.accel)
            if output is None:
                return
            self.compute_ns.append(time.perf_counter_ns() - started)
            self.publisher.put(
                PhaseEstimate(side=self.side,
                              state=GaitState.STANDING if output.standing else GaitState.WALKING,
                              phase_pct=output.phase_pct, confidence=output.confidence,
                              sim_time_s=sample.sim_time_s, imu_seq=sample.seq),
                origin_ns=sample.stamp_ns)


def main(config: ExoConfig) -> int:
    with NodeRuntime("phase", config) as rt:
        pipelines = []
        for side in config.phase.sides:
            estimator = create_estimator(config.phase.estimator, config.phase.model_path,
                                         config.phase.model_members)
            pipeline = LegPipeline(side, estimator, rt.publisher(keys.phase(side), PhaseEstimate))
            for segment in estimator.required_segments:
                rt.subscribe(keys.imu(side, segment), ImuSample, pipeline.on_imu)
            pipelines.append(pipeline)
        rt.ready()
        log.info("phase estimator %s running for %s", config.phase.estimator, config.phase.sides)
        rt.stop_event.wait()
        rt.metrics["estimator"] = config.phase.estimator
        compute = sorted(ns for p in pipelines for ns in p.compute_ns)
        if compute:
            rt.metrics["compute_us"] = {
                "p50": compute[len(compute) // 2] / 1e3,
                "p99": compute[min(len(compute) - 1, int(len(compute) * 0.99))] / 1e3,
            }
    return 0
