"""Motor emulator node: CAN frames in, replies + torque-sensor frames out, knee truth from Zenoh.

The thin shell around :class:`~services.motor_emul.core.MotorEmulatorCore`. One loop on
the main thread: receive a frame (or time out, ``motor_emul.recv_timeout_s``), advance
the core to the time the frame reached the bus (its bus stamp, see ``bus_time``;
``time.monotonic()`` when no frame came), take the knee truth for that time
``exo/{device}/sim/truth/{side}``, hand the frame to the core and send what it returns at
once. Frames queued while the host froze this process thus act on the physics when
they arrived, not all at once on resume; only their replies are late. Every frame
already waiting is handled in the same turn, and their replies leave together (one
datagram on exo-loopback for both legs).

Faults: ``motor_emul.faults`` are scheduled on the emulator clock (seconds since start)
by the core itself; a scenario's ``can_fault`` events (``imu_bridge.scenario``) are
released here once the knee playback's simulation time reaches them (the playback offset
maps this clock onto the truth stream's simulation clock). Delayed replies are sent by
``core.poll`` on every loop turn, and the receive wait ends when the next one is due.
"""

from __future__ import annotations

import logging
import time

from exolink.can_bus import (
    BUS_IO_ERRORS,
    CanBusError,
    bus_loss_stats,
    bus_of,
    recv_raw,
    send_raw,
)
from exolink.can_loopback import ERROR, EXTENDED, REMOTE
from exolink.config import ExoConfig
from exolink.firmware_variants import ranges_for_firmware
from exolink.messages import SIDES, GaitTruth
from exolink.node import NodeRuntime
from exolink.scenario import load_scenario
from exolink.zenoh_session import RateLimitedLog
from services.motor_emul.bus_time import frame_arrival_s
from services.motor_emul.core import MotorEmulatorCore
from services.motor_emul.faults import ScenarioFaultSchedule
from services.motor_emul.knee_playback import KneePlayback

log = logging.getLogger("exo.motor_emul")

# Consecutive failed sends after which the bus is considered gone (fail loudly).
MAX_CONSECUTIVE_SEND_ERRORS = 50
# Frames taken in one turn beyond the first (a flood cannot hold the loop), and frames
# per send (exo-loopback's datagram limit).
MAX_BATCH = 32
MAX_FRAMES_PER_SEND = 16


def main(config: ExoConfig) -> int:
    emul = config.motor_emul
    ranges = ranges_for_firmware(config.can.firmware)
    core = MotorEmulatorCore.from_config(emul, ranges, t0_s=time.monotonic(), seed=config.run.seed)
    sides = list(emul.motor_ids)
    scenario_name = config.imu_bridge.scenario
    scenario_faults = ScenarioFaultSchedule.from_scenario(
        load_scenario(scenario_name) if scenario_name else None
    )
    malformed_log = RateLimitedLog(log)
    send_log = RateLimitedLog(log)
    received = sent = send_errors = consecutive_send_errors = 0
    knee_updates = 0
    faults_released = 0
    max_step_s = 0.0
    max_backlog_s = 0.0

    with NodeRuntime("motor_emul", config) as rt, bus_of(config.can) as bus:
        knees = {side: KneePlayback(delay_s=emul.knee_playback_delay_s) for side in sides}

        # The wearer's knees come through a subscription the loop drains each turn (no
        # callback thread to wake), each sample placed at its publisher's send time on
        # this clock, so the drain's own delay does not enter the playback offset. The
        # truths come in batches, taken as columns: no message object per sample.
        truth_feed = rt.subscribe_columns(
            rt.keys.all_truth, GaitTruth, only_keys=[rt.keys.truth(side) for side in sides]
        )
        knee_of_code = {SIDES.index(side): knee for side, knee in knees.items()}

        def take_truths() -> None:
            wall_to_mono = time.monotonic() - time.time()
            for rows in truth_feed.drain():
                for code in set(rows["side"].tolist()):
                    knee = knee_of_code.get(code)
                    if knee is None:  # a leg this emulator does not drive
                        continue
                    mine = rows[rows["side"] == code] if len(rows) > 1 else rows
                    knee.push_many(
                        (mine["stamp_ns"] * 1e-9 + wall_to_mono).tolist(),
                        mine["sim_time_s"].tolist(),
                        mine["knee_angle_rad"].astype(float).tolist(),
                        mine["knee_velocity_rad_s"].astype(float).tolist(),
                    )

        rt.ready()
        log.info(
            "emulating motors %s on %s:%s (k_c %.0f N·m/rad, step %.0f µs)",
            emul.motor_ids, config.can.interface, config.can.channel,
            core.motor(sides[0]).params.k_c, core.dt_s * 1e6,
        )  # fmt: skip

        def send_all(frames: list[tuple[int, bytes]]) -> None:
            # A reply and its torque-sensor frame leave together (one datagram on
            # exo-loopback, so the controller wakes once for both).
            nonlocal sent, send_errors, consecutive_send_errors
            if not frames or bus_lost_at is not None:
                return
            try:
                send_raw(bus, frames)
            except BUS_IO_ERRORS as exc:
                send_errors += len(frames)
                consecutive_send_errors += 1
                send_log.warning("CAN send failed: %s", exc)
                if consecutive_send_errors >= MAX_CONSECUTIVE_SEND_ERRORS:
                    raise CanBusError(f"CAN send keeps failing: {exc}") from exc
            else:
                sent += len(frames)
                consecutive_send_errors = 0

        def advance_world(now: float) -> list[tuple[int, bytes]]:
            """Physics to ``now``, the wearer's knees, due scenario faults; the delayed
            replies now due."""
            nonlocal knee_updates, faults_released
            core.advance_to(now)
            take_truths()
            states = [(side, knees[side].at(now)) for side in sides]
            offsets = [k.offset_s for k in knees.values() if k.offset_s is not None]
            for side, state in states:
                if state is not None:
                    core.set_human_knee(side, state.theta_rad, state.theta_dot_rad_s)
                    knee_updates += 1
            if scenario_faults.pending and offsets:
                sim_now = now - min(offsets) - emul.knee_playback_delay_s
                for fault in scenario_faults.due(sim_now, now - core.t0_s):
                    core.schedule_fault(fault)
                    faults_released += 1
                    log.warning("scenario fault at sim t %.3f s: %s", sim_now, fault)
            return core.poll(now)

        advanced_to = time.monotonic()
        bus_lost_at: float | None = None
        try:
            while not rt.stop_event.is_set():
                timeout_s = emul.recv_timeout_s
                due_s = core.next_delayed_due_s
                if due_s is not None:
                    timeout_s = min(timeout_s, max(due_s - time.monotonic(), 0.0))
                frames = []
                if bus_lost_at is not None:
                    rt.stop_event.wait(timeout_s)
                else:
                    try:
                        # Every frame already here is handled in this turn (both legs'
                        # commands come in one datagram) and answered in one datagram.
                        frames = recv_raw(bus, MAX_BATCH, timeout=timeout_s)
                    except BUS_IO_ERRORS as exc:
                        if rt.stop_event.is_set():
                            break
                        # A driver whose bus is cut runs on: no command reaches it, so
                        # its watchdog zeroes the current, as the firmware's does.
                        bus_lost_at = time.monotonic()
                        log.error(
                            "CAN bus lost (%r): emulating on without it; the "
                            "drivers' watchdogs hold the motors at zero current",
                            exc,
                        )
                outgoing: list[tuple[int, bytes]] = []
                sent_at: float | None = None
                for msg in frames or [None]:
                    started = time.perf_counter()
                    if msg is None or msg[3] != sent_at:
                        # Frames sent together carry one bus stamp: the physics, the
                        # knees, the faults and the delayed replies move once for them.
                        mono_now = time.monotonic()
                        now = (
                            mono_now
                            if msg is None
                            else frame_arrival_s(
                                msg[3], time.time(), mono_now, not_before_s=advanced_to
                            )
                        )
                        advanced_to = now
                        max_backlog_s = max(max_backlog_s, mono_now - now)
                        outgoing.extend(advance_world(now))
                    if msg is None:
                        continue
                    arbitration_id, flags, data, sent_at = msg
                    received += 1
                    malformed_before = core.malformed
                    outgoing.extend(
                        core.handle_frame(
                            now,
                            arbitration_id,
                            data,
                            is_extended_id=bool(flags & EXTENDED),
                            is_remote_frame=bool(flags & REMOTE),
                            is_error_frame=bool(flags & ERROR),
                        )
                    )
                    if core.malformed != malformed_before:
                        malformed_log.warning(
                            "dropped malformed CAN frame: %s", core.last_malformed
                        )
                    max_step_s = max(max_step_s, time.perf_counter() - started)
                for k in range(0, len(outgoing), MAX_FRAMES_PER_SEND):
                    send_all(outgoing[k : k + MAX_FRAMES_PER_SEND])
        finally:
            firmware = {m.motor_id: m.firmware for m in core.motors.values()}
            wall_minus_mono = time.time() - time.monotonic()
            rt.metrics.update(
                bus_lost_wall_s=None if bus_lost_at is None else bus_lost_at + wall_minus_mono,
                frames_received=received,
                frames_sent=sent,
                malformed=core.malformed,
                ignored=core.ignored,
                handled=core.handled,
                lost_to_faults=core.lost,
                faults_dropped=core.faults.dropped,
                faults_silenced=core.faults.silenced,
                faults_delayed=core.faults.delayed,
                scenario_faults_released=faults_released,
                send_errors=send_errors,
                knee_updates=knee_updates,
                knee_underflows={side: k.underflows for side, k in knees.items()},
                max_frame_processing_ms=max_step_s * 1e3,
                max_frame_backlog_ms=max_backlog_s * 1e3,
                watchdog_trips={mid: fw.watchdog_trips for mid, fw in firmware.items()},
                # Wall clock, to line up with the launcher's events and CAN traces.
                watchdog_trips_wall_s={
                    mid: [t + wall_minus_mono for t in fw.watchdog_trip_times_s]
                    for mid, fw in firmware.items()
                },
                commands_ignored={mid: fw.commands_ignored for mid, fw in firmware.items()},
                motors=core.telemetry(),
                k_c_nm_per_rad=core.motor(sides[0]).params.k_c,
                physics_dt_s=core.dt_s,
                **bus_loss_stats(bus),
            )
    return 0
