"""The fleet report: each exo's own run, and what the station's recording received.

Everything here is read from files the run left (each exo's ``exo up`` report, the
cut exo's CAN trace, the station's MCAP), so the report is built after every process
and namespace is gone.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from exolink import keys
from exolink.config import load_config
from exolink.firmware_variants import ranges_for_firmware

if TYPE_CHECKING:
    from deploy.fleet.up import _Run

GAP_S = 0.1  # a silence longer than this in a device's 200 Hz IMU stream is a gap
SINGLE_LEG_NOTE = (
    "two exos and a station share one 2-core machine: a simulation of three computers, "
    "so each exo drives {sides} only; a real exo host runs both legs"
)


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"count": 0, "p50": None, "p99": None, "max": None}
    data = np.asarray(values)
    return {
        "count": int(data.size),
        "p50": round(float(np.percentile(data, 50)), 3),
        "p99": round(float(np.percentile(data, 99)), 3),
        "max": round(float(data.max()), 3),
    }


def _station_streams(path: Path) -> dict[str, dict[str, Any]]:
    """Per device: the station's receive times of its IMU frames (wall s), and the
    exo → station latency of each (recorder receive time − the exo's send stamp)."""
    from exolink.recording.reading import iter_messages

    streams: dict[str, dict[str, Any]] = {}
    for msg in iter_messages(path, tolerant=True):
        owner, below = keys.split_device(msg.topic)
        if owner is None or below != "imu" or not msg.is_exo_message:
            continue
        entry = streams.setdefault(owner, {"receive_s": [], "latency_ms": []})
        entry["receive_s"].append(msg.log_time_ns * 1e-9)
        entry["latency_ms"].append((msg.log_time_ns - msg.publish_time_ns) * 1e-6)
    return streams


def _gaps(receive_s: list[float]) -> list[tuple[float, float]]:
    times = np.asarray(receive_s)
    if times.size < 2:
        return []
    steps = np.diff(times)
    return [(float(times[i]), float(times[i + 1])) for i in np.flatnonzero(steps > GAP_S)]


def _first_after(receive_s: list[float], t_s: float) -> float | None:
    times = np.asarray(receive_s)
    later = times[times > t_s]
    return None if later.size == 0 else round(float(later[0] - t_s), 3)


def _longest_silence(receive_s: list[float], start_s: float, end_s: float) -> float | None:
    """The longest wait between two messages whose interval overlaps [start, end]. The
    recorder stamps a message when its write loop takes it in, so a recorder that is
    behind shifts a silence later; an overlapping interval still counts it whole."""
    times = np.asarray(receive_s)
    if times.size < 2:
        return None
    before, after = times[:-1], times[1:]
    overlapping = (after >= start_s) & (before <= end_s)
    if not overlapping.any():
        return None
    return round(float((after - before)[overlapping].max()), 3)


def _can_commands(path: Path, config_path: Path) -> dict[int, np.ndarray]:
    """Per motor id: (bus time, commanded τ) of every MIT command in a python-can log."""
    import can

    from exolink.can_codec import decode_command

    ranges = ranges_for_firmware(load_config(config_path).can.firmware)
    rows: dict[int, list[tuple[float, float]]] = {}
    for frame in can.LogReader(str(path)):
        data = bytes(frame.data)
        if 0 < frame.arbitration_id < 0x80 and len(data) == 8 and data[:7] != b"\xff" * 7:
            rows.setdefault(frame.arbitration_id, []).append(
                (frame.timestamp, decode_command(data, ranges).t_ff)
            )
    return {motor: np.asarray(values) for motor, values in rows.items()}


def _assistance_through_cut(
    trace: Path, config_path: Path, down_s: float, up_s: float
) -> dict[str, Any]:
    """The cut exo's commands on its own bus, through the cut against the same length
    of walking just before it: same rate, no hole, the same torque."""
    if not trace.exists() or not config_path.exists():
        return {"error": f"no CAN trace ({trace}) or config ({config_path})"}
    per_motor = {}
    length = up_s - down_s
    for motor, rows in _can_commands(trace, config_path).items():
        t, tau = rows[:, 0], rows[:, 1]
        during = (t >= down_s) & (t < up_s)
        before = (t >= down_s - length) & (t < down_s)
        if not during.any() or not before.any():
            per_motor[str(motor)] = {"error": "no commands in one of the windows"}
            continue
        rms_during = float(np.sqrt(np.mean(tau[during] ** 2)))
        rms_before = float(np.sqrt(np.mean(tau[before] ** 2)))
        per_motor[str(motor)] = {
            "commands_during_cut": int(during.sum()),
            "commands_before": int(before.sum()),
            "longest_command_gap_ms_during_cut": round(float(np.diff(t[during]).max()) * 1e3, 3),
            "rms_command_nm_during_cut": round(rms_during, 3),
            "rms_command_nm_before": round(rms_before, 3),
            "rms_ratio": round(rms_during / rms_before, 3) if rms_before > 0 else None,
        }
    return per_motor


def _exo_summary(report_path: Path) -> dict[str, Any]:
    if not report_path.exists():
        return {"error": f"no report at {report_path}"}
    report = json.loads(report_path.read_text())
    timing = report.get("timing") or {}
    torque = report.get("torque") or {}
    loop = timing.get("torque_loop") or {}
    return {
        "report": str(report_path),
        "exit_codes": {n: s.get("exit_code") for n, s in report.get("services", {}).items()},
        "tracking_pct_of_peak": {
            side: round(v["rms_error_pct_of_peak"], 3)
            for side, v in (torque.get("per_side") or {}).items()
            if v.get("rms_error_pct_of_peak") is not None
        },
        "safety_events": [
            f"{e['side']}: {e['from_state']} → {e['to_state']} ({e['reason']})"
            for e in torque.get("safety_events", [])
        ],
        "torque_loop_worst_lateness_ms": loop.get("max_lateness_ms"),
        "reply_timeouts": (report.get("can") or {}).get("timeouts"),
        "imu_overruns": timing.get("imu_overruns"),
        "stack_cpu_cores": timing.get("stack_cpu_cores"),
        "uplink_cpu_s": (report.get("services", {}).get("uplink") or {}).get("cpu_s"),
    }


def build_report(
    run: _Run, walk_started_s: float | None, codes: dict[str, int | None], error: str | None
) -> dict[str, Any]:
    from deploy.recording.validate import validate

    options, out = run.options, run.options.report_dir
    devices = [host.name for host in run.fleet.exo_hosts]
    recording = out / "station.mcap"
    report: dict[str, Any] = {
        "exos": options.exos,
        "duration_s": options.duration_s,
        "scenario": options.scenario,
        "sides": options.sides,
        "note": SINGLE_LEG_NOTE.format(sides=" and ".join(options.sides) + " leg"),
        "error": error,
        "network": run.fleet.describe(),
        "exit_codes": codes,
        "events": run.events,
        "walk_started_wall_s": walk_started_s,
        "devices": {d: _exo_summary(out / d / "report.json") for d in devices},
        "station": {"recording": str(recording)},
    }
    station_cpu = {
        name: proc.cpu_s
        for name, proc in run.processes.items()
        if name in ("router", "recorder", "dashboard", "optimizer")
    }
    report["station"]["cpu_s"] = station_cpu
    if not recording.exists():
        report["station"]["error"] = "the station wrote no recording"
        return report
    checked = validate(recording)
    report["station"]["check"] = {
        "ok": checked["ok"],
        "problems": checked["problems"],
        "messages": checked["messages"],
        "sequence_gaps_by_device": {
            name: entry["sequence_gaps"] for name, entry in checked["devices"].items()
        },
    }
    streams = _station_streams(recording)
    faults = _fault_windows(run)
    links = {}
    for device in devices:
        stream = streams.get(device, {"receive_s": [], "latency_ms": []})
        links[device] = {
            "imu_frames_received": len(stream["receive_s"]),
            "exo_to_station_latency_ms": _percentiles(stream["latency_ms"]),
            # Without what arrived during a fault and the 2 s after it (the backlog a
            # cut link or a restarted router delivers late): the link's steady latency.
            "exo_to_station_latency_ms_outside_faults": _percentiles(
                [
                    latency
                    for at_s, latency in zip(stream["receive_s"], stream["latency_ms"], strict=True)
                    if not any(a <= at_s <= b for a, b in faults)
                ]
            ),
            "gaps": [
                {"from_wall_s": a, "to_wall_s": b, "length_s": round(b - a, 3)}
                for a, b in _gaps(stream["receive_s"])
            ],
        }
    report["station"]["links"] = links
    report["station"]["events"] = _event_effects(run, streams, devices)
    return report


def _fault_windows(run: _Run) -> list[tuple[float, float]]:
    """(from, to) wall times of the run's cuts and router restarts, 2 s added after each."""
    windows = []
    for start, end in (("link down", "link up"), ("router killed", "router started")):
        begun = _event_time(run, start)
        if begun is not None:
            ended = _event_time(run, end, begun)
            windows.append((begun, (ended if ended is not None else math.inf) + 2.0))
    return windows


def _event_time(run: _Run, what: str, after_s: float = -math.inf) -> float | None:
    for event in run.events:
        if event["event"] == what and event["t_wall_s"] > after_s:
            return float(event["t_wall_s"])
    return None


def _event_effects(
    run: _Run, streams: dict[str, dict[str, Any]], devices: list[str]
) -> dict[str, Any]:
    effects: dict[str, Any] = {}
    cut = run.options.cut
    down_s = _event_time(run, "link down")
    up_s = _event_time(run, "link up")
    if cut is not None and down_s is not None and up_s is not None:
        received = streams.get(cut.device, {}).get("receive_s", [])
        effects["link_cut"] = {
            "device": cut.device,
            "down_wall_s": down_s,
            "up_wall_s": up_s,
            "resumed_after_link_up_s": _first_after(received, up_s),
            "longest_silence_s": {
                d: _longest_silence(streams.get(d, {}).get("receive_s", []), down_s, up_s + 2.0)
                for d in devices
            },
            "assistance_on_its_can_trace": _assistance_through_cut(
                run.options.report_dir / cut.device / "can.log",
                run.options.report_dir / cut.device / "run" / "config-torque.json",
                down_s,
                up_s,
            ),
        }
    killed_s = _event_time(run, "router killed")
    if killed_s is not None:
        restarted_s = _event_time(run, "router started", after_s=killed_s)
        effects["router_restart"] = {
            "killed_wall_s": killed_s,
            "started_wall_s": restarted_s,
            "resumed_after_restart_s": {
                d: None
                if restarted_s is None
                else _first_after(streams.get(d, {}).get("receive_s", []), restarted_s)
                for d in devices
            },
        }
    return effects
