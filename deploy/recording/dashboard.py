"""The rerun dashboard: default blueprint, and a sink that turns exo messages into it.

The services know nothing of rerun. Whoever observes the stack feeds this sink:
the launcher's monitor (``exo up --rerun`` / ``--rerun-save``), ``exo dashboard``
(a Zenoh peer of its own, plus a CAN reader) and ``exo convert --to rrd`` (a
recording). The blueprint is built by small functions returning containers.

Panels (per leg unless noted): IMU gyro/accel of thigh and shank; phase estimated
vs true; torque reference vs measured; motor current and (estimated) voltage;
state machine log (all legs); CAN frame rate and error counters; latency per hop
(IMU → phase → torque → CAN); a 2-D leg stick figure from thigh and knee angles.

Motor current is the reply's torque divided by k_t·n, and voltage the motor model
R·i + k_b·n·ω at the reply's velocity, with the actuator's Table 3 parameters: the
MIT reply carries neither directly, so both are labelled as estimates.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb

from exolink import keys
from exolink.messages import (
    IMU_SENSORS,
    GaitTruth,
    ImuFrame,
    ImuSample,
    Message,
    PhaseEstimate,
    StatusReport,
    TorqueMeasured,
    TorqueRef,
    TorqueState,
)

APP_ID = "exo"
TIMELINE = "sim_time"
WALL_TIMELINE = "wall_time"
CAN_RATE_PERIOD_S = 0.5
THIGH_M, SHANK_M = 0.38, 0.36  # stick figure segment lengths (a ~1.55 m child)


# --- blueprint ------------------------------------------------------------------------


def imu_views(side: str) -> rrb.Container:
    return rrb.Vertical(
        *(
            rrb.TimeSeriesView(
                origin=f"/{side}/imu/{segment}",
                name=f"{side} {segment} IMU (gyro rad/s, accel m/s²)",
            )
            for segment in ("thigh", "shank")
        ),
        name=f"{side} IMU",
    )


def leg_column(side: str) -> rrb.Container:
    return rrb.Vertical(
        imu_views(side),
        rrb.TimeSeriesView(origin=f"/{side}/phase", name=f"{side}: phase estimated vs true [%]"),
        rrb.TimeSeriesView(
            origin=f"/{side}/torque", name=f"{side}: torque reference vs measured [N m]"
        ),
        rrb.TimeSeriesView(
            origin=f"/{side}/motor", name=f"{side}: motor current [A] and voltage [V] (est.)"
        ),
        name=side,
    )


def system_column() -> rrb.Container:
    return rrb.Vertical(
        rrb.TextLogView(origin="/state", name="state machine"),
        rrb.TimeSeriesView(origin="/can/rate_hz", name="CAN frame rate [Hz]"),
        rrb.TimeSeriesView(origin="/can/errors", name="CAN error counters"),
        rrb.TimeSeriesView(origin="/latency", name="latency per hop [ms]"),
        rrb.Spatial2DView(
            origin="/stick",
            name="leg stick figure",
            visual_bounds=rrb.VisualBounds2D(x_range=[-0.6, 0.6], y_range=[-0.05, 0.8]),
        ),
        name="system",
    )


def build_blueprint(sides: tuple[str, ...] = keys.LEG_SIDES) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            *(leg_column(side) for side in sides),
            system_column(),
            column_shares=[2] * len(sides) + [2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


PANEL_NAMES = (
    "left IMU",
    "right IMU",
    "phase estimated vs true",
    "torque reference vs measured",
    "motor current",
    "state machine",
    "CAN frame rate",
    "CAN error counters",
    "latency per hop",
    "leg stick figure",
)


# --- the sink ---------------------------------------------------------------------------


def _actuator_constants() -> tuple[float, float, float]:
    from services.motor_emul.actuator import ActuatorParams

    p = ActuatorParams.from_table3()
    return p.k_t * p.gear_ratio, p.r_ohm, p.k_b * p.gear_ratio


class DashboardSink:
    """Logs exo messages into a rerun recording, decimated per signal. Thread-safe."""

    def __init__(
        self,
        *,
        save: Path | None = None,
        connect_url: str | None = None,
        decimation: dict[str, int] | None = None,
        can_from_torque: bool = False,
        recording_id: str | None = None,
    ) -> None:
        if (save is None) == (connect_url is None):
            raise ValueError("give exactly one of save (an .rrd path) or connect_url")
        # One recording per device: a viewer shows several exos side by side.
        self._rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        if save is not None:
            self._rec.save(str(save), default_blueprint=build_blueprint())
        else:
            # A viewer the user started on loopback (rerun --bind 127.0.0.1); never serve.
            self._rec.connect_grpc(connect_url, default_blueprint=build_blueprint())
        self._decimation = {
            "imu": 5,
            "phase": 5,
            "truth": 5,
            "torque": 5,
            "latency": 5,
            "stick": 10,
            **(decimation or {}),
        }
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._sim_t = 0.0
        self._states: dict[str, str] = {}
        self._phase_stamp: dict[str, deque[tuple[int, int]]] = {}
        self._first_source: dict[str, object] = {}  # side → the PhaseSource it started on
        self._used_origin: dict[str, int] = {}
        self._can_counts: dict[str, int] = {}
        self._can_errors: dict[str, int] = {"error_frames": 0, "unknown_ids": 0}
        self._can_window_start: float | None = None
        # Scalars are buffered per entity and sent as columns: one rr.log costs ~0.1 ms
        # here, which at the stack's rates would cost the observer most of a core.
        self._series: dict[str, tuple[list[float], list[int], list[float]]] = {}
        self._buffered = 0
        self._last_send = time.monotonic()
        self._k_tn, self._r_ohm, self._k_bn = _actuator_constants()
        # Without a bus reader, the CAN panels count the torque service's command
        # frames (one TorqueState each) and the motors' reported error codes.
        self._can_from_torque = can_from_torque
        self._static()

    def _static(self) -> None:
        for side, color in (("left", [80, 160, 255]), ("right", [255, 140, 60])):
            for name, c in (("estimate", color), ("true", [120, 120, 120])):
                self._rec.log(
                    f"/{side}/phase/{name}", rr.SeriesLines(colors=[c], names=name), static=True
                )
            for name in ("reference", "measured"):
                self._rec.log(f"/{side}/torque/{name}", rr.SeriesLines(names=name), static=True)
            for segment in ("thigh", "shank"):
                for kind in ("gyro", "accel"):
                    for axis in "xyz":
                        self._rec.log(
                            f"/{side}/imu/{segment}/{kind}/{axis}",
                            rr.SeriesLines(names=f"{kind} {axis}"),
                            static=True,
                        )

    def _due(self, kind: str, path: str) -> bool:
        n = self._counts.get(path, 0)
        self._counts[path] = n + 1
        return n % self._decimation[kind] == 0

    def _time(self, sim_t: float | None, stamp_ns: int) -> None:
        """Set the time of what is logged next.

        Messages without a sample time (torque, CAN) are placed on ``sim_time``
        through the offset between the IMU stream's sample times and send stamps,
        fixed at the first sample: independent of the order in which an observer
        drains its topics (the stream is paced at 1x wall time in ``exo up``).
        """
        if sim_t is not None:
            if self._offset_s is None and stamp_ns:
                self._offset_s = sim_t - stamp_ns * 1e-9
        elif stamp_ns and self._offset_s is not None:
            sim_t = stamp_ns * 1e-9 + self._offset_s
        if sim_t is not None:
            self._sim_t = sim_t
        if stamp_ns:
            self._stamp_ns = stamp_ns

    _stamp_ns = 0
    _offset_s: float | None = None

    def _set_time(self) -> None:
        # For the few entities logged one by one (text, stick figure).
        self._rec.set_time(TIMELINE, duration=self._sim_t)
        if self._stamp_ns:
            self._rec.set_time(WALL_TIMELINE, timestamp=self._stamp_ns * 1e-9)

    def _scalar(self, path: str, value: float | list[float]) -> None:
        if isinstance(value, list | tuple):
            for axis, v in zip("xyz", value, strict=False):
                self._scalar(f"{path}/{axis}", v)
            return
        series = self._series.get(path)
        if series is None:
            series = self._series[path] = ([], [], [])
        series[0].append(self._sim_t)
        series[1].append(self._stamp_ns)
        series[2].append(value)
        self._buffered += 1
        if self._buffered >= 20_000 or time.monotonic() - self._last_send > 0.25:
            self._send_series()

    def _send_series(self) -> None:
        for path, (sim_t, stamps, values) in self._series.items():
            if not values:
                continue
            rr.send_columns(
                path,
                indexes=[
                    rr.TimeColumn(TIMELINE, duration=sim_t),
                    rr.TimeColumn(WALL_TIMELINE, timestamp=[ns * 1e-9 for ns in stamps]),
                ],
                columns=rr.Scalars.columns(scalars=values),
                recording=self._rec,
            )
            sim_t.clear()
            stamps.clear()
            values.clear()
        self._buffered = 0
        self._last_send = time.monotonic()

    # --- messages -------------------------------------------------------------------
    def on_message(self, message: Message) -> None:
        with self._lock:
            if isinstance(message, ImuFrame):
                self._imu_frame(message)
            elif isinstance(message, ImuSample):
                self._imu(message)
            elif isinstance(message, PhaseEstimate):
                self._phase(message)
            elif isinstance(message, GaitTruth):
                self._truth(message)
            elif isinstance(message, TorqueState):
                self._torque_ref(message.as_ref())
                self._torque_measured(message.as_measured())
            elif isinstance(message, TorqueRef):
                self._torque_ref(message)
            elif isinstance(message, TorqueMeasured):
                self._torque_measured(message)

    def _imu_frame(self, m: ImuFrame) -> None:
        if not self._due("imu", "/imu"):
            return
        self._time(m.sim_time_s, m.stamp_ns)
        for side, segment in IMU_SENSORS:
            reading = m.reading(side, segment)
            if side != "center" and reading is not None:
                self._scalar(f"/{side}/imu/{segment}/gyro", list(reading[0]))
                self._scalar(f"/{side}/imu/{segment}/accel", list(reading[1]))

    def _imu(self, m: ImuSample) -> None:
        base = f"/{m.side}/imu/{m.segment}"
        if m.side != "center" and self._due("imu", base):
            self._time(m.sim_time_s, m.stamp_ns)
            self._scalar(f"{base}/gyro", list(m.gyro))
            self._scalar(f"{base}/accel", list(m.accel))

    def _phase(self, m: PhaseEstimate) -> None:
        stamps = self._phase_stamp.setdefault(m.side, deque(maxlen=2000))
        stamps.append((m.origin_ns, m.stamp_ns))
        self._transition(f"{m.side} gait", m.state.name, m.sim_time_s)
        # Which IMUs the estimate comes from: a lost shank shows as a switch to "thigh".
        self._transition(f"{m.side} phase source", m.source.name.lower(), m.sim_time_s)
        if self._due("phase", f"/{m.side}/phase"):
            self._time(m.sim_time_s, m.origin_ns)
            self._scalar(f"/{m.side}/phase/estimate", m.phase_pct)
            # A band at 100 % while the leg runs on other sensors than it started with
            # (its shank IMU lost: the thigh-only fallback; or no usable IMU at all).
            usual = self._first_source.setdefault(m.side, m.source)
            self._scalar(f"/{m.side}/phase/fallback", 100.0 if m.source != usual else math.nan)
        if self._due("latency", f"/latency/imu_to_phase/{m.side}"):
            self._scalar(f"/latency/imu_to_phase/{m.side}", (m.stamp_ns - m.origin_ns) / 1e6)

    def _truth(self, m: GaitTruth) -> None:
        if not self._due("truth", f"/{m.side}/truth"):
            return
        self._time(m.sim_time_s, m.stamp_ns)
        self._scalar(f"/{m.side}/phase/true", m.phase_pct if m.walking else math.nan)
        if self._due("stick", f"/stick/{m.side}"):
            self._stick(m)

    def _stick(self, m: GaitTruth) -> None:
        # Sagittal plane, walking towards +x, hip at the origin; rerun's 2-D y axis
        # points down. The right leg is drawn 0.05 m aside so both stay visible.
        hip = (0.05 if m.side == "right" else -0.05, 0.0)
        thigh = m.thigh_angle_rad
        shank = thigh - m.knee_angle_rad
        knee = (hip[0] + THIGH_M * math.sin(thigh), hip[1] + THIGH_M * math.cos(thigh))
        ankle = (knee[0] + SHANK_M * math.sin(shank), knee[1] + SHANK_M * math.cos(shank))
        color = [80, 160, 255] if m.side == "left" else [255, 140, 60]
        self._set_time()
        self._rec.log(
            f"/stick/{m.side}", rr.LineStrips2D([[hip, knee, ankle]], colors=[color], radii=0.012)
        )

    def _torque_ref(self, m: TorqueRef) -> None:
        self._transition(f"{m.side} torque", m.assist_state.name, m.sim_time_s)
        stamps = self._phase_stamp.get(m.side)
        if stamps and self._used_origin.get(m.side) != m.origin_ns:
            for origin, phase_stamp in reversed(stamps):
                if origin == m.origin_ns:
                    self._used_origin[m.side] = origin
                    if self._due("latency", f"/latency/imu_to_can/{m.side}"):
                        self._time(None, m.stamp_ns)
                        self._scalar(
                            f"/latency/phase_to_torque/{m.side}", (m.stamp_ns - phase_stamp) / 1e6
                        )
                        self._scalar(
                            f"/latency/imu_to_can/{m.side}", (m.stamp_ns - m.origin_ns) / 1e6
                        )
                    break

    def _torque_measured(self, m: TorqueMeasured) -> None:
        if self._can_from_torque:
            self._count_can(
                m.stamp_ns / 1e9,
                f"commands_sent_{m.side}",
                m.stamp_ns,
                motor_error=m.error_code != 0,
            )
        if not self._due("torque", f"/{m.side}/torque"):
            return
        self._time(None, m.stamp_ns)
        self._scalar(f"/{m.side}/torque/reference", m.ref_nm)
        self._scalar(f"/{m.side}/torque/measured", m.measured_nm)
        current = m.motor_torque_nm / self._k_tn
        self._scalar(f"/{m.side}/motor/current_a", current)
        self._scalar(
            f"/{m.side}/motor/voltage_v_est",
            self._r_ohm * current + self._k_bn * m.motor_velocity_rad_s,
        )
        self._scalar(f"/{m.side}/motor/temperature_c", m.temperature_c)

    def _transition(self, machine: str, state: str, sim_t: float) -> None:
        if self._states.get(machine) != state:
            self._states[machine] = state
            self._time(sim_t, 0)
            self._set_time()
            self._rec.log("/state", rr.TextLog(f"{machine}: {state}", level="INFO"))

    def on_status(self, report: StatusReport) -> None:
        with self._lock:
            if report.service == "torque":
                self._transition("torque service", report.state, self._sim_t)

    def log_event(self, text: str) -> None:
        with self._lock:
            self._set_time()
            self._rec.log("/state", rr.TextLog(text, level="WARN"))

    # --- CAN ---------------------------------------------------------------------------
    def on_can(self, t_s: float, name: str, *, error: bool = False, stamp_ns: int = 0) -> None:
        """Count one frame; rates are logged every CAN_RATE_PERIOD_S of ``t_s``."""
        with self._lock:
            if error:
                self._can_errors["error_frames"] += 1
            elif name == "UNKNOWN":
                self._can_errors["unknown_ids"] += 1
            self._count_can(t_s, name, stamp_ns)

    def _count_can(self, t_s: float, name: str, stamp_ns: int, motor_error: bool = False) -> None:
        if motor_error:
            self._can_errors["motor_error_replies"] = (
                self._can_errors.get("motor_error_replies", 0) + 1
            )
        self._can_counts[name] = self._can_counts.get(name, 0) + 1
        if self._can_window_start is None:
            self._can_window_start = t_s
        elapsed = t_s - self._can_window_start
        if elapsed >= CAN_RATE_PERIOD_S:
            self._time(None, stamp_ns)
            for frame_name, n in self._can_counts.items():
                self._scalar(f"/can/rate_hz/{frame_name}", n / elapsed)
            for kind, n in self._can_errors.items():
                self._scalar(f"/can/errors/{kind}", float(n))
            self._can_counts = {}
            self._can_window_start = t_s

    def close(self) -> None:
        with self._lock:
            self._send_series()
            self._rec.flush()
            self._rec.disconnect()


def can_name_table() -> dict[int, str]:
    from exolink.dbc import load_dbc

    return {m.frame_id: m.name for m in load_dbc().messages}


def _interrupted(*_: object) -> None:
    raise KeyboardInterrupt


def run_dashboard(
    config: Any,
    *,
    save: Path | None,
    viewer_url: str | None,
    duration_s: float | None,
    read_can: bool,
    every_device: bool = False,
) -> None:
    """``exo dashboard``: a Zenoh peer (and CAN client) feeding the sink until stopped;
    ``every_device`` draws each device reached in a recording of its own."""
    import zenoh

    from deploy.recording.recorder import CanTap
    from exolink.can_bus import open_bus
    from exolink.errors import DecodeError
    from exolink.messages import decode_all
    from exolink.zenoh_session import open_session

    sinks: dict[str, DashboardSink] = {}

    def _device_of(key: str) -> str:
        return (keys.split_device(key)[0] or keys.DEFAULT_DEVICE) if every_device else ""

    def sink_for(key: str) -> DashboardSink:
        """One sink, or with every device, one per device (its own recording and .rrd)."""
        device = _device_of(key)
        sink = sinks.get(device)
        if sink is None:
            path = save
            if save is not None and device:
                path = save.with_name(f"{save.stem}-{device}{save.suffix}")
            sink = sinks[device] = DashboardSink(
                save=path, connect_url=viewer_url, recording_id=device or None
            )
        return sink

    if not every_device:
        sink_for("")
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (a launcher stopping it) ends the dashboard as Ctrl-C does: the
        # recordings are closed whole.
        signal.signal(signal.SIGTERM, _interrupted)
    names = can_name_table()
    bus = open_bus(config.can) if read_can else None
    tap = CanTap(bus, capacity=300_000) if bus is not None else None
    deadline = None if duration_s is None else time.monotonic() + duration_s
    try:
        with open_session(config.zenoh, config.run.device) as session:
            # One device: the blueprint draws one exoskeleton's legs (--device picks it);
            # --device '*' draws every device the session reaches, each in its own recording.
            watched = (
                keys.EVERYTHING if every_device else keys.for_device(config.run.device).all_data
            )
            sub = session.declare_subscriber(watched, zenoh.handlers.FifoChannel(100_000))
            while deadline is None or time.monotonic() < deadline:
                handled = 0
                sample = sub.try_recv()
                while sample is not None and handled < 10_000:
                    handled += 1
                    key, payload = str(sample.key_expr), sample.payload.to_bytes()
                    try:
                        if keys.is_status(key):
                            # A device that only reports status (the station's own
                            # services) gets no recording of its own.
                            if not every_device or _device_of(key) in sinks:
                                sink_for(key).on_status(StatusReport.decode(payload))
                        else:
                            messages = decode_all(payload)
                            target = sink_for(key)
                            for message in messages:
                                target.on_message(message)
                    except DecodeError:
                        pass  # counted by the services themselves; nothing to draw
                    sample = sub.try_recv()
                if tap is not None:
                    tap.poll()
                while tap is not None and tap.frames and not every_device:
                    frame = tap.frames.popleft()
                    sink_for("").on_can(
                        frame.timestamp_ns / 1e9,
                        names.get(frame.arbitration_id, "UNKNOWN"),
                        error=frame.is_error_frame,
                        stamp_ns=frame.timestamp_ns,
                    )
                if not handled:
                    time.sleep(0.005)
            sub.undeclare()
    except KeyboardInterrupt:
        pass
    finally:
        if bus is not None:
            bus.shutdown()
        for sink in sinks.values():
            sink.close()
