"""Builds the ``exo up`` report JSON (CONTRACTS.md) from measurements only."""

from __future__ import annotations

import os
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from deploy.launch.host_load import foreign_load, outside_cpu_s, read_cpu_times, read_process_times
from exolink import keys
from exolink.can_bus import public_channel
from exolink.messages import PhaseSource
from exolink.metrics import (
    circular_rmse_pct,
    json_safe,
    pearson_r,
    stop_detection,
    tracking_error_pct,
)

if TYPE_CHECKING:
    from deploy.launch.stack import Stack


def _by_source(
    source: np.ndarray, matched: np.ndarray, est: np.ndarray, tru: np.ndarray
) -> dict[str, Any]:
    """How often the leg's estimates changed source (a lost shank IMU and its return),
    and the phase figures per source (services/phase/sensor_fallback.py)."""
    if source.size == 0:
        return {}
    switches = int(np.count_nonzero(source[1:] != source[:-1]))
    matched_source = source[matched]
    figures = {}
    for code in np.unique(matched_source):
        mine = matched_source == code
        figures[PhaseSource(int(code)).name.lower()] = {
            "samples": int(mine.sum()),
            "pearson_r": pearson_r(est[mine], tru[mine]),
            "rmse_pct": circular_rmse_pct(est[mine], tru[mine]),
        }
    return {"source_switches": switches, "by_source": figures}


def _phase_section(stack: Stack, stats: dict[str, dict[str, Any]]) -> dict[str, Any]:
    assert stack.monitor is not None
    estimates, truths, per_side = [], [], {}
    latencies: list[float | None] = []
    false_rates = []
    for side in keys.LEG_SIDES:
        a = stack.monitor.arrays(side)
        if a["est_t"].size == 0 or a["truth_t"].size == 0:
            continue
        # Estimates and truth are keyed by the same IMU sample time: match exactly.
        truth_index = {round(t * 1e6): i for i, t in enumerate(a["truth_t"])}
        idx = np.array([truth_index.get(round(t * 1e6), -1) for t in a["est_t"]])
        matched = idx >= 0
        est = a["est_phase"][matched]
        tru = a["truth_phase"][idx[matched]]
        estimates.append(est)
        truths.append(tru)
        lat, false_rate = stop_detection(
            a["truth_t"],
            ~a["truth_walking"].astype(bool),
            a["est_t"],
            a["est_standing"].astype(bool),
        )
        latencies.extend(lat)
        if false_rate is not None:
            false_rates.append(false_rate)
        per_side[side] = {
            "pearson_r": pearson_r(est, tru),
            "rmse_pct": circular_rmse_pct(est, tru),
            "stop_detect_latency_ms": lat,
            "samples": int(matched.sum()),
            **_by_source(a["est_source"], matched, est, tru),
        }
    est_all = np.concatenate(estimates) if estimates else np.array([])
    tru_all = np.concatenate(truths) if truths else np.array([])
    detected = [v for v in latencies if v is not None]
    phase_metrics = stats.get("phase", {}).get("metrics", {})
    return {
        "estimator": phase_metrics.get("estimator", stack.base.phase.estimator),
        "pearson_r": pearson_r(est_all, tru_all),
        "rmse_pct": circular_rmse_pct(est_all, tru_all),
        "stop_detect_latency_ms": float(np.mean(detected)) if detected else None,
        "stops_missed": sum(1 for v in latencies if v is None),
        "false_stops_per_min": float(np.mean(false_rates)) if false_rates else None,
        "per_side": per_side,
        "source_switches": sum(v.get("source_switches", 0) for v in per_side.values()),
        "source_switch_log": phase_metrics.get("source_switches", {}),
    }


def _torque_section(stack: Stack, torque_stats: dict[str, Any]) -> dict[str, Any]:
    assert stack.monitor is not None
    desired, actual, commands, per_side = [], [], [], {}
    for side in keys.LEG_SIDES:
        a = stack.monitor.arrays(side)
        if a["torque_ref"].size == 0:
            continue
        # Eq. 14 over the assisted walking part: the wearer walks (truth) and the
        # torque service is in ASSIST.
        walking = a["torque_walking"].astype(bool) & a["torque_assisting"].astype(bool)
        desired.append(a["torque_ref"][walking])
        actual.append(a["torque_measured"][walking])
        commands.append(a["torque_command"])
        err, peak = tracking_error_pct(a["torque_ref"][walking], a["torque_measured"][walking])
        per_side[side] = {"rms_error_pct_of_peak": err, "peak_desired_nm": peak}
    d = np.concatenate(desired) if desired else np.array([])
    m = np.concatenate(actual) if actual else np.array([])
    err, peak = tracking_error_pct(d, m)
    c = np.concatenate(commands) if commands else np.array([])
    return {
        "rms_error_pct_of_peak": err,
        "peak_desired_nm": peak,
        "max_abs_command_nm": float(np.max(np.abs(c))) if c.size else 0.0,
        "safety_events": torque_stats.get("metrics", {}).get("safety_events", []),
        "per_side": per_side,
    }


def _messages_section(stack: Stack, stats: dict[str, dict[str, Any]]) -> dict[str, Any]:
    assert stack.monitor is not None
    seen = stack.monitor.counters.snapshot()
    published: dict[str, int] = {}
    received: dict[str, int] = {}
    # Where each loss was seen, so a failed run names the link that lost it.
    gaps_seen_by: dict[str, dict[str, int]] = {}
    if any(seen["gaps"].values()):
        gaps_seen_by["monitor"] = {k: n for k, n in seen["gaps"].items() if n}
    malformed = sum(seen["malformed"].values())
    for service, service_stats in stats.items():
        for key, n in service_stats.get("published", {}).items():
            published[key] = published.get(key, 0) + n
        for key, n in service_stats.get("received", {}).items():
            received[key] = received.get(key, 0) + n
        service_gaps = {k: n for k, n in service_stats.get("gaps", {}).items() if n}
        if service_gaps:
            gaps_seen_by[service] = service_gaps
        malformed += sum(service_stats.get("malformed", {}).values())
    gaps = sum(sum(per_key.values()) for per_key in gaps_seen_by.values())
    # The monitor is up before the first publish and after the last: anything it
    # did not receive was lost on the way.
    unreceived_per_topic = {
        key: n - seen["received"].get(key, 0)
        for key, n in published.items()
        if stack.monitor.watches(key) and n > seen["received"].get(key, 0)
    }
    lost = sum(unreceived_per_topic.values())
    return {
        "published": published,
        "received": received,
        "received_by_monitor": seen["received"],
        "dropped": gaps + lost,
        "sequence_gaps": gaps,
        "unreceived": lost,
        "malformed": malformed,
        "gaps_seen_by": gaps_seen_by,
        "unreceived_per_topic": unreceived_per_topic,
    }


def _recording_section(stack: Stack, stats: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """exo up --record: what the recorder wrote, per topic, with its sequence gaps."""
    if stack.options.record is None:
        return None
    recording = dict(stats.get("recorder", {}).get("metrics", {}).get("recording", {}))
    if not recording:
        return {"path": str(stack.record_path), "error": "the recorder wrote no statistics"}
    topics = recording.pop("topics", {})
    recording["messages_per_topic"] = {key: t["messages"] for key, t in topics.items()}
    recording["gaps_per_topic"] = {key: t["gaps"] for key, t in topics.items() if t["gaps"]}
    recording["first_seq_per_topic"] = {
        key: t["first_seq"] for key, t in topics.items() if t["first_seq"] != 1
    }
    return recording


def _cpu_section(stack: Stack) -> dict[str, Any]:
    """CPU of the whole process tree: every service, the recorder, the CAN server and the
    launcher with its monitor, over the run's wall time (start-up included)."""
    per_process: dict[str, float | None] = {
        name: proc.cpu_s for name, proc in stack.processes.items()
    }
    if stack.can_server is not None:
        per_process["can_bus"] = stack.can_server.cpu_s
    per_process["launcher"] = stack.launcher_cpu_s()
    wall_s = time.monotonic() - stack.started_monotonic_s
    known = [v for v in per_process.values() if v is not None]
    total = sum(known) if len(known) == len(per_process) else None
    return {
        "cpu_s": per_process,
        "stack_cpu_s": total,
        "wall_s": wall_s,
        "stack_cpu_cores": total / wall_s if total is not None and wall_s > 0 else None,
        # Load from outside the stack over the same span (deploy/launch/host_load.py).
        "host": foreign_load(
            stack.host_cpu_at_start,
            read_cpu_times(),
            total,
            wall_s,
            outside_cpu_s(stack.processes_at_start, read_process_times(), os.getpid()),
        ),
    }


def build_report(
    stack: Stack, codes: dict[str, int | None], stats: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    torque_stats = stats.get("torque", {})
    torque_metrics = torque_stats.get("metrics", {})
    can = dict(torque_metrics.get("can", {}))
    can.setdefault("interface", stack.can_interface)
    can["channel"] = public_channel(stack.can_channel)
    for key in ("commands_sent", "replies_received", "timeouts", "malformed"):
        can.setdefault(key, 0)
    emul = stats.get("motor_emul", {}).get("metrics", {})
    if emul:
        can["emulator"] = emul
    latency = torque_metrics.get("imu_to_can_ms", {})
    bridge = stats.get("imu_bridge", {}).get("metrics", {})
    report = {
        "scenario": stack.scenario.name,
        "duration_s": bridge.get("sim_s", stack.options.duration_s or stack.scenario.duration_s),
        "seed": stack.scenario.seed,
        "device": stack.base.run.device,
        "services": {
            name: {
                "exit_code": codes.get(name),
                "restarts": 0,
                "killed_by_scenario": stack.processes[name].killed_by_scenario,
                "forced_kill": stack.processes[name].forced,
                "cpu_s": stack.processes[name].cpu_s,
                "wall_s": stack.processes[name].wall_s,
                "scheduling": stack.processes[name].scheduling,
            }
            for name in stack.processes
        },
        "phase": _phase_section(stack, stats),
        "torque": _torque_section(stack, torque_stats),
        "actuator": {
            "profile": stack.base.motor_emul.actuator_profile,
            "actuator_file": stack.base.motor_emul.actuator_file,
        },
        "latency_ms": {
            "imu_to_can_p50": latency.get("p50"),
            "imu_to_can_p99": latency.get("p99"),
            "imu_to_can_max": latency.get("max"),
            "samples": latency.get("count", 0),
            "superseded_samples": latency.get("superseded", 0),
        },
        "messages": _messages_section(stack, stats),
        "can": {
            **can,
            **(
                {
                    "server": {
                        "exit_code": stack.can_server_code,
                        "killed_by_scenario": stack.can_server.killed_by_scenario,
                    }
                }
                if stack.can_server is not None
                else {}
            ),
        },
        "truth": {"standing_intervals_s": bridge.get("standing_intervals_s", {})},
        "timing": {
            **_cpu_section(stack),
            "imu_overruns": bridge.get("overruns"),
            "can_bus_cpu_s": stack.can_server.cpu_s if stack.can_server else None,
            "launcher_scheduling": stack.launcher_scheduling,
            "rt_throttling": stack.rt_throttling_state,
            "kernel_preemption": stack.kernel_preemption.as_report(),
            "cpu_affinity": stack.cpu_affinity,
            "torque_loop": torque_metrics.get("loop"),
        },
        "recording": _recording_section(stack, stats),
        "events": stack.events,
        "aborted": stack.aborted,
        "paths": {
            "run_dir": str(stack.run_dir),
            "rerun": str(stack.options.rerun_save) if stack.options.rerun_save else None,
            "recording": str(stack.record_path) if stack.record_path else None,
            "logs": str(stack.run_dir / "logs"),
        },
    }
    return json_safe(report)  # type: ignore[return-value]
