"""The launcher's observer: subscribes to the chain's topics, counts, keeps the signals
the report needs, and optionally feeds the rerun dashboard
(:mod:`deploy.recording.dashboard`: saved to an ``.rrd`` or streamed to a viewer on
loopback).

It is a Zenoh peer like any service, so what it counts is what crossed the wire.
With a dashboard it also subscribes to the IMU frames.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from deploy.recording.dashboard import DashboardSink
from exolink import keys
from exolink.config import ZenohConfig
from exolink.errors import DecodeError
from exolink.message_columns import batch_items, decode_columns
from exolink.messages import (
    HEADER,
    HEADER_SIZE,
    SIDES,
    AssistState,
    GaitState,
    GaitTruth,
    Message,
    PhaseEstimate,
    StatusReport,
    TorqueState,
    decode_all,
    decode_any,
)
from exolink.zenoh_session import RateLimitedLog, TopicCounters, answer_flushes, open_session

log = logging.getLogger("exo.monitor")


def watched_keys(device: keys.DeviceKeys) -> tuple[str, ...]:
    """What the report needs. The IMU frames are left to their consumers (who count
    every frame and every sequence gap): subscribing here would only load the machine
    the control chain runs on."""
    return (device.all_truth, device.all_phase, device.all_torque_state, device.all_status)


def dashboard_keys(device: keys.DeviceKeys) -> tuple[str, ...]:
    return (device.imu_frame,)


# The IMU panels draw a frame per 10 ms of simulation time, whatever the stream's rate.
IMU_DASHBOARD_PERIOD_S = 0.01
_SIM_TIME = struct.Struct("<d")  # the first field of an ImuFrame's body
MONITOR_QUEUE = 1_000_000  # samples: over two minutes of the full stack's traffic
DRAIN_TIMEOUT_S = 120.0
DRAIN_BATCH = 256  # samples per key per round of the monitor's consumer


def stream_types(device: keys.DeviceKeys) -> dict[str, type[Message]]:
    """The streams the report keeps, by key: their payloads are decoded in bulk."""
    return {
        **{device.truth(side): GaitTruth for side in keys.LEG_SIDES},
        **{device.phase(side): PhaseEstimate for side in keys.LEG_SIDES},
        **{device.torque_state(side): TorqueState for side in keys.LEG_SIDES},
    }


class SimTimeGate:
    """Lets one frame through per ``period_s`` of simulation time, whatever the
    stream's rate. A time well before the last one let through is a new run: it passes,
    and the count starts over from it."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next_s = -float("inf")

    # Sample times are k / rate in floats: a frame a rounding error short of the
    # period is on time.
    TOLERANCE_S = 1e-6

    def due(self, sim_time_s: float) -> bool:
        next_s = self._next_s
        if sim_time_s >= next_s - self.TOLERANCE_S or sim_time_s < next_s - 2 * self.period_s:
            self._next_s = sim_time_s + self.period_s
            return True
        return False


@dataclass
class LegSeries:
    truth_t: list[float] = field(default_factory=list)
    truth_phase: list[float] = field(default_factory=list)
    truth_walking: list[bool] = field(default_factory=list)
    est_t: list[float] = field(default_factory=list)
    est_phase: list[float] = field(default_factory=list)
    est_standing: list[bool] = field(default_factory=list)
    est_source: list[int] = field(default_factory=list)
    torque_ref: list[float] = field(default_factory=list)
    torque_measured: list[float] = field(default_factory=list)
    torque_command: list[float] = field(default_factory=list)
    torque_assisting: list[bool] = field(default_factory=list)
    # Publish stamps (wall clock, s): a torque sample is matched to the truth of its
    # moment by time, not by which of them the monitor happened to take in first (it
    # drains one queue per key, and the torque service sends its telemetry in batches).
    truth_stamp_s: list[float] = field(default_factory=list)
    torque_stamp_s: list[float] = field(default_factory=list)

    def torque_walking(self) -> np.ndarray:
        """Whether the wearer walked (truth) at each torque sample's CAN send time."""
        torque_t = np.asarray(self.torque_stamp_s)
        truth_t = np.asarray(self.truth_stamp_s)
        if truth_t.size == 0:
            return np.zeros(torque_t.size, dtype=bool)
        order = np.argsort(truth_t, kind="stable")
        index = np.searchsorted(truth_t[order], torque_t, side="right") - 1
        walking = np.asarray(self.truth_walking, dtype=bool)[order]
        return np.where(index >= 0, walking[np.clip(index, 0, None)], False)


class Monitor:
    def __init__(
        self,
        zenoh_settings: ZenohConfig,
        rerun_path: Path | None = None,
        *,
        rerun_url: str | None = None,
        device: str = keys.DEFAULT_DEVICE,
    ) -> None:
        self.keys = keys.for_device(device)
        self._stream_types = stream_types(self.keys)
        self.counters = TopicCounters()
        self.legs: dict[str, LegSeries] = {side: LegSeries() for side in keys.LEG_SIDES}
        self.status: dict[str, StatusReport] = {}
        self.stream_started = threading.Event()
        self.stream_start_wall_s: float | None = None
        self.alive: set[str] = set()
        self.alive_changed = threading.Condition()
        self._lock = threading.Lock()
        self._malformed_log = RateLimitedLog(log)
        self._dashboard: DashboardSink | None = None
        self._imu_gate = SimTimeGate(IMU_DASHBOARD_PERIOD_S)
        # Raw item payloads per stream key, decoded in bulk (`_columns`).
        self._raw: dict[str, list[bytes]] = {}
        if rerun_path is not None or rerun_url is not None:
            # No CAN reader here: a python-can client costs the launcher ~10 % of a
            # core at the stack's frame rate, so the CAN panels count the commands
            # the torque service reports (one TorqueState per command frame).
            self._dashboard = DashboardSink(
                save=rerun_path,
                connect_url=None if rerun_path else rerun_url,
                can_from_torque=True,
                decimation={"imu": 1},
            )
        self._session = open_session(zenoh_settings, device)
        # Samples queue up in Zenoh's own FIFO (no GIL needed) and a drain thread
        # handles them: a busy launcher then never back-pressures the control chain.
        watched = watched_keys(self.keys) + (
            dashboard_keys(self.keys) if self._dashboard is not None else ()
        )
        self._watched = [zenoh.KeyExpr(k) for k in watched]
        self._data = [
            self._session.declare_subscriber(k, zenoh.handlers.FifoChannel(MONITOR_QUEUE))
            for k in watched
        ]

        self._draining = True
        # The launcher runs this consumer one real-time level below the process's
        # Zenoh threads, so a backlog never keeps them from draining the sockets.
        self.drain_tid: int | None = None
        self._drain_thread = threading.Thread(target=self._drain, name="monitor-drain", daemon=True)
        self._drain_thread.start()
        self._handles: list[Any] = [
            self._session.liveliness().declare_subscriber(
                self.keys.all_alive, self._on_alive, history=True
            ),
        ]

    def announce(self) -> None:
        """Declare ``exo/{device}/alive/monitor`` (after the subscribers, so they are
        matched)."""
        self._handles.append(answer_flushes(self._session, "monitor", self.keys))
        self._handles.append(self._session.liveliness().declare_token(self.keys.alive("monitor")))

    # --- liveliness -------------------------------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.alive_changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            self.alive_changed.notify_all()

    def wait_alive(self, services: list[str], timeout_s: float) -> list[str]:
        with self.alive_changed:
            self.alive_changed.wait_for(
                lambda: all(s in self.alive for s in services), timeout=timeout_s
            )
            return [s for s in services if s not in self.alive]

    # --- data ---------------------------------------------------------------
    def watches(self, key: str) -> bool:
        """Whether the monitor subscribes to ``key`` (and so can vouch for its delivery)."""
        expr = zenoh.KeyExpr(key)
        return any(w.intersects(expr) for w in self._watched)

    def _drain(self) -> None:
        self.drain_tid = threading.get_native_id()
        quiet_since: float | None = None
        while True:
            handled = 0
            behind = False
            for subscriber in self._data:
                # At most a batch per key per round: a key that arrives faster than this
                # consumer takes it (both legs' torque at 2 kHz, with the dashboard on)
                # would otherwise hold the loop and starve every other key, the truth
                # that marks the stream's start included.
                for _ in range(DRAIN_BATCH):
                    sample = subscriber.try_recv()
                    if sample is None:
                        break
                    self._on_sample(sample)
                    handled += 1
                else:
                    behind = True
            if handled:
                quiet_since = None
                if behind:
                    continue  # a full batch: more is waiting
                # Otherwise pause: a steady stream is then taken a few milliseconds at
                # a time, not one sample per wake-up (a polling loop that never slept).
            elif not self._draining:
                # Stop after 0.3 s of silence, not at the first empty poll: samples
                # still in flight when the stack stopped belong to the report too.
                now = time.monotonic()
                quiet_since = now if quiet_since is None else quiet_since
                if now - quiet_since > 0.3:
                    return
            time.sleep(0.002)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        if key == self.keys.imu_frame and self._dashboard is not None:
            # IMU frames are here only for the dashboard: count every one from its
            # header, decode only the ones the dashboard draws.
            if len(payload) < HEADER_SIZE + _SIM_TIME.size:
                self.counters.count_malformed(key)
                return
            self.counters.count_received(key, HEADER.unpack_from(payload)[3])
            if self._imu_gate.due(_SIM_TIME.unpack_from(payload, HEADER_SIZE)[0]):
                try:
                    self._dashboard.on_message(decode_any(payload))
                except DecodeError:
                    self.counters.count_malformed(key)
            return
        if keys.is_status(key):
            try:
                report = StatusReport.decode(payload)
            except DecodeError as exc:
                self.counters.count_malformed(key)
                self._malformed_log.warning("monitor dropped malformed status on %s: %s", key, exc)
                return
            self.status[report.service] = report
            if self._dashboard is not None:
                self._dashboard.on_status(report)
            return
        cls = self._stream_types.get(key)
        if cls is None:
            return  # another key under a watched wildcard
        if cls is GaitTruth and not self.stream_started.is_set():
            self._mark_stream_start(payload)
        try:
            items = batch_items(payload, cls)
        except DecodeError as exc:
            self.counters.count_malformed(key)
            self._malformed_log.warning("monitor dropped malformed payload on %s: %s", key, exc)
            return
        # Kept as bytes and decoded in bulk when the report asks (`arrays`): an object
        # per message here cost the launcher a tenth of a core (docs/performance.md).
        with self._lock:
            self._raw.setdefault(key, []).append(items)
        if self._dashboard is not None:
            try:
                for message in decode_all(payload, cls):
                    self._dashboard.on_message(message)
            except DecodeError:
                pass  # counted when the rows are judged

    def _mark_stream_start(self, payload: bytes) -> None:
        """When the stream began on the bridge's clock, not when this (lowest priority)
        consumer got to its first sample: a starved monitor can be seconds behind, and
        the launcher times scenario events from this."""
        try:
            first = decode_all(payload, GaitTruth)[0]
        except DecodeError:
            return
        self.stream_start_wall_s = first.stamp_ns * 1e-9 - first.sim_time_s
        self.stream_started.set()

    def _columns(self) -> None:
        """Decode what was kept since the last call into the per-leg series and the
        counters (each row judged as ``decode`` would)."""
        with self._lock:
            raw, self._raw = self._raw, {}
            for key, chunks in raw.items():
                cls = self._stream_types[key]
                rows, valid = decode_columns(cls, b"".join(chunks))
                bad = int((~valid).sum())
                if bad:
                    self.counters.count_malformed(key, bad)
                    self._malformed_log.warning(
                        "monitor dropped %d malformed %s on %s", bad, cls.__name__, key
                    )
                rows = rows[valid]
                self.counters.count_received_many(key, rows["seq"])
                self._take_rows(cls, rows)

    def _take_rows(self, cls: type[Message], rows: np.ndarray) -> None:
        for side in keys.LEG_SIDES:
            mine = rows[rows["side"] == SIDES.index(side)]
            if not mine.size:
                continue
            leg = self.legs[side]
            if cls is GaitTruth:
                walking = mine["walking"] != 0
                leg.truth_t.extend(mine["sim_time_s"].tolist())
                leg.truth_phase.extend(np.where(walking, mine["phase_pct"], np.nan).tolist())
                leg.truth_walking.extend(walking.tolist())
                leg.truth_stamp_s.extend((mine["stamp_ns"] * 1e-9).tolist())
            elif cls is PhaseEstimate:
                leg.est_t.extend(mine["sim_time_s"].tolist())
                leg.est_phase.extend(mine["phase_pct"].astype(float).tolist())
                leg.est_standing.extend((mine["state"] == GaitState.STANDING).tolist())
                leg.est_source.extend(mine["source"].tolist())
            else:
                leg.torque_ref.extend(mine["ref_nm"].astype(float).tolist())
                leg.torque_measured.extend(mine["measured_nm"].astype(float).tolist())
                leg.torque_command.extend(mine["command_nm"].astype(float).tolist())
                leg.torque_stamp_s.extend((mine["stamp_ns"] * 1e-9).tolist())
                leg.torque_assisting.extend((mine["assist_state"] == AssistState.ASSIST).tolist())

    def log_event(self, text: str) -> None:
        if self._dashboard is not None:
            self._dashboard.log_event(text)

    # --- end ----------------------------------------------------------------
    def close(self) -> None:
        self._draining = False
        # The report is built from what the monitor drained; on a starved host (and
        # more so with the dashboard on) it can be tens of seconds behind the stream.
        started = time.monotonic()
        self._drain_thread.join(timeout=DRAIN_TIMEOUT_S)
        if self._drain_thread.is_alive():
            log.error(
                "monitor still %s behind after %.0f s; the report misses messages",
                "draining",
                DRAIN_TIMEOUT_S,
            )
        elif time.monotonic() - started > 5:
            log.warning("monitor needed %.1f s to drain its queue", time.monotonic() - started)
        self._columns()
        self._handles.extend(self._data)
        for handle in self._handles:
            try:
                handle.undeclare()
            except Exception as exc:  # noqa: BLE001 - shutting down anyway
                log.debug("undeclare failed: %s", exc)
        self._session.close()
        if self._dashboard is not None:
            self._dashboard.close()

    def arrays(self, side: str) -> dict[str, np.ndarray]:
        self._columns()
        leg = self.legs[side]
        with self._lock:
            arrays = {
                name: np.asarray(getattr(leg, name))
                for name in (
                    "truth_t",
                    "truth_phase",
                    "truth_walking",
                    "est_t",
                    "est_phase",
                    "est_standing",
                    "est_source",
                    "torque_ref",
                    "torque_measured",
                    "torque_command",
                    "torque_assisting",
                    "torque_stamp_s",
                )
            }
            arrays["torque_walking"] = leg.torque_walking()
            return arrays
