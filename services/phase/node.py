"""Phase service node: IMU frames in, one PhaseEstimate per leg per frame out.

One subscription takes the whole IMU frame (every sensor of one instant); each leg's
estimator takes its segments of the frame in a fixed order, and both legs' estimates
leave back to back. The estimators run on a thread of their own, not on Zenoh's
callback thread (a callback must not block the session's receive path): Zenoh hands
the frames over in a bounded ring of ``phase.frame_queue`` slots, where the oldest
gives way when it is full (1: only the newest waits). Skipped frames show as sequence
gaps on ``exo/{device}/imu`` (``superseded_or_lost_frames`` in the metrics).
"""

from __future__ import annotations

import logging
import threading
import time

from exolink.config import ExoConfig
from exolink.messages import GaitState, ImuFrame, PhaseEstimate
from exolink.node import NodeRuntime
from exolink.zenoh_session import TypedPublisher
from services.phase.estimators import LegPhaseEstimator, configured_estimator, source_of
from services.phase.imu_rate import ImuRateCheck

log = logging.getLogger("exo.phase")


class LegPipeline:
    """One leg: estimator + publisher."""

    def __init__(
        self, side: str, estimator: LegPhaseEstimator, publisher: TypedPublisher[PhaseEstimate]
    ) -> None:
        self.side = side
        self.estimator = estimator
        self.publisher = publisher
        self.compute_ns: list[int] = []
        self.missing_readings = 0
        # An estimator that takes a whole frame at once skips collecting its segments.
        self._whole = getattr(estimator, "update_frame", None)
        # One that watches its sensors (the shank fallback) takes frames with gaps too.
        self._partial = bool(getattr(estimator, "accepts_partial_frames", False))
        self._fixed_source = source_of(estimator.required_segments)
        self._switches_logged = 0

    def _log_switches(self, switches: list) -> None:  # sensor_fallback.SourceSwitch
        for switch in switches[self._switches_logged :]:
            log.warning(
                "%s leg: phase from %s at %.3f s (%s)",
                self.side,
                switch.source.name.lower(),
                switch.t_s,
                switch.reason,
            )
        self._switches_logged = len(switches)

    def on_frame(self, frame: ImuFrame) -> None:
        started = time.perf_counter_ns()
        readings = [
            (segment, frame.reading(self.side, segment))
            for segment in self.estimator.required_segments
        ]
        if any(reading is None for _, reading in readings):
            self.missing_readings += 1  # a dropout: this instant gives this leg no estimate
            if not self._partial:
                return
            readings = [(segment, r) for segment, r in readings if r is not None]
        output = None
        if self._whole is not None:
            output = self._whole(frame.sim_time_s, dict(readings))
        else:
            for segment, reading in readings:
                output = self.estimator.update(frame.sim_time_s, segment, *reading)
        switches = getattr(self.estimator, "switches", None)
        if switches is not None and len(switches) > self._switches_logged:
            self._log_switches(switches)
        if output is None:
            return
        self.compute_ns.append(time.perf_counter_ns() - started)
        self.publisher.put(
            PhaseEstimate(
                side=self.side,
                state=GaitState.STANDING if output.standing else GaitState.WALKING,
                phase_pct=output.phase_pct,
                confidence=output.confidence,
                sim_time_s=frame.sim_time_s,
                imu_seq=frame.seq,
                source=getattr(self.estimator, "current_source", self._fixed_source),
            ),
            origin_ns=frame.stamp_ns,
        )


def main(config: ExoConfig) -> int:
    with NodeRuntime("phase", config) as rt:
        pipelines = []
        for side in config.phase.sides:
            estimator = configured_estimator(config.phase, config.imu_bridge.rate_hz)
            pipelines.append(
                LegPipeline(side, estimator, rt.publisher(rt.keys.phase(side), PhaseEstimate))
            )

        rate_check = ImuRateCheck(config.imu_bridge.rate_hz)

        # Work that may wait until both legs' estimates have left (the fallback networks).
        deferred = [
            catch_up for p in pipelines if (catch_up := getattr(p.estimator, "catch_up", None))
        ]

        def on_frame(frame: ImuFrame) -> None:
            rate_check.observe(frame.seq, frame.sim_time_s)
            for pipeline in pipelines:
                pipeline.on_frame(frame)
            for catch_up in deferred:
                catch_up()

        feed = rt.subscribe_polled(rt.keys.imu_frame, ImuFrame, capacity=config.phase.frame_queue)
        stop = threading.Event()
        failed: list[BaseException] = []

        def estimate() -> None:
            try:
                while feed.receive(on_frame, stop):
                    pass
            except BaseException as exc:  # the service must not run on without estimates
                failed.append(exc)
                log.exception("phase estimation failed")
                rt.stop_event.set()

        worker = threading.Thread(target=estimate, name="phase-estimation", daemon=True)
        worker.start()
        rt.ready()
        log.info("phase estimator %s running for %s", config.phase.estimator, config.phase.sides)
        rt.wait_for_stop()
        stop.set()
        feed.wake()
        worker.join(timeout=5.0)
        if worker.is_alive():
            log.warning("the estimation thread did not stop within 5 s")
        rt.metrics["estimator"] = config.phase.estimator
        rt.metrics["superseded_or_lost_frames"] = rt.counters.gaps.get(rt.keys.imu_frame, 0)
        rt.metrics["missing_readings"] = {p.side: p.missing_readings for p in pipelines}
        switches = {
            p.side: [
                {"t_s": round(s.t_s, 4), "source": s.source.name.lower(), "reason": s.reason}
                for s in getattr(p.estimator, "switches", [])
            ]
            for p in pipelines
        }
        if any(switches.values()):
            rt.metrics["source_switches"] = switches
        compute = sorted(ns for p in pipelines for ns in p.compute_ns)
        if compute:
            rt.metrics["compute_us"] = {
                "p50": compute[len(compute) // 2] / 1e3,
                "p99": compute[min(len(compute) - 1, int(len(compute) * 0.99))] / 1e3,
            }
    return 1 if failed else 0
