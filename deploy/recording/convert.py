"""``exo convert``: a recording as a rerun ``.rrd`` (the dashboard, full rate) or as CSV.

CSV: one file per topic (``exo/exo1/right/phase`` → ``exo_exo1_right_phase.csv``) with
``log_time_ns`` (recorder receive time), ``publish_time_ns`` and every message field;
vectors become ``gyro_0..2`` and enumerations their names. CAN frames go to
``can_frames.csv`` with their DBC-decoded signals, so MATLAB or a spreadsheet needs
nothing but the CSV reader.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from deploy.recording.dashboard import DashboardSink, can_name_table
from exolink import keys
from exolink.errors import DecodeError
from exolink.messages import StatusReport
from exolink.recording.reading import iter_messages


def to_rrd(path: Path, out: Path, device: str | None = None) -> dict[str, Any]:
    """Every recorded message into the dashboard blueprint (no decimation); with
    ``device``, that exoskeleton's alone (the blueprint draws one device's legs)."""
    sink = DashboardSink(
        save=out, decimation=dict.fromkeys(("imu", "phase", "truth", "torque", "latency"), 1)
    )
    names = can_name_table()
    count = 0
    try:
        for msg in iter_messages(path, tolerant=True):
            count += 1
            if msg.is_can:
                frame = msg.json()
                sink.on_can(
                    frame["timestamp_ns"] / 1e9,
                    names.get(frame["arbitration_id"], "UNKNOWN"),
                    error=frame["is_error_frame"],
                    stamp_ns=frame["timestamp_ns"],
                )
            elif not keys.on_device(msg.topic, device):
                continue
            elif msg.is_exo_message:
                try:
                    sink.on_message(msg.message())
                except DecodeError:
                    continue
            elif keys.is_status(msg.topic):
                sink.on_status(StatusReport.decode(msg.data))
    finally:
        sink.close()
    return {"source": str(path), "rrd": str(out), "messages": count}


def _flatten(tree: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, list | tuple):
            out.update({f"{key}_{i}": v for i, v in enumerate(value)})
        elif hasattr(value, "name") and not isinstance(value, str | bool):
            out[key] = value.name  # an IntEnum
        elif isinstance(value, dict):
            out[key] = json.dumps(value)
        else:
            out[key] = value
    return out


class _CsvFiles:
    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.files: dict[str, tuple[Any, csv.DictWriter]] = {}
        self.rows: dict[str, int] = {}

    def write(self, topic: str, row: dict[str, Any]) -> None:
        entry = self.files.get(topic)
        if entry is None:
            handle = (self.directory / f"{topic.replace('/', '_')}.csv").open("w", newline="")
            writer = csv.DictWriter(handle, fieldnames=list(row), extrasaction="ignore")
            writer.writeheader()
            entry = self.files[topic] = (handle, writer)
        entry[1].writerow(row)
        self.rows[topic] = self.rows.get(topic, 0) + 1

    def close(self) -> None:
        for handle, _ in self.files.values():
            handle.close()


def to_csv(path: Path, out_dir: Path) -> dict[str, Any]:
    from deploy.can_tools import BusMonitor

    out_dir.mkdir(parents=True, exist_ok=True)
    files = _CsvFiles(out_dir)
    can_monitor = BusMonitor()
    try:
        for msg in iter_messages(path, tolerant=True):
            times = {"log_time_ns": msg.log_time_ns, "publish_time_ns": msg.publish_time_ns}
            if msg.is_can:
                frame = msg.json()
                can_monitor.observe(
                    0.0,
                    frame["arbitration_id"],
                    bytes.fromhex(frame["data_hex"]),
                    is_extended_id=frame["is_extended_id"],
                    is_remote_frame=frame["is_remote_frame"],
                    is_error_frame=frame["is_error_frame"],
                )
                stats = can_monitor.ids.get(frame["arbitration_id"])
                signals = json.dumps(stats.last_signals) if stats is not None else ""
                files.write(
                    "can/frames",
                    {
                        **times,
                        **_flatten({k: v for k, v in frame.items() if k != "signals"}),
                        "signals": signals,
                    },
                )
            elif msg.is_exo_message:
                try:
                    fields = msg.message().to_dict()
                except DecodeError:
                    continue
                files.write(msg.topic, {**times, **_flatten(fields)})
            elif msg.message_encoding == "json":
                files.write(msg.topic, {**times, **_flatten(msg.json())})
    finally:
        files.close()
    return {"source": str(path), "directory": str(out_dir), "rows": files.rows}
