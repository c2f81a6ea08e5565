"""``exo trace``: per-hop latency percentiles reconstructed from a recording.

Every exo message carries ``stamp_ns`` (its publisher's send time) and
``origin_ns`` (the send time of the IMU sample it was computed from), so the
chain's hops come out of the recording alone:

- IMU → phase: ``PhaseEstimate.stamp_ns − origin_ns``.
- phase → torque command: the first TorqueState computed from a new estimate (the
  torque node publishes one TorqueState per CAN command it sends, right after
  sending it, with the estimate's ``origin_ns``) minus that estimate's stamp.
- IMU → CAN (the report's ``latency_ms.imu_to_can``): that TorqueState's stamp minus
  ``origin_ns``. The torque node stamps a TorqueState with its CAN command's send time,
  the very clock reading it measures latency with, so the numbers are the same.
- CAN command → reply: both frames as read by the recorder's bus client.
- publish → recorder: recorder receive time minus ``stamp_ns`` (transport).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from rich.table import Table

from exolink import keys
from exolink.can_codec import REPLY_ARBITRATION_ID, parse_special
from exolink.messages import (
    AssistState,
    ImuFrame,
    ImuSample,
    PhaseEstimate,
    TorqueRef,
    TorqueState,
)
from exolink.recording.reading import iter_messages

HOPS = (
    "imu_to_phase",
    "phase_to_torque",
    "imu_to_can",
    "can_command_to_reply",
    "imu_publish_to_recorder",
)


def percentiles(samples_ms: list[float]) -> dict[str, Any]:
    if not samples_ms:
        return {"count": 0, "p50": None, "p90": None, "p99": None, "max": None}
    a = np.asarray(samples_ms, dtype=float)
    # np.percentile with its default (linear) interpolation, as the torque node does.
    return {
        "count": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


class HopTracer:
    """Folds recorded messages into hop latencies; pure (no I/O).

    The recorder receives each publisher's stream in order, but not the streams in
    causal order (a TorqueState can arrive before the estimate it was computed from),
    so torque references are matched to estimates only in :meth:`result`.
    """

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = {hop: [] for hop in HOPS}
        # Legs are (device, side): a recording can hold many exoskeletons.
        self._phase_stamp: dict[tuple[tuple[str, str], int], int] = {}
        # (leg, origin_ns, stamp_ns) in seq order
        self._refs: list[tuple[tuple[str, str], int, int]] = []
        self._pending_command: dict[int, int] = {}

    def on_message(self, message: Any, receive_ns: int, device: str = "") -> None:
        if isinstance(message, (ImuFrame, ImuSample)):
            self.samples["imu_publish_to_recorder"].append((receive_ns - message.stamp_ns) / 1e6)
        elif isinstance(message, PhaseEstimate):
            self.samples["imu_to_phase"].append((message.stamp_ns - message.origin_ns) / 1e6)
            self._phase_stamp[((device, message.side), message.origin_ns)] = message.stamp_ns
        elif (
            isinstance(message, TorqueState | TorqueRef)
            and message.assist_state != AssistState.CALIBRATING
        ):
            # CALIBRATING frames are enter-motor-mode / set-zero, not commands.
            self._refs.append(((device, message.side), message.origin_ns, message.stamp_ns))

    def _match_refs(self) -> tuple[list[float], list[float]]:
        phase_to_torque, imu_to_can = [], []
        used: dict[tuple[str, str], int] = {}
        for leg, origin_ns, stamp_ns in self._refs:
            phase_stamp = self._phase_stamp.get((leg, origin_ns))
            if phase_stamp is None or used.get(leg) == origin_ns:
                continue  # no estimate behind it, or not the first command from it
            used[leg] = origin_ns
            phase_to_torque.append((stamp_ns - phase_stamp) / 1e6)
            imu_to_can.append((stamp_ns - origin_ns) / 1e6)
        return phase_to_torque, imu_to_can

    def on_can(self, frame: dict[str, Any]) -> None:
        arbitration_id = int(frame["arbitration_id"])
        data = bytes.fromhex(frame["data_hex"])
        t = int(frame["timestamp_ns"])
        if 0 < arbitration_id < 0x80 and parse_special(data) is None:
            self._pending_command[arbitration_id] = t
        elif arbitration_id == REPLY_ARBITRATION_ID and data:
            sent = self._pending_command.pop(data[0], None)
            if sent is not None:
                self.samples["can_command_to_reply"].append((t - sent) / 1e6)

    def result(self) -> dict[str, dict[str, Any]]:
        samples = dict(self.samples)
        samples["phase_to_torque"], samples["imu_to_can"] = self._match_refs()
        return {hop: percentiles(samples[hop]) for hop in HOPS}


def trace(path: Path, device: str | None = None) -> dict[str, Any]:
    """The hops of every device in ``path`` together (``hops_ms``) and, where it holds
    several, of each (``devices``); with ``device``, of that one alone. CAN frames are
    the recorder's own bus, which belongs to one device."""
    tracer = HopTracer()
    per_device: dict[str, HopTracer] = {}
    for msg in iter_messages(path, tolerant=True):
        if msg.is_can:
            tracer.on_can(msg.json())
        elif msg.is_exo_message and keys.on_device(msg.topic, device):
            owner = keys.split_device(msg.topic)[0] or keys.DEFAULT_DEVICE
            message = msg.message()
            tracer.on_message(message, msg.log_time_ns, owner)
            per_device.setdefault(owner, HopTracer()).on_message(message, msg.log_time_ns)
    hops = tracer.result()
    return {
        "path": str(path),
        "hops_ms": hops,
        "devices": {name: t.result() for name, t in sorted(per_device.items())}
        if len(per_device) > 1
        else {},
        "latency_ms": {
            "imu_to_can_p50": hops["imu_to_can"]["p50"],
            "imu_to_can_p99": hops["imu_to_can"]["p99"],
            "samples": hops["imu_to_can"]["count"],
        },
    }


def render_table(result: dict[str, Any]) -> Table:
    table = Table(title=f"hop latency [ms] — {result['path']}")
    sections = [("", result["hops_ms"]), *result.get("devices", {}).items()]
    if len(sections) > 1:
        table.add_column("device")
    for column in ("hop", "count", "p50", "p90", "p99", "max"):
        table.add_column(column, justify="left" if column == "hop" else "right")
    for name, hops in sections:
        for hop, p in hops.items():
            if name and not p["count"]:
                continue  # a device's CAN hop: the bus is counted once, above
            table.add_row(
                *([name or "all"] if len(sections) > 1 else []),
                hop.replace("_", " "),
                str(p["count"]),
                *("—" if p[k] is None else f"{p[k]:.3f}" for k in ("p50", "p90", "p99", "max")),
            )
    return table
