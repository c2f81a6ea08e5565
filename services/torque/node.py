"""Torque service node: Zenoh phase in, MIT-mode CAN commands out at 1 kHz.

The core (:mod:`services.torque.core`) holds the whole bus conversation and decides;
this shell only moves bytes and reads clocks. At the start of every tick the loop
reads the frames the bus holds, without blocking, and the phase estimates that came,
steps the core, and sends the frames it returns. Its telemetry (one TorqueState per
leg per tick) leaves in batches of a few ticks (``torque.telemetry_batch_ticks``): the
observers need every tick, not within the millisecond, and one burst per batch costs a
fraction of a wake-up per tick.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict

import can
import zenoh

from exolink.can_bus import (
    BUS_IO_ERRORS,
    bus_loss_stats,
    bus_of,
    public_channel,
    recv_raw,
    send_raw,
)
from exolink.can_codec import RawFrame
from exolink.clock import PacedLoop
from exolink.config import ExoConfig
from exolink.firmware_variants import ranges_for_firmware
from exolink.messages import PhaseEstimate, TorqueState
from exolink.node import NodeRuntime
from exolink.zenoh_session import (
    LatestValue,
    PolledSubscription,
    RateLimitedLog,
    TelemetryBatch,
)
from services.torque.core import TorqueCore
from services.torque.safety import SafetyEvent
from services.torque.tick_alignment import EstimateWait, TickAligner

log = logging.getLogger("exo.torque")


class BusReader:
    """Reads every frame that reached the bus since the last tick, on the loop itself.

    A reader thread would wake for each of the 4 frames the motors send per tick and
    hand the GIL back and forth with the loop; the loop reads them once per tick
    instead, without blocking, before it decides. A reply that came during the sleep
    is thus as fresh as a reader thread would have made it.
    """

    # Far above the 4 frames per tick of two motors: a flood cannot hold the loop.
    MAX_FRAMES_PER_TICK = 64

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        self.receive_errors = 0
        self._error_log = RateLimitedLog(log)

    def read(self) -> list[RawFrame]:
        try:
            return recv_raw(self._bus, self.MAX_FRAMES_PER_TICK)
        except BUS_IO_ERRORS as exc:
            self.receive_errors += 1
            self._error_log.warning("CAN receive failed: %s", exc)
            return []


class PeerLiveliness:
    """Tracks one peer's liveliness token (``exo/{device}/alive/{service}``)."""

    def __init__(self, rt: NodeRuntime, service: str) -> None:
        self.service = service
        self.alive = False
        self.seen = False
        self.lost = 0
        rt.declare(
            rt.session.liveliness().declare_subscriber(
                rt.keys.alive(service), self._on_change, history=True
            )
        )

    @property
    def gone(self) -> bool:
        """Seen, then lost: a peer that never came (a user's own source) is not gone."""
        return self.seen and not self.alive

    def _on_change(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if self.alive and not alive:
            self.lost += 1
            log.warning("%s service liveliness lost", self.service)
        self.alive = alive
        self.seen = self.seen or alive


ESTIMATE_POLL_S = 40e-6


def _wait_for_estimates(
    feed: PolledSubscription[PhaseEstimate],
    on_phase: Callable[[PhaseEstimate], None],
    fresh: list[int],
    wanted: int,
    deadline_ns: int,
) -> int:
    """Poll the phase feed until ``wanted`` estimates are in or ``deadline_ns`` (wall
    clock) passes; returns when it stopped."""
    while True:
        now_ns = time.time_ns()
        if len(fresh) >= wanted or now_ns >= deadline_ns:
            return now_ns
        time.sleep(min(ESTIMATE_POLL_S, (deadline_ns - now_ns) * 1e-9))
        feed.drain(on_phase)


def main(config: ExoConfig) -> int:
    core = TorqueCore.from_config(config.torque, ranges_for_firmware(config.can.firmware))
    sides = core.sides
    period_s = 1.0 / config.torque.rate_hz
    aligner, waiter = _phase_timing(config, period_s)

    with NodeRuntime("torque", config) as rt, bus_of(config.can) as bus:
        phases = {side: LatestValue[PhaseEstimate]() for side in sides}
        fresh_stamps_ns: list[int] = []

        def on_phase(estimate: PhaseEstimate) -> None:
            latest = phases.get(estimate.side)
            if latest is not None:
                latest.set(estimate)
                fresh_stamps_ns.append(estimate.stamp_ns)

        # One subscription for both legs, drained by the loop at the start of each tick
        # (no callback thread to wake and trade the GIL with): an estimate is taken in
        # at the first tick after it arrived, as the bus replies are.
        phase_feed = rt.subscribe_polled(
            rt.keys.all_phase, PhaseEstimate, only_keys=[rt.keys.phase(side) for side in sides]
        )
        state_pubs = {side: rt.publisher(rt.keys.torque_state(side), TorqueState) for side in sides}
        phase_alive = PeerLiveliness(rt, "phase")
        # The IMU source's death stops the estimates too: caught at once through its
        # token, not 16 ms later by the phase timeout. And the emulated actuator's, for
        # the same reason (a real actuator has no token; its reply timeout applies).
        imu_alive = PeerLiveliness(rt, "imu_bridge")
        actuator_alive = PeerLiveliness(rt, "motor_emul")
        actuator_gone_told = False
        # Polled by the loop (no callback): user commands run on the control thread.
        control_queries = rt.declare(rt.session.declare_queryable(rt.keys.torque_control))
        control_answered = 0
        reader = BusReader(bus)
        telemetry = TelemetryBatch(config.torque.telemetry_batch_ticks)
        send_log = RateLimitedLog(log)
        malformed_log = RateLimitedLog(log)

        loop = PacedLoop(period_s)
        now = time.monotonic()
        core.enable(now)
        rt.state = "CALIBRATING"
        safety_events = _report_transitions(rt, core)

        last = now
        announced = False
        shutdown_deadline: float | None = None
        while True:
            now = loop.next_tick()
            tick_ns = time.time_ns()
            dt = now - last
            last = now
            query = control_queries.try_recv()
            while query is not None:
                control_answered += 1
                ok, payload = core.control(str(query.parameters), now)
                log.info("control %s → %s", query.parameters, payload.decode())
                if ok:
                    # This device's own key: a query over every device ('*') is
                    # answered once per device, each reply saying whose it is.
                    query.reply(rt.keys.torque_control, payload)
                else:
                    query.reply_err(payload)
                query.drop()
                query = control_queries.try_recv()
            if rt.stop_event.is_set() and shutdown_deadline is None:
                core.shut_down(now, supervisor_gone=rt.supervisor_gone)
                shutdown_deadline = now + core.params.fade_time_s + 0.2
            if actuator_alive.gone and not actuator_gone_told:
                actuator_gone_told = True
                core.fault(now, "motor_emul service gone")
            malformed = core.malformed
            core.receive(now, reader.read())
            if core.malformed != malformed:
                malformed_log.warning("dropped CAN frame: %s", core.last_malformed)
            phase_feed.drain(on_phase)
            waited_for_estimates = False
            if waiter is not None and not fresh_stamps_ns:
                deadline_ns = waiter.deadline_ns(tick_ns)
                if deadline_ns is not None:
                    waited_for_estimates = True
                    taken_at_ns = _wait_for_estimates(
                        phase_feed, on_phase, fresh_stamps_ns, len(sides), deadline_ns
                    )
                    waiter.waited(taken_at_ns - tick_ns, bool(fresh_stamps_ns))
                    # The tick acts now: its time and time step include the wait.
                    waited_s = (taken_at_ns - tick_ns) * 1e-9
                    now += waited_s
                    dt += waited_s
                    last = now
            if fresh_stamps_ns:
                if aligner is not None:
                    # An estimate the wait caught would have gone to the next tick: the
                    # aligner is told so, and steers as it would without the wait.
                    late_ns = round(period_s * 1e9) if waited_for_estimates else 0
                    loop.shift(
                        sum(
                            aligner.observe((tick_ns + late_ns - stamp) * 1e-9)
                            for stamp in fresh_stamps_ns
                        )
                    )
                if waiter is not None:
                    waiter.taken(fresh_stamps_ns)
                fresh_stamps_ns.clear()
            frames = core.step(
                now,
                dt,
                {side: phases[side].get() for side in sides},
                phase_source_alive=phase_alive.alive and not imu_alive.gone,
            )
            if frames:
                try:
                    # Both legs' frames leave together: one datagram on exo-loopback.
                    send_raw(bus, frames)
                except BUS_IO_ERRORS as exc:
                    send_log.warning("CAN send failed: %s", exc)
                    core.unsent()
                else:
                    send_ns = time.time_ns()
                    for leg in core.sent(send_ns):
                        # The stamp is the CAN send time, so a recording's IMU→CAN
                        # latency (exo trace) is exactly the one this node measures.
                        telemetry.add(
                            state_pubs[leg.state.side],
                            leg.state,
                            origin_ns=leg.origin_ns,
                            stamp_ns=send_ns,
                        )
            telemetry.tick()
            rt.state = "/".join(state.name for state in core.states)
            if not announced and core.calibrated:
                # Only a calibrated torque service counts as up, so the IMU stream
                # (and thus assistance) starts on a ready actuator.
                rt.ready()
                announced = True
            if shutdown_deadline is not None and (core.finished or now > shutdown_deadline):
                break

        telemetry.flush()
        _record_metrics(rt, core, reader, bus, loop, safety_events, config)
        if aligner is not None:
            rt.metrics["loop"]["phase_alignment"] = {
                "margin_ms": aligner.margin_s * 1e3,
                "estimates_on_time": aligner.hits,
                "estimates_a_tick_late": aligner.misses,
                "ticks_moved_ms": aligner.shifted_s * 1e3,
            }
        if waiter is not None:
            rt.metrics["loop"]["phase_wait"] = {
                "waits": waiter.waits,
                "estimates_caught": waiter.caught,
                "waited_ms": waiter.waited_ns * 1e-6,
            }
        rt.metrics["phase_service_lost"] = phase_alive.lost
        rt.metrics["control_queries"] = control_answered
    return 0


def _phase_timing(
    config: ExoConfig, period_s: float
) -> tuple[TickAligner | None, EstimateWait | None]:
    """The tick aligner, and the brief wait for a due estimate that is late
    (services/torque/tick_alignment.py), as the config asks."""
    if not config.torque.align_ticks_to_phase:
        return None, None
    aligner = TickAligner(
        period_s,
        margin_s=min(config.torque.tick_alignment_margin_s, 0.4 * period_s),
        min_margin_s=min(0.1e-3, 0.2 * period_s),
    )
    waiter = (
        EstimateWait(
            round(1e9 / config.imu_bridge.rate_hz),
            round(period_s * 1e9),
            round(min(config.torque.phase_wait_s, 0.5 * period_s) * 1e9),
        )
        if config.torque.phase_wait_s > 0
        else None
    )
    return aligner, waiter


def _report_transitions(rt: NodeRuntime, core: TorqueCore) -> list[dict[str, object]]:
    """Log, publish and keep every safety transition of either leg."""
    events: list[dict[str, object]] = []
    # The launcher's events carry wall time; so does each transition, so a reader can
    # tell a drop-out mid-walk from the one the end of the stream brings.
    wall_minus_monotonic_s = time.time() - time.monotonic()

    def on_transition(event: SafetyEvent) -> None:
        events.append({**asdict(event), "t_wall_s": event.t_s + wall_minus_monotonic_s})
        log.info("safety: %s", events[-1])
        rt.publish_event({"kind": "safety", **events[-1]})

    for controller in core.controllers.values():
        controller.safety.on_transition = on_transition
    return events


def _record_metrics(
    rt: NodeRuntime,
    core: TorqueCore,
    reader: BusReader,
    bus: can.BusABC,
    loop: PacedLoop,
    safety_events: list[dict[str, object]],
    config: ExoConfig,
) -> None:
    conversation = core.metrics()
    rt.metrics.update(
        {
            "can": {
                "interface": config.can.interface,
                "channel": public_channel(config.can.channel),
                **conversation["can"],  # type: ignore[dict-item]
                "receive_errors": reader.receive_errors,
                **bus_loss_stats(bus),
            },
            "imu_to_can_ms": conversation["imu_to_can_ms"],
            "loop": {
                "ticks": loop.stats.ticks,
                "overruns": loop.stats.overruns,
                "max_lateness_ms": loop.stats.max_lateness_s * 1e3,
                # Seconds after the loop's first tick (0 when it was never late).
                "max_lateness_after_s": loop.stats.max_lateness_at_s - loop.started_s
                if loop.stats.max_lateness_s > 0
                else 0.0,
                "max_lateness_wall_s": loop.stats.max_lateness_wall_s or None,
            },
            "safety_events": safety_events,
        }
    )
