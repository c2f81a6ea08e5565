"""Torque service node: Zenoh phase in, MIT-mode CAN commands out at 1 kHz.

The core (:mod:`services.torque.controller`) decides; this shell only moves
bytes and reads clocks. At the start of every tick the loop drains the CAN bus
without blocking into one-slot "latest" holders, then steps each leg. Its
telemetry (one TorqueState per leg per tick) leaves in batches of a few ticks
(``torque.telemetry_batch_ticks``): the observers need every tick, not within
the millisecond, and one burst per batch costs a fraction of a wake-up per tick.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import can
import numpy as np
import zenoh

from exolink import keys
from exolink.can_bus import (
    BUS_IO_ERRORS,
    bus_loss_stats,
    bus_of,
    public_channel,
    recv_raw,
    send_raw,
)
from exolink.can_codec import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    SET_ZERO,
    MitRanges,
    MitReply,
    TorqueSensorReading,
    classify_frame,
)
from exolink.can_loopback import ERROR, EXTENDED, REMOTE, RawFrame, message_of
from exolink.clock import PacedLoop
from exolink.config import ExoConfig
from exolink.errors import CanProtocolError
from exolink.firmware import ranges_for_firmware
from exolink.messages import AssistState, PhaseEstimate, TorqueInputs, TorqueState
from exolink.node import NodeRuntime
from exolink.zenoh_session import (
    LatestValue,
    PolledSubscription,
    RateLimitedLog,
    TelemetryBatch,
)
from services.torque import user_control
from services.torque.controller import (
    BusAction,
    ControllerParams,
    LegController,
    LegInputs,
    frame_for,
)
from services.torque.safety import SafetyEvent
from services.torque.tick_alignment import EstimateWait, TickAligner

log = logging.getLogger("exo.torque")


@dataclass
class MotorLink:
    """What the bus reader has seen from one motor (written by one thread only)."""

    motor_id: int
    reply: tuple[MitReply, float] | None = None
    sensor: tuple[TorqueSensorReading, float] | None = None
    awaiting_reply: bool = False
    sent_at_s: float = 0.0
    commands_sent: int = 0
    replies_received: int = 0
    sensor_frames: int = 0
    timeouts: int = 0
    replies_after_next_command: int = 0
    latencies_ns: list[int] = field(default_factory=list)
    last_phase_seq: int = -1
    phase_superseded: int = 0


class BusDrain:
    """Takes in every frame that reached the bus since the last tick, on the loop itself.

    A reader thread would wake for each of the 4 frames the motors send per tick and
    hand the GIL back and forth with the loop; the loop reads them once per tick
    instead, without blocking (``recv(timeout=0)``), before it decides. A reply that
    came during the sleep is thus as fresh as a reader thread would have made it.
    """

    # Far above the 4 frames per tick of two motors: a flood cannot hold the loop.
    MAX_FRAMES_PER_TICK = 64

    def __init__(self, bus: can.BusABC, ranges: MitRanges, links: dict[int, MotorLink]) -> None:
        self._bus = bus
        self._ranges = ranges
        self._links = links
        self.malformed = 0
        self.foreign = 0
        # (motor id, what it was) of the foreign frames since the loop last looked.
        self.foreign_frames: list[tuple[int, str]] = []
        self.receive_errors = 0
        self._malformed_log = RateLimitedLog(log)
        self._error_log = RateLimitedLog(log)

    def drain(self, now: float) -> None:
        try:
            frames = recv_raw(self._bus, self.MAX_FRAMES_PER_TICK)
        except BUS_IO_ERRORS as exc:
            self.receive_errors += 1
            self._error_log.warning("CAN receive failed: %s", exc)
            return
        for frame in frames:
            self._take(frame, now)

    def _take(self, frame: RawFrame, now: float) -> None:
        arbitration_id, flags, data, _ = frame
        if flags & (EXTENDED | ERROR | REMOTE):
            self.malformed += 1
            self._malformed_log.warning("dropped unexpected CAN frame %s", message_of(frame))
            return
        if arbitration_id in self._links:
            # A frame on our motor's id that we did not send: another node commanding
            # our motor (we never read our own frames back). Never acted on; the loop
            # FAULTs that leg (LegController.external_fault).
            self.foreign += 1
            self.foreign_frames.append((arbitration_id, describe_command(data)))
            return
        try:
            decoded = classify_frame(arbitration_id, data, self._ranges)
        except CanProtocolError as exc:
            self.malformed += 1
            self._malformed_log.warning("dropped malformed CAN frame: %s", exc)
            return
        if isinstance(decoded, MitReply):
            link = self._links.get(decoded.motor_id)
            if link is not None:
                link.reply = (decoded, now)
                link.replies_received += 1
                link.awaiting_reply = False
        elif isinstance(decoded, TorqueSensorReading):
            link = self._links.get(decoded.sensor_id)
            if link is not None:
                link.sensor = (decoded, now)
                link.sensor_frames += 1


class PeerLiveliness:
    """Tracks one peer's liveliness token (``exo/alive/{service}``)."""

    def __init__(self, rt: NodeRuntime, service: str) -> None:
        self.service = service
        self.alive = False
        self.seen = False
        self.lost = 0
        rt.declare(
            rt.session.liveliness().declare_subscriber(
                keys.alive(service), self._on_change, history=True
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
    ranges = ranges_for_firmware(config.can.firmware)
    params = ControllerParams.from_config(config.torque)
    sides = list(config.torque.sides)
    links = {
        config.torque.motor_ids[side]: MotorLink(config.torque.motor_ids[side]) for side in sides
    }
    controllers = {side: LegController(side, params) for side in sides}
    side_of_motor = {config.torque.motor_ids[side]: side for side in sides}
    sign = config.torque.mounting_sign

    with NodeRuntime("torque", config) as rt, bus_of(config.can) as bus:
        phases = {side: LatestValue[PhaseEstimate]() for side in sides}

        period_s = 1.0 / config.torque.rate_hz
        aligner = (
            TickAligner(
                period_s,
                margin_s=min(config.torque.tick_alignment_margin_s, 0.4 * period_s),
                min_margin_s=min(0.1e-3, 0.2 * period_s),
            )
            if config.torque.align_ticks_to_phase
            else None
        )
        # A due estimate that is late is waited for, briefly (tick_alignment.EstimateWait).
        waiter = (
            EstimateWait(
                round(1e9 / config.imu_bridge.rate_hz),
                round(period_s * 1e9),
                round(min(config.torque.phase_wait_s, 0.5 * period_s) * 1e9),
            )
            if aligner is not None and config.torque.phase_wait_s > 0
            else None
        )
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
            keys.ALL_PHASE, PhaseEstimate, only_keys=[keys.phase(side) for side in sides]
        )
        state_pubs = {side: rt.publisher(keys.torque_state(side), TorqueState) for side in sides}
        phase_alive = PeerLiveliness(rt, "phase")
        # The IMU source's death stops the estimates too: caught at once through its
        # token, not 16 ms later by the phase timeout. And the emulated actuator's, for
        # the same reason (a real actuator has no token; its reply timeout applies).
        imu_alive = PeerLiveliness(rt, "imu_bridge")
        actuator_alive = PeerLiveliness(rt, "motor_emul")
        actuator_gone_told = False
        # Polled by the loop (no callback): user commands run on the control thread.
        control_queries = rt.declare(rt.session.declare_queryable(keys.TORQUE_CONTROL))
        control_answered = 0
        reader = BusDrain(bus, ranges, links)
        telemetry = TelemetryBatch(config.torque.telemetry_batch_ticks)
        send_log = RateLimitedLog(log)

        loop = PacedLoop(period_s)
        now = time.monotonic()
        for controller in controllers.values():
            controller.enable(now)
        rt.state = "CALIBRATING"
        safety_events: list[dict[str, object]] = []

        # The launcher's events carry wall time; so does each transition, so a reader
        # can tell a drop-out mid-walk from the one the end of the stream brings.
        wall_minus_monotonic_s = time.time() - time.monotonic()

        def on_transition(event: SafetyEvent) -> None:
            safety_events.append({**asdict(event), "t_wall_s": event.t_s + wall_minus_monotonic_s})
            log.info("safety: %s", safety_events[-1])
            rt.publish_event({"kind": "safety", **safety_events[-1]})

        for controller in controllers.values():
            controller.safety.on_transition = on_transition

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
                ok, payload = user_control.handle(str(query.parameters), controllers, now)
                log.info("control %s → %s", query.parameters, payload.decode())
                if ok:
                    query.reply(query.key_expr, payload)
                else:
                    query.reply_err(payload)
                query.drop()
                query = control_queries.try_recv()
            if rt.stop_event.is_set() and shutdown_deadline is None:
                for controller in controllers.values():
                    if rt.supervisor_gone:
                        controller.stop_now(now, "supervisor gone")
                    else:
                        controller.request_disable()
                shutdown_deadline = now + params.fade_time_s + 0.2
            if actuator_alive.gone and not actuator_gone_told:
                actuator_gone_told = True
                for controller in controllers.values():
                    controller.external_fault(now, "motor_emul service gone")
            reader.drain(now)
            if reader.foreign_frames:
                for motor_id, description in reader.foreign_frames:
                    side = side_of_motor.get(motor_id)
                    if side is not None:
                        controllers[side].external_fault(
                            now, f"foreign frame for this motor: {description} to motor {motor_id}"
                        )
                reader.foreign_frames.clear()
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
            decided = []
            for side in sides:
                controller = controllers[side]
                link = links[config.torque.motor_ids[side]]
                if link.awaiting_reply and now - link.sent_at_s > params.reply_timeout_s:
                    link.timeouts += 1  # no reply within the reply timeout
                    link.awaiting_reply = False
                latest_phase = phases[side].get()
                reply = link.reply
                sensor = link.sensor
                # The core works in the assistance frame (extension positive).
                measured_nm = sign * sensor[0].torque_nm if sensor else None
                inputs = LegInputs(
                    phase=latest_phase[0] if latest_phase else None,
                    phase_received_s=latest_phase[1] if latest_phase else None,
                    sensor_torque_nm=measured_nm,
                    sensor_received_s=sensor[1] if sensor else None,
                    reply=reply[0] if reply else None,
                    reply_received_s=reply[1] if reply else None,
                    output_velocity_rad_s=sign * reply[0].velocity if reply else None,
                    knee_flexion_rad=-sign * reply[0].position if reply else None,
                    phase_source_alive=phase_alive.alive and not imu_alive.gone,
                )
                out = controller.step(now, dt, inputs)
                data = frame_for(out.action, sign * out.command_nm, ranges)
                if data is not None:
                    decided.append((side, link, out, inputs, measured_nm, reply, data))
            if decided:
                try:
                    # Both legs' frames leave together: one datagram on exo-loopback.
                    send_raw(bus, [(d[1].motor_id, d[6]) for d in decided])
                except BUS_IO_ERRORS as exc:
                    send_log.warning("CAN send failed: %s", exc)
                    decided.clear()
            send_ns = time.time_ns()
            for side, link, out, inputs, measured_nm, reply, _data in decided:
                if link.awaiting_reply:
                    # The previous reply has not arrived yet (it may still come).
                    link.replies_after_next_command += 1
                link.awaiting_reply = True
                link.sent_at_s = now
                link.commands_sent += 1
                phase_msg = inputs.phase
                if (
                    out.action == BusAction.COMMAND
                    and phase_msg is not None
                    and phase_msg.seq != link.last_phase_seq
                ):
                    if link.last_phase_seq >= 0 and phase_msg.seq > link.last_phase_seq + 1:
                        # Estimates replaced by a newer one before any command used
                        # them have no IMU→CAN latency of their own.
                        link.phase_superseded += phase_msg.seq - link.last_phase_seq - 1
                    link.last_phase_seq = phase_msg.seq
                    link.latencies_ns.append(send_ns - phase_msg.origin_ns)
                sim_time = phase_msg.sim_time_s if phase_msg is not None else 0.0
                motor = reply[0] if reply else None
                telemetry.add(
                    state_pubs[side],
                    TorqueState(
                        side=side,
                        motor_id=link.motor_id,
                        assist_state=out.state,
                        # The 6-byte mini-cheetah reply has no error or temperature.
                        error_code=int(motor.error or 0) if motor else 0,
                        inputs=(TorqueInputs.REPLY if motor else 0)
                        | (TorqueInputs.SENSOR if measured_nm is not None else 0),
                        sim_time_s=sim_time,
                        ref_nm=out.ref_nm,
                        assist_scale=out.assist_scale,
                        phase_pct=0.0 if out.phase_pct != out.phase_pct else out.phase_pct,
                        command_nm=out.command_nm,
                        measured_nm=measured_nm if measured_nm is not None else 0.0,
                        motor_position_rad=motor.position if motor else 0.0,
                        motor_velocity_rad_s=motor.velocity if motor else 0.0,
                        motor_torque_nm=motor.torque if motor else 0.0,
                        temperature_c=float(motor.temperature_c)
                        if motor and motor.temperature_c is not None
                        else math.nan,
                    ),
                    origin_ns=phase_msg.origin_ns if phase_msg is not None else None,
                    # The stamp is the CAN send time, so a recording's IMU→CAN latency
                    # (exo trace) is exactly the one this node measures.
                    stamp_ns=send_ns,
                )
            telemetry.tick()
            rt.state = "/".join(c.state.name for c in controllers.values())
            if not announced and all(
                c.state != AssistState.CALIBRATING for c in controllers.values()
            ):
                # Only a calibrated torque service counts as up, so the IMU stream
                # (and thus assistance) starts on a ready actuator.
                rt.ready()
                announced = True
            if shutdown_deadline is not None and (
                all(c.finished for c in controllers.values()) or now > shutdown_deadline
            ):
                break

        telemetry.flush()
        _record_metrics(rt, links, reader, bus, loop, safety_events, config)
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


def describe_command(data: bytes) -> str:
    """What a frame sent to a motor asks of it, for the safety event."""
    special = {
        ENTER_MOTOR_MODE: "ENTER_MOTOR_MODE",
        EXIT_MOTOR_MODE: "EXIT_MOTOR_MODE",
        SET_ZERO: "SET_ZERO",
    }.get(data)
    if special is not None:
        return special
    return "a command" if len(data) == 8 else f"a {len(data)}-byte frame"


def _record_metrics(
    rt: NodeRuntime,
    links: dict[int, MotorLink],
    reader: BusDrain,
    bus: can.BusABC,
    loop: PacedLoop,
    safety_events: list[dict[str, object]],
    config: ExoConfig,
) -> None:
    latencies = (
        np.array([ns for link in links.values() for ns in link.latencies_ns], dtype=float) / 1e6
    )
    rt.metrics.update(
        {
            "can": {
                "interface": config.can.interface,
                "channel": public_channel(config.can.channel),
                "commands_sent": sum(link.commands_sent for link in links.values()),
                "replies_received": sum(link.replies_received for link in links.values()),
                "sensor_frames": sum(link.sensor_frames for link in links.values()),
                "timeouts": sum(link.timeouts for link in links.values()),
                "replies_after_next_command": sum(
                    link.replies_after_next_command for link in links.values()
                ),
                "malformed": reader.malformed,
                "foreign_commands": reader.foreign,
                "receive_errors": reader.receive_errors,
                **bus_loss_stats(bus),
            },
            "imu_to_can_ms": {
                "count": int(latencies.size),
                "superseded": sum(link.phase_superseded for link in links.values()),
                "p50": float(np.percentile(latencies, 50)) if latencies.size else None,
                "p99": float(np.percentile(latencies, 99)) if latencies.size else None,
                "max": float(latencies.max()) if latencies.size else None,
            },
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
