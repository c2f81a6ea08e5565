"""topology.yaml: the services, their stop order, real-time levels and CPU layout."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from exolink.errors import ConfigError

TOPOLOGY_PATH = Path(__file__).resolve().parent / "topology.yaml"
RECORDER = "recorder"
CAN_BUS = "can_bus"  # the CAN bus server's name in logs, reports and scenario events
MONITOR = "monitor"
# exo up --uplink: the host's Zenoh router toward a remote station (deploy/fleet).
UPLINK = "uplink"


@dataclass
class Topology:
    services: list[str]
    stop_order: list[str]
    can_channel: str
    realtime: dict[str, int] = field(default_factory=dict)
    # The launcher's monitor: SCHED_FIFO level of its Zenoh I/O threads, or a nice
    # value for the whole process (topology.yaml says why).
    monitor_realtime: int | None = None
    monitor_nice: int | None = None
    # The recorder's nice value when it is not real-time (topology.yaml says why).
    recorder_nice: int | None = None
    # Which server for python-can's remote interface (exolink.can_bus.CAN_SERVERS).
    can_server: str = "exo-relay"
    # CPU layout: the CPUs each process's threads may run on (``cpus:``), by service
    # name, ``monitor`` (the launcher) and ``recorder``; topology.yaml says why.
    cpus: dict[str, tuple[int, ...]] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path = TOPOLOGY_PATH) -> Topology:
        tree = yaml.safe_load(path.read_text())
        services = [entry["name"] for entry in tree["services"]]
        stop_order = list(tree.get("stop_order", list(reversed(services))))
        if sorted(stop_order) != sorted(services):
            raise ConfigError(f"{path}: stop_order must list every service exactly once")
        realtime = {
            entry["name"]: int(entry["realtime"])
            for entry in tree["services"]
            if entry.get("realtime")
        }
        if tree["can_bus"].get("realtime"):
            realtime["can_bus"] = int(tree["can_bus"]["realtime"])
        # The recorder (exo up --record) is not a service of the topology, but it is
        # scheduled like one; see topology.yaml.
        if (tree.get("recorder") or {}).get("realtime"):
            realtime["recorder"] = int(tree["recorder"]["realtime"])
        monitor = tree.get("monitor") or {}
        recorder = tree.get("recorder") or {}
        cpus = {
            entry["name"]: _cpu_list(path, entry["name"], entry["cpus"])
            for entry in tree["services"]
            if entry.get("cpus") is not None
        }
        for name, section in (
            ("can_bus", tree["can_bus"]),
            (MONITOR, monitor),
            (RECORDER, recorder),
        ):
            if section.get("cpus") is not None:
                cpus[name] = _cpu_list(path, name, section["cpus"])
        return cls(
            services,
            stop_order,
            tree["can_bus"]["channel"],
            realtime,
            int(monitor["realtime"]) if monitor.get("realtime") else None,
            int(monitor["nice"]) if monitor.get("nice") is not None else None,
            int(recorder["nice"]) if recorder.get("nice") is not None else None,
            str(tree["can_bus"].get("server", "exo-relay")),
            cpus,
        )

    def cpu_layout(self, available: set[int]) -> dict[str, tuple[int, ...]]:
        """The layout to apply on a host whose usable CPUs are ``available``: all of
        it, or nothing when the host lacks a CPU it names (a layout cut to fit would
        put the whole chain on one CPU)."""
        named = {cpu for cpus in self.cpus.values() for cpu in cpus}
        return dict(self.cpus) if named <= available else {}


def _cpu_list(path: Path, name: str, value: Any) -> tuple[int, ...]:
    if (
        not isinstance(value, list)
        or not value
        or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in value)
    ):
        raise ConfigError(
            f"{path}: {name}.cpus must be a non-empty list of CPU numbers, got {value!r}"
        )
    return tuple(sorted(set(value)))
