"""The launcher's observer: subscribes to every topic, counts, keeps the signals the
report needs, and optionally streams a decimated copy to a rerun ``.rrd``.

It is a Zenoh peer like any service, so what it counts is what crossed the wire.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from exolink import keys
from exolink.config import ZenohConfig
from exolink.errors import DecodeError
from exolink.messages import (
    AssistState,
    GaitState,
    GaitTruth,
    PhaseEstimate,
    StatusReport,
    TorqueMeasured,
    decode_any,
)
from exolink.zenoh_session import RateLimitedLog, TopicCounters, open_session

log = logging.getLogger("exo.monitor")

# What the report needs. IMU topics are left to their consumers (who count every
# sample and every sequence gap): subscribing to 2500 samples/s here would only
# load the machine the control chain runs on.
WATCHED_KEYS = ("exo/sim/truth/*", "exo/*/phase", "exo/*/torque/measured", "exo/status/*")
MONITOR_QUEUE = 1_000_000  # samples: over two minutes of the full stack's traffic


@dataclass
class LegSeries:
    truth_t: list[float] = field(default_factory=list)
    truth_phase: list[float] = field(default_factory=list)
    truth_walking: list[bool] = field(default_factory=list)
    est_t: list[float] = field(default_factory=list)
    est_phase: list[float] = field(default_factory=list)
    est_standing: list[bool] = field(default_factory=list)
    torque_ref: list[float] = field(default_factory=list)
    torque_measured: list[float] = field(default_factory=list)
    torque_command: list[float] = field(default_factory=list)
    torque_walking: list[bool] = field(default_factory=list)
    torque_assisting: list[bool] = field(default_factory=list)
    walking_now: bool = False


class RerunSink:
    """A decimated live copy of the main signals in a rerun recording saved to disk."""

    def __init__(self, path: Path, decimation: int = 5) -> None:
        import rerun as rr

        self._rr = rr
        self._rec = rr.RecordingStream("exo")
        self._rec.save(str(path))
        self._decimation = decimation
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._send_blueprint()

    def _send_blueprint(self) -> None:
        import rerun.blueprint as rrb

        views = []
        for side in keys.LEG_SIDES:
            views.append(rrb.Vertical(
                rrb.TimeSeriesView(origin=f"/{side}/phase", name=f"{side}: phase est vs true"),
                rrb.TimeSeriesView(origin=f"/{side}/torque",
                                   name=f"{side}: torque ref vs measured"),
                rrb.TimeSeriesView(origin=f"/{side}/knee", name=f"{side}: knee angle"),
                name=side))
        self._rec.send_blueprint(rrb.Blueprint(rrb.Horizontal(*views)))

    def log_scalar(self, path: str, t_s: float, value: float, *, every: bool = False) -> None:
        with self._lock:
            n = self._counts.get(path, 0)
            self._counts[path] = n + 1
            if not every and n % self._decimation:
                return
            self._rec.set_time("sim_time", duration=t_s)
            self._rec.log(path, self._rr.Scalars(value))

    def log_text(self, path: str, t_s: float, text: str) -> None:
        with self._lock:
            self._rec.set_time("sim_time", duration=t_s)
            self._rec.log(path, self._rr.TextLog(text))

    def close(self) -> None:
        with self._lock:
            self._rec.flush()
            self._rec.disconnect()


class Monitor:
    def __init__(self, zenoh_settings: ZenohConfig, rerun_path: Path | None = None) -> None:
        self.counters = TopicCounters()
        self.legs: dict[str, LegSeries] = {side: LegSeries() for side in keys.LEG_SIDES}
        self.status: dict[str, StatusReport] = {}
        self.stream_started = threading.Event()
        self.alive: set[str] = set()
        self.alive_changed = threading.Condition()
        self._last_sim_t = 0.0
        self._lock = threading.Lock()
        self._malformed_log = RateLimitedLog(log)
        self._rerun = RerunSink(rerun_path) if rerun_path is not None else None
        self._session = open_session(zenoh_settings)
        # Samples queue up in Zenoh's own FIFO (no GIL needed) and a drain thread
        # handles them: a busy launcher then never back-pressures the control chain.
        self._watched = [zenoh.KeyExpr(k) for k in WATCHED_KEYS]
        self._data = [self._session.declare_subscriber(k, zenoh.handlers.FifoChannel(MONITOR_QUEUE))
                      for k in WATCHED_KEYS]
        self._draining = True
        self._drain_thread = threading.Thread(target=self._drain, name="monitor-drain",
                                              daemon=True)
        self._drain_thread.start()
        self._handles: list[Any] = [
            self._session.liveliness().declare_subscriber(keys.ALL_ALIVE, self._on_alive,
                                                          history=True),
        ]

    def announce(self) -> None:
        """Declare ``exo/alive/monitor`` (after the subscribers, so they are matched)."""
        self._handles.append(self._session.liveliness().declare_token(keys.alive("monitor")))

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
            self.alive_changed.wait_for(lambda: all(s in self.alive for s in services),
                                        timeout=timeout_s)
            return [s for s in services if s not in self.alive]

    # --- data ---------------------------------------------------------------
    def watches(self, key: str) -> bool:
        """Whether the monitor subscribes to ``key`` (and so can vouch for its delivery)."""
        expr = zenoh.KeyExpr(key)
        return any(w.intersects(expr) for w in self._watched)

    def _drain(self) -> None:
        while True:
            handled = 0
            for subscriber in self._data:
                sample = subscriber.try_recv()
                while sample is not None:
                    self._on_sample(sample)
                    handled += 1
                    sample = subscriber.try_recv()
            if not handled:
                if not self._draining:
                    return
                time.sleep(0.002)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        try:
            if key.startswith("exo/status/"):
                report = StatusReport.decode(payload)
                self.status[report.service] = report
                return
            message = decode_any(payload)
        except DecodeError as exc:
            self.counters.count_malformed(key)
            self._malformed_log.warning("monitor dropped malformed payload on %s: %s", key, exc)
            return
        self.counters.count_received(key, message.seq)
        if isinstance(message, GaitTruth):
            if not self.stream_started.is_set():
                self.stream_started.set()
            self._last_sim_t = message.sim_time_s
            self._on_truth(message)
        elif isinstance(message, PhaseEstimate):
            self._on_phase(message)
        elif isinstance(message, TorqueMeasured):
            self._on_torque(message)

    def _on_truth(self, m: GaitTruth) -> None:
        leg = self.legs[m.side]
        with self._lock:
            leg.truth_t.append(m.sim_time_s)
            leg.truth_phase.append(m.phase_pct if m.walking else np.nan)
            leg.truth_walking.append(m.walking)
            leg.walking_now = m.walking
        if self._rerun:
            self._rerun.log_scalar(f"/{m.side}/phase/true", m.sim_time_s,
                                   m.phase_pct if m.walking else np.nan)
            self._rerun.log_scalar(f"/{m.side}/knee/angle_deg", m.sim_time_s,
                                   float(np.degrees(m.knee_angle_rad)))

    def _on_phase(self, m: PhaseEstimate) -> None:
        leg = self.legs[m.side]
        with self._lock:
            leg.est_t.append(m.sim_time_s)
            leg.est_phase.append(m.phase_pct)
            leg.est_standing.append(m.state == GaitState.STANDING)
        if self._rerun:
            self._rerun.log_scalar(f"/{m.side}/phase/estimate", m.sim_time_s, m.phase_pct)

    def _on_torque(self, m: TorqueMeasured) -> None:
        leg = self.legs[m.side]
        with self._lock:
            leg.torque_ref.append(m.ref_nm)
            leg.torque_measured.append(m.measured_nm)
            leg.torque_command.append(m.command_nm)
            leg.torque_walking.append(leg.walking_now)
            leg.torque_assisting.append(m.assist_state == AssistState.ASSIST)
        if self._rerun:
            t = self._last_sim_t
            self._rerun.log_scalar(f"/{m.side}/torque/reference", t, m.ref_nm)
            self._rerun.log_scalar(f"/{m.side}/torque/measured", t, m.measured_nm)

    def log_event(self, text: str) -> None:
        if self._rerun:
            self._rerun.log_text("/events", self._last_sim_t, text)

    # --- end ----------------------------------------------------------------
    def close(self) -> None:
        self._draining = False
        self._drain_thread.join(timeout=30)
        self._handles.extend(self._data)
        for handle in self._handles:
            try:
                handle.undeclare()
            except Exception as exc:  # noqa: BLE001 - shutting down anyway
                log.debug("undeclare failed: %s", exc)
        self._session.close()
        if self._rerun:
            self._rerun.close()

    def arrays(self, side: str) -> dict[str, np.ndarray]:
        leg = self.legs[side]
        with self._lock:
            return {name: np.asarray(getattr(leg, name)) for name in (
                "truth_t", "truth_phase", "truth_walking", "est_t", "est_phase",
                "est_standing", "torque_ref", "torque_measured", "torque_command",
                "torque_walking", "torque_assisting")}
