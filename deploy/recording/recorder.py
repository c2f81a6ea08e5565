"""The recorder node (``exo record``): every Zenoh topic and every CAN frame into MCAP.

It is its own OS process, so it can be started, SIGKILLed and restarted like any
service. Threads and why:

- Zenoh samples queue in Zenoh's own ring channel (Rust side, no GIL): a busy
  recorder drains its sockets, so the chain's publishers (congestion control DROP:
  they never wait on a reader) do not drop what it should record. The ring
  is bounded (``queue_capacity``): a writer that falls that far behind loses the
  oldest samples, which then show as sequence gaps, instead of growing without bound
  (a 4-million-sample FIFO took 12.6 GB and was OOM-killed on a CPU-starved host).
  Queued samples can each pin a Zenoh receive batch, so the bound is in samples, small.
- A CAN reader thread only reads frames and appends them to a bounded deque; frames
  that find it full are counted (``can_frames_dropped``).
- The main thread drains both, hands the bytes to :class:`RecordingCore` and owns
  the MCAP writer (:class:`~deploy.recording.mcap_writer.FastMcapWriter`). Under
  ``exo up`` the launcher gives the process's Zenoh and CAN threads real-time
  priority and leaves this thread at normal priority: a backlog then waits in the
  queue instead of starving the threads that keep sockets drained (its own, and
  the launcher monitor's, which run below it). It finishes a chunk every
  ``flush_period_s`` (default 50 ms) and pushes it to the OS, so a SIGKILL loses
  at most that much plus what was still queued; ``exo recover`` turns such a file
  into a complete one.

On SIGTERM/SIGINT it drains what is queued, writes the summary and index and the
statistics JSON (``{run.stats_dir}/recorder.json``, metrics ``recording``).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from deploy.recording.core import CanFrameIn, RecordingCore
from deploy.recording.mcap_writer import FastMcapWriter
from exolink import keys
from exolink.can_bus import BUS_IO_ERRORS, open_bus, recv_pending
from exolink.config import ExoConfig
from exolink.node import NodeRuntime

log = logging.getLogger("exo.recorder")

SERVICE = "recorder"
PROFILE = "exo"


@dataclass
class RecorderOptions:
    out: Path
    flush_period_s: float = 0.05
    chunk_size: int = 512 * 1024
    record_can: bool = True
    decode_can: bool = False
    # Every device's keys by default (a station records every exoskeleton it reaches);
    # keys.for_device(D).all_data for one.
    key_expr: str = keys.EVERYTHING
    # A queued Zenoh sample can pin its whole receive batch: 300 000 of them reached
    # 8 GB. 50 000 is 5 s of the full stack's traffic, a few hundred MB at most.
    queue_capacity: int = 50_000
    can_queue_capacity: int = 300_000
    duration_s: float | None = None
    compression: str = "lz4"

    def __post_init__(self) -> None:
        if not 0 < self.flush_period_s <= 10:
            raise ValueError(f"flush_period_s must be in (0, 10], got {self.flush_period_s}")
        if self.compression not in ("lz4", "none"):
            raise ValueError(f"compression must be lz4 or none, got {self.compression!r}")


# A batch this large means a backlog; below it the loop sleeps between batches, so a
# steady stream is taken in bursts of a few milliseconds, not one wake-up per sample.
BACKLOG_BATCH = 20_000
POLL_PERIOD_S = 0.002


class CanTap:
    """Takes in every frame on the bus, polled by the write loop (no reader thread).

    A thread blocked in ``recv`` woke for every datagram (2 000 a second for two legs)
    and traded the GIL with the writer each time; polled every few milliseconds, one
    non-blocking read takes everything the socket holds. Frames keep the sender's
    bus time stamp; their receive stamp is the poll's.
    """

    MAX_FRAMES_PER_POLL = 20_000

    def __init__(self, bus: Any, capacity: int) -> None:
        self.bus = bus
        self.frames: deque[CanFrameIn] = deque()
        self.capacity = capacity
        self.dropped = 0
        self.errors = 0

    def poll(self) -> int:
        try:
            batch = recv_pending(self.bus, self.MAX_FRAMES_PER_POLL)
        except BUS_IO_ERRORS as exc:
            self.errors += 1
            if self.errors <= 5 or self.errors % 1000 == 0:
                log.error("CAN receive failed: %r (%d so far)", exc, self.errors)
            return 0
        now_ns = time.time_ns()
        frames = self.frames
        for frame in batch:
            if len(frames) >= self.capacity:
                self.dropped += 1
                continue
            frames.append(
                CanFrameIn(
                    now_ns,
                    frame.arbitration_id,
                    bytes(frame.data),
                    frame.is_extended_id,
                    frame.is_remote_frame,
                    frame.is_error_frame,
                    float(frame.timestamp or 0.0),
                )
            )
        return len(batch)


class _DbcDecoder:
    def __init__(self) -> None:
        from deploy.can_tools import BusMonitor

        self.monitor = BusMonitor()

    def signals(self, frame: CanFrameIn) -> dict[str, Any] | None:
        self.monitor.observe(
            0.0,
            frame.arbitration_id,
            frame.data,
            is_extended_id=frame.is_extended_id,
            is_remote_frame=frame.is_remote_frame,
            is_error_frame=frame.is_error_frame,
        )
        stats = self.monitor.ids.get(frame.arbitration_id)
        return dict(stats.last_signals) if stats is not None else None


def _can_names() -> dict[int, str]:
    from exolink.dbc import load_dbc

    return {m.frame_id: m.name for m in load_dbc().messages}


def run_recorder(config: ExoConfig, options: RecorderOptions) -> int:
    """Record until SIGTERM/SIGINT (or ``duration_s``); return the exit code."""
    options.out.parent.mkdir(parents=True, exist_ok=True)
    with NodeRuntime(SERVICE, config) as rt:
        stream = options.out.open("wb")
        writer = FastMcapWriter(
            stream,
            chunk_size=options.chunk_size,
            compression="lz4" if options.compression == "lz4" else "",
        )
        writer.start(profile=PROFILE, library="exo-middleware recorder")
        decoder = _DbcDecoder() if options.decode_can else None
        core = RecordingCore(
            writer,
            can_channel=config.can.channel if options.record_can else "",
            can_device=config.run.device if options.record_can else None,
            can_names=_can_names(),
        )
        subscriber = rt.declare(
            rt.session.declare_subscriber(
                options.key_expr, zenoh.handlers.RingChannel(options.queue_capacity)
            )
        )
        bus = open_bus(config.can) if options.record_can else None
        tap = CanTap(bus, options.can_queue_capacity) if bus is not None else None
        writer.add_metadata(
            "exo",
            {
                "config": config.model_dump_json(),
                "key_expr": options.key_expr,
                "can_channel": config.can.channel,
                "device": config.run.device,
                "actuator_profile": config.motor_emul.actuator_profile,
            },
        )
        rt.ready()
        log.info(
            "recording %s (and %s) to %s",
            options.key_expr,
            "CAN" if tap is not None else "no CAN",
            options.out,
        )
        started = time.monotonic()
        counts = _write_loop(rt, subscriber, tap, core, writer, decoder, options, started)
        if tap is not None:
            bus.shutdown()  # type: ignore[union-attr]
        writer.finish()
        stream.close()
        elapsed = time.monotonic() - started
        size = options.out.stat().st_size
        messages = (
            sum(t["messages"] for t in core.sequences.as_dict().values())
            + core.can_frames
            + core.raw_payloads
        )
        rt.metrics["recording"] = {
            "path": str(options.out),
            "bytes": size,
            "wall_s": elapsed,
            "messages": messages,
            "write_rate_msgs_per_s": messages / elapsed if elapsed > 0 else None,
            "write_rate_mb_per_s": size / 1e6 / elapsed if elapsed > 0 else None,
            "flush_period_s": options.flush_period_s,
            "chunk_size": options.chunk_size,
            "compression": options.compression,
            "max_batch": counts["max_batch"],
            # What the writer could sustain: messages per second of its busy time.
            "writer_busy_s": counts["busy_s"],
            "writer_capacity_msgs_per_s": messages / counts["busy_s"] if counts["busy_s"] else None,
            "can_read_errors": tap.errors if tap is not None else 0,
            "can_frames_dropped": tap.dropped if tap is not None else 0,
            **core.summary(),
        }
        log.info(
            "recorded %d messages (%d gaps) into %s: %.1f MB in %.1f s",
            messages,
            core.sequences.total_gaps,
            options.out,
            size / 1e6,
            elapsed,
        )
    return 0


# How long past --duration what is still in flight is written.
DEADLINE_GRACE_S = 0.2


def _write_loop(
    rt: NodeRuntime,
    subscriber: Any,
    tap: CanTap | None,
    core: RecordingCore,
    writer: FastMcapWriter,
    decoder: _DbcDecoder | None,
    options: RecorderOptions,
    started: float,
) -> dict[str, Any]:
    next_flush = time.monotonic() + options.flush_period_s
    deadline = None if options.duration_s is None else started + options.duration_s
    frames = tap.frames if tap is not None else deque()
    on_payload = core.on_payload
    max_batch = 0
    busy_s = 0.0
    quiet_since: float | None = None
    while True:
        handled = 0
        batch_start = time.perf_counter()
        if tap is not None:
            tap.poll()
        sample = subscriber.try_recv()
        # Bounded batches, so CAN frames and flushes are never starved by a backlog.
        while sample is not None:
            on_payload(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            handled += 1
            if handled >= BACKLOG_BATCH:
                break
            sample = subscriber.try_recv()
        while frames:
            frame = frames.popleft()
            core.on_can(frame, decoder.signals(frame) if decoder is not None else None)
            handled += 1
        max_batch = max(max_batch, handled)
        if handled:
            busy_s += time.perf_counter() - batch_start
        now = time.monotonic()
        if now >= next_flush:
            writer.flush()
            next_flush = now + options.flush_period_s
        if deadline is not None and now >= deadline:
            rt.stop_event.set()
            if now >= deadline + DEADLINE_GRACE_S:
                # A live stack never goes quiet: a set duration ends here, not at the
                # first lull (which is what a stop request of the launcher waits for).
                return {"max_batch": max_batch, "busy_s": busy_s}
        if handled:
            quiet_since = None
            if handled >= BACKLOG_BATCH:
                continue  # behind: straight on with the next batch
        elif rt.stop_event.is_set():
            # Stop after 100 ms without traffic: what was in flight at the stop
            # request (the launcher stops the recorder last) is then written too.
            quiet_since = now if quiet_since is None else quiet_since
            if now - quiet_since > 0.1:
                return {"max_batch": max_batch, "busy_s": busy_s}
        time.sleep(POLL_PERIOD_S)
