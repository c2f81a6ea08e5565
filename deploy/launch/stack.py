"""The native launcher behind ``exo up``: one OS process per service, from topology.yaml.

It picks free loopback ports, writes one config file per service, starts the
python-can-remote bus (when the config asks for the default remote bus), starts
the services, executes the scenario's launcher events (``kill``), waits for
imu_bridge to finish the scenario, stops everything upstream-first and writes the
report JSON of CONTRACTS.md from the services' own statistics and the monitor.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import psutil

from deploy.can_relay.server import SECRET_ENV as CAN_SECRET_ENV
from deploy.launch.endpoints import free_ports, mesh, port_is_free, wait_for_port
from deploy.launch.host_load import read_cpu_times, read_process_times
from deploy.launch.kernel_preemption import kernel_preemption
from deploy.launch.monitor import Monitor
from deploy.launch.processes import ManagedProcess, process_cpu_s
from deploy.launch.realtime import (
    ZENOH_IO_THREADS,
    lower_priority,
    pin_threads,
    renice,
    request_realtime,
    threads,
)
from deploy.launch.rt_throttling import RtThrottling
from deploy.launch.topology import CAN_BUS, MONITOR, RECORDER, UPLINK, Topology
from exolink.access import write_credentials
from exolink.can_bus import remote_server_command
from exolink.can_loopback import INTERFACE_NAME as LOOPBACK_INTERFACE
from exolink.can_loopback import live_clients
from exolink.config import ExoConfig, ZenohConfig, dump_config, load_config
from exolink.errors import ConfigError, ExoError
from exolink.scenario import Scenario, load_scenario

log = logging.getLogger("exo.launcher")


STARTUP_TIMEOUT_S = 60.0


class LaunchError(ExoError):
    """The stack could not be brought up or did not shut down cleanly."""


def wait_for_stream(
    seen: threading.Event,
    bridge_exit_code: Callable[[], int | None],
    timeout_s: float,
    poll_s: float = 0.2,
) -> str | None:
    """Wait until the monitor has seen the stream's first sample; the abort reason if not.

    The monitor is the stack's lowest-priority consumer, and on a starved host it can
    reach its first sample long after the bridge began streaming. So the wait lasts as
    long as the bridge runs (up to ``timeout_s``), rather than a fixed start-up time;
    a bridge whose peers never come up gives up and exits by itself
    (``imu_bridge.wait_timeout_s``).
    """
    deadline = time.monotonic() + timeout_s
    while not seen.wait(poll_s):
        code = bridge_exit_code()
        if code is not None:
            if seen.is_set():
                return None
            if code == 0:
                return (
                    "imu_bridge streamed and exited before the monitor saw a sample "
                    "(a starved host)"
                )
            return f"imu_bridge exited with {code} before streaming"
        if time.monotonic() > deadline:
            return "imu_bridge never started streaming"
    return None


RECORDER_STOP_TIMEOUT_S = 60.0


def _dump_private(config: ExoConfig, path: Path) -> None:
    """A service's config, readable by its user only: it may hold the bus secret."""
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    dump_config(config, path)


def _check_channel_is_ours(channel: str) -> None:
    """Two stacks on one bus would answer each other's motors: refuse. Watchers that
    joined first (``python -m can.logger``, ``exo can monitor``) are welcome."""
    stacks, watchers = [], []
    for pid in live_clients(channel):
        try:
            cmdline = " ".join(psutil.Process(pid).cmdline())
        except psutil.Error:
            continue
        (stacks if "deploy.cli" in cmdline and " run " in cmdline else watchers).append(pid)
    if stacks:
        raise LaunchError(
            f"CAN channel {channel!r} ({LOOPBACK_INTERFACE}) is in use by the services of "
            f"another stack (pid {', '.join(map(str, stacks))}); pick another with "
            "--set can.channel=NAME"
        )
    if watchers:
        log.info(
            "CAN channel %r: %d client(s) already listening (pid %s)",
            channel,
            len(watchers),
            ", ".join(map(str, watchers)),
        )


@dataclass
class UpOptions:
    scenario: str = "walk-1.0"
    duration_s: float | None = None
    report: Path | None = None
    rerun_save: Path | None = None
    config: Path | None = None
    overrides: list[str] = field(default_factory=list)
    run_dir: Path | None = None
    services: list[str] | None = None
    # exo up --record PATH.mcap: the recorder process (deploy/recording) runs alongside.
    record: Path | None = None
    # exo up --rerun: stream the dashboard to a rerun viewer on loopback.
    rerun: bool = False
    rerun_url: str = "rerun+http://127.0.0.1:9876/proxy"
    # exo up --rt-throttling off: lift the kernel's real-time runtime limit for the run
    # (deploy/launch/rt_throttling.py); "keep" leaves the host as it is.
    rt_throttling: str = "keep"
    # exo up --no-pin-cpus: leave every process free to run on any CPU (topology.yaml's
    # ``cpus:`` layout is applied otherwise, where the host has those CPUs).
    pin_cpus: bool = True
    # exo up --uplink ENDPOINT: a Zenoh router on this host (deploy/fleet/router.py) that
    # every process links to as it does to its observers, and that links to a remote
    # router (a clinic's station). The control chain itself never leaves the host.
    uplink: str | None = None
    # exo up --uplink-identity FILE: the identity the uplink presents to that router
    # (JSON: user, password, root_ca for a tls/ endpoint); written by exo fleet up.
    uplink_identity: Path | None = None


def _default_run_dir(scenario: str) -> Path:
    return Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{scenario}"


class Stack:
    """One bring-up of the whole topology. Use as a context manager."""

    def __init__(self, options: UpOptions, base: ExoConfig | None = None) -> None:
        self.options = options
        self.topology = Topology.load()
        self.scenario: Scenario = load_scenario(options.scenario)
        self.base = base if base is not None else load_config(options.config, options.overrides)
        self.run_dir = (options.run_dir or _default_run_dir(self.scenario.name)).resolve()
        self.services = options.services or self.topology.services
        self.processes: dict[str, ManagedProcess] = {}
        self.can_server: ManagedProcess | None = None
        self.monitor: Monitor | None = None
        self.events: list[dict[str, Any]] = []
        self._paused: dict[str, float] = {}  # service → monotonic time to resume it
        self.aborted: str | None = None
        self.configs: dict[str, ExoConfig] = {}
        self.record_path: Path | None = None
        self.launcher_scheduling = "normal"
        # The thread that starts the services (their PR_SET_PDEATHSIG follows it).
        self.supervising_tid = threading.get_native_id()
        self.supervising_realtime = False
        self.can_secret: str | None = None
        self.credentials: Path | None = None
        self.starts_can_server = False
        self.can_server_code: int | None = None
        # What each process was pinned to (None: free), for the report.
        self.cpu_affinity: dict[str, list[int] | None] = {}
        self.rt_throttling = RtThrottling()
        self.kernel_preemption = kernel_preemption()
        self.rt_throttling_state: dict[str, object] = self.rt_throttling.snapshot()
        # The launcher's own CPU (its monitor thread included) counts toward the stack's.
        self.launcher_cpu_at_start_s = process_cpu_s()
        self.started_monotonic_s = time.monotonic()
        self.host_cpu_at_start = read_cpu_times()
        self.processes_at_start = read_process_times()

    def launcher_cpu_s(self) -> float:
        return process_cpu_s() - self.launcher_cpu_at_start_s

    # --- setup ----------------------------------------------------------------
    def prepare(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "stats").mkdir(exist_ok=True)
        for stale in (self.run_dir / "stats").glob("*.json"):
            stale.unlink()
        recording = self.options.record is not None
        uplinked = self.options.uplink is not None
        names = [
            *self.services,
            "monitor",
            *([RECORDER] if recording else []),
            *([UPLINK] if uplinked else []),
        ]
        ports = free_ports(len(names) + 1)
        endpoints = {
            name: f"tcp/127.0.0.1:{port}" for name, port in zip(names, ports, strict=False)
        }
        self.credentials = write_credentials(self.run_dir) if self.base.run.access_control else None
        if self.options.uplink_identity is not None:
            self._admit_uplink_identity(self.options.uplink_identity)
        elif self.options.uplink is not None and self.credentials is not None:
            raise LaunchError(
                "--uplink from a stack with access control needs --uplink-identity (the "
                "identity its station knows it by; exo fleet up writes one), or "
                "--set run.access_control=false for an open station"
            )
        can = self.base.can.model_copy()
        if can.interface == LOOPBACK_INTERFACE:
            _check_channel_is_ours(can.channel)
        self.starts_can_server = self._starts_can_server(can.interface, can.channel)
        if self.starts_can_server:
            port = urlparse(can.channel).port
            if not port:
                # Port 0 asks for any free port (tests, parallel runs).
                port = ports[-1]
            elif not port_is_free(port):
                raise LaunchError(
                    f"CAN server port {port} is in use (another exo up?); set "
                    "--set can.channel=ws://127.0.0.1:0/ to pick a free port"
                )
            if self.topology.can_server == "exo-relay":
                # A per-run secret, as the channel URL's path: only the processes this
                # launcher configures may use the bus (deploy/can_relay).
                self.can_secret = secrets.token_urlsafe(24)
                can.channel = f"ws://127.0.0.1:{port}/{self.can_secret}"
            else:
                can.channel = f"ws://127.0.0.1:{port}/"
        duration = self.options.duration_s or self.scenario.duration_s
        given = Path(self.options.scenario)
        scenario_ref = str(given.resolve()) if given.is_file() else self.scenario.name
        for name in self.services:
            config = self.base.model_copy(deep=True)
            config.zenoh = mesh(endpoints, name, self.credentials)
            config.can = can
            config.run.stats_dir = str(self.run_dir / "stats")
            config.run.seed = self.scenario.seed
            # Every service sees the run's scenario: imu_bridge plays its gait and
            # sensor events, motor_emul its CAN faults.
            config.imu_bridge.scenario = scenario_ref
            if name == "imu_bridge":
                config.imu_bridge.duration_s = duration
                config.imu_bridge.wait_for = [
                    *(s for s in self.services if s != "imu_bridge"),
                    "monitor",
                    *([RECORDER] if recording else []),
                ]
            path = self.run_dir / f"config-{name}.json"
            _dump_private(config, path)
            self.configs[name] = config
            self.processes[name] = ManagedProcess(
                name,
                [sys.executable, "-m", "deploy.cli", "run", name, "--config", str(path)],
                self.run_dir / "logs" / f"{name}.log",
            )
        self.monitor_zenoh = mesh(endpoints, "monitor", self.credentials)
        if recording:
            self._prepare_recorder(mesh(endpoints, RECORDER, self.credentials), can)
        if uplinked:
            self._prepare_uplink(mesh(endpoints, UPLINK, self.credentials))
        self.can_interface = can.interface
        self.can_channel = can.channel
        for event in self.scenario.launcher_events():
            # A misspelled target would leave the fault it stands for untested.
            if event.service not in self.processes and not (
                event.service == CAN_BUS and self.starts_can_server
            ):
                raise LaunchError(
                    f"scenario {self.scenario.name!r}: {event.action} at t = {event.t} s names "
                    f"{event.service!r}, which this run does not start (it starts "
                    f"{', '.join(self.processes)}"
                    f"{'; the recorder only with --record' if not recording else ''}"
                    f"{'' if self.starts_can_server else '; can_bus only with a CAN server'}"
                    ")"
                )

    def _admit_uplink_identity(self, path: Path) -> None:
        """The uplink presents its device's fleet identity on every link it opens, to the
        station and to this stack's torque and observers: this run's listeners take it
        too (and torque, by its access rules, only the station operator's commands)."""
        try:
            identity = json.loads(path.read_text())
            user, password = identity["user"], identity["password"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise LaunchError(f"uplink identity {path}: {exc}") from exc
        if user != self.base.run.device:
            raise LaunchError(
                f"uplink identity {path} is {user!r}, but this stack is device "
                f"{self.base.run.device!r}: an exo's uplink presents its own device's name"
            )
        if self.credentials is not None:
            with self.credentials.open("a") as out:
                out.write(f"{user}:{password}\n")

    def _prepare_uplink(self, zenoh_config: ZenohConfig) -> None:
        assert self.options.uplink is not None
        config = self.base.model_copy(deep=True)
        config.zenoh = zenoh_config
        config.run.stats_dir = str(self.run_dir / "stats")
        path = self.run_dir / f"config-{UPLINK}.json"
        _dump_private(config, path)
        self.configs[UPLINK] = config
        self.processes[UPLINK] = ManagedProcess(
            UPLINK,
            [
                sys.executable,
                "-m",
                "deploy.fleet.router",
                "--config",
                str(path),
                "--connect",
                self.options.uplink,
                "--stats",
                str(self.run_dir / "stats" / f"{UPLINK}.json"),
                *(
                    ["--identity", str(self.options.uplink_identity)]
                    if self.options.uplink_identity is not None
                    else []
                ),
            ],
            self.run_dir / "logs" / f"{UPLINK}.log",
        )

    def _prepare_recorder(self, zenoh_config: ZenohConfig, can: Any) -> None:
        assert self.options.record is not None
        config = self.base.model_copy(deep=True)
        config.zenoh = zenoh_config
        config.can = can
        config.run.stats_dir = str(self.run_dir / "stats")
        path = self.run_dir / f"config-{RECORDER}.json"
        _dump_private(config, path)
        self.configs[RECORDER] = config
        self.record_path = self.options.record.resolve()
        self.processes[RECORDER] = ManagedProcess(
            RECORDER,
            [
                sys.executable,
                "-m",
                "deploy.cli",
                "record",
                "--config",
                str(path),
                "--out",
                str(self.record_path),
                "--device",
                self.base.run.device,
            ],
            self.run_dir / "logs" / f"{RECORDER}.log",
        )

    def _starts_can_server(self, interface: str, channel: str) -> bool:
        if interface != "remote":
            return False
        host = urlparse(channel if "://" in channel else f"ws://{channel}").hostname
        if host not in ("127.0.0.1", "localhost"):
            raise ConfigError(
                f"the launcher only starts a CAN server on loopback; got channel {channel!r}"
            )
        return True

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        repo = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        return env

    # --- run ------------------------------------------------------------------
    def start(self) -> None:
        if self.options.rt_throttling == "off" and self.topology.realtime:
            self.rt_throttling.lift()
        self.rt_throttling_state = self.rt_throttling.snapshot()
        if (
            self.topology.realtime
            and self.rt_throttling_state["enabled"]
            and (os.cpu_count() or 1) <= 2
        ):
            log.warning(
                "the kernel throttles real-time threads (sched_rt_runtime_us %s) and "
                "this host has %s CPUs: if the chain reaches the limit (with --record "
                "it can), every real-time thread freezes for up to 50 ms; "
                "--rt-throttling off lifts the limit for the run",
                self.rt_throttling_state["runtime_us"],
                os.cpu_count(),
            )
        if self.topology.realtime and self.kernel_preemption.preempts_for_realtime is False:
            log.warning(
                "this kernel does not preempt its own code (preemption %s, from %s): "
                "a real-time loop may wait several ms for another process's system "
                "call or page fault on its CPU; boot with preempt=full or run a "
                "PREEMPT_RT kernel (docs/torque.md, 'Host setup')",
                self.kernel_preemption.model,
                self.kernel_preemption.source,
            )
        env = self._env()
        if self.can_interface == "remote":
            port = urlparse(self.can_channel).port
            assert port is not None
            self.can_server = ManagedProcess(
                CAN_BUS,
                remote_server_command(port, self.topology.can_channel, self.topology.can_server),
                self.run_dir / "logs" / "can_bus.log",
            )
            server_env = dict(env)
            if self.can_secret is not None:
                server_env[CAN_SECRET_ENV] = self.can_secret
            self.can_server.start(server_env)
            self._maybe_realtime(self.can_server)
            if not wait_for_port(port, 15.0):
                raise LaunchError(
                    f"CAN server did not open port {port}; see {self.can_server.log_path}"
                )
        self.monitor = Monitor(
            self.monitor_zenoh,
            self.options.rerun_save,
            rerun_url=self.options.rerun_url if self.options.rerun else None,
            device=self.base.run.device,
        )
        if UPLINK in self.processes:
            # Before the services, whose links to it then open at their start.
            self.processes[UPLINK].start(env)
            self._event("started", UPLINK)
        if RECORDER in self.processes:
            # First, so that it is subscribed before anything is published.
            self.processes[RECORDER].start(env)
            self._event("started", RECORDER)
        for name in self.services:
            self.processes[name].start(env)
            self._event("started", name)

    def _apply_cpu_layout(self) -> None:
        try:
            available = os.sched_getaffinity(0)
        except (OSError, AttributeError):
            available = set()
        layout = self.topology.cpu_layout(available) if self.options.pin_cpus else {}
        if self.options.pin_cpus and self.topology.cpus and not layout:
            log.warning(
                "not pinning processes to CPUs: topology.yaml's layout names CPUs "
                "%s, this process may use %s",
                sorted({c for cpus in self.topology.cpus.values() for c in cpus}),
                sorted(available),
            )
        targets = [
            (name, proc.popen.pid)
            for name, proc in self.processes.items()
            if proc.popen is not None
        ]
        if self.can_server is not None and self.can_server.popen is not None:
            targets.append((self.can_server.name, self.can_server.popen.pid))
        targets.append((MONITOR, os.getpid()))
        for name, pid in targets:
            cpus = layout.get(name)
            pinned = cpus is not None and pin_threads(pid, cpus)
            self.cpu_affinity[name] = list(cpus) if pinned and cpus is not None else None

    def _raise_supervising_thread(self) -> None:
        """This thread, which started the services, to one real-time level above the
        chain for the run.

        Why: the kernel tells the services their launcher died (``PR_SET_PDEATHSIG``,
        SIGHUP) when the thread that started them exits. At normal priority, a killed
        launcher's thread waited for the CPU behind the real-time chain and the
        monitor's threads: 19-24 ms from the SIGKILL to the services' SIGHUP in two of
        five runs of the kill matrix, against a 20 ms budget for the zero torque. It
        sleeps nearly all the time, and its scenario events leave on time as well.
        """
        if threading.get_native_id() != self.supervising_tid or not self.topology.realtime:
            return
        level = max(self.topology.realtime.values()) + 1
        try:
            os.sched_setscheduler(self.supervising_tid, os.SCHED_FIFO, os.sched_param(level))
        except OSError as exc:
            log.debug("the launcher's thread stays at normal priority: %s", exc)
            return
        self.supervising_realtime = True

    def _lower_supervising_thread(self) -> None:
        if self.supervising_realtime:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(self.supervising_tid, os.SCHED_OTHER, os.sched_param(0))
            self.supervising_realtime = False

    def _chain_floor(self) -> int:
        """The lowest real-time level of the control chain (the recorder is not in it)."""
        return min(v for k, v in self.topology.realtime.items() if k != RECORDER)

    def _maybe_realtime(self, proc: ManagedProcess) -> None:
        if proc.name not in self.topology.realtime or proc.popen is None:
            return
        proc.scheduling = request_realtime(proc.popen.pid, self.topology.realtime[proc.name])
        if proc.scheduling != "fifo":
            log.warning(
                "%s runs with %s scheduling (no SCHED_FIFO privilege); expect more timing jitter",
                proc.name,
                proc.scheduling,
            )

    def run_scenario(self) -> None:
        assert self.monitor is not None
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        expected = [*self.services, *([RECORDER] if RECORDER in self.processes else [])]
        missing = self.monitor.wait_alive(expected, 0.1)
        while missing and time.monotonic() < deadline:
            dead = [name for name, proc in self.processes.items() if proc.returncode is not None]
            if dead:
                logs = ", ".join(str(self.processes[name].log_path) for name in dead)
                self.aborted = f"{', '.join(dead)} exited during start-up; see {logs}"
                return
            missing = self.monitor.wait_alive(expected, 0.1)
        if missing:
            self.aborted = f"services never became alive: {missing}"
            return
        # Real-time priority and the CPU layout only now: CPU-bound imports at
        # SCHED_FIFO would starve everything else during start-up, and on one CPU each
        # they would start up one after another.
        for proc in self.processes.values():
            self._maybe_realtime(proc)
        self._apply_cpu_layout()
        recorder = self.processes.get(RECORDER)
        if recorder is not None and recorder.scheduling == "fifo" and recorder.popen:
            # Its Zenoh and CAN threads keep the sockets drained, so the chain's
            # publishers do not drop what it should record. Its writer, the main thread,
            # runs below every real-time Zenoh thread of the stack: a backlog then queues
            # up instead of starving them, and the writer still outranks normal work
            # (the monitor's included).
            lower_priority(recorder.popen.pid, self._chain_floor() - 5)
        elif recorder is not None and recorder.popen and self.topology.recorder_nice is not None:
            recorder.scheduling = renice(recorder.popen.pid, self.topology.recorder_nice, ("",), ())
        self._raise_supervising_thread()
        # The monitor (this process) stays off the real-time levels, niced (the default)
        # or with only its Zenoh I/O threads raised: as a whole real-time process it
        # took the chain past the kernel's RT limit. topology.yaml has the figures.
        if self.topology.monitor_realtime is not None:
            got = request_realtime(
                os.getpid(), self.topology.monitor_realtime, only_prefixes=ZENOH_IO_THREADS
            )
            self.launcher_scheduling = "fifo-io" if got == "fifo" else got
        elif self.topology.monitor_nice is not None:
            # Its Zenoh I/O threads (which drain the chain's links to it) and its
            # consumer; the rest of this process (e.g. `exo bench`'s own) is left alone.
            self.launcher_scheduling = renice(
                os.getpid(), self.topology.monitor_nice, ZENOH_IO_THREADS, (self.monitor.drain_tid,)
            )
        # imu_bridge waits for the monitor too, so the report sees every sample.
        self.monitor.announce()
        duration = self.options.duration_s or self.scenario.duration_s
        if "imu_bridge" not in self.processes:
            time.sleep(duration)
            return
        bridge = self.processes["imu_bridge"]
        reason = wait_for_stream(
            self.monitor.stream_started, lambda: bridge.returncode, STARTUP_TIMEOUT_S + duration
        )
        if reason is not None:
            self.aborted = reason
            return
        stream_start = time.monotonic()
        started_wall_s = None
        if self.monitor.stream_start_wall_s is not None:
            behind_s = time.time() - self.monitor.stream_start_wall_s
            if 0.0 <= behind_s < duration:
                stream_start -= behind_s
                started_wall_s = self.monitor.stream_start_wall_s
            if behind_s > 0.5:
                log.warning(
                    "the monitor saw the stream %.1f s after it began; scenario "
                    "events are timed from the stream's own start",
                    behind_s,
                )
        # Stamped with the stream's own start (the bridge's clock), not the moment this
        # consumer got to it, so the report's windows line up with the bus.
        self._event("stream started", "imu_bridge", started_wall_s)
        pending = list(self.scenario.launcher_events())
        deadline = stream_start + duration + 30.0
        while bridge.returncode is None:
            now = time.monotonic()
            while pending and now - stream_start >= pending[0].t:
                event = pending.pop(0)
                if event.action == "pause":
                    self._pause(event.service or "", now + (event.duration_s or 0.0))
                else:
                    self._kill(event.service or "")
            self._resume_due(now)
            for name, proc in self.processes.items():
                if (
                    name != "imu_bridge"
                    and proc.returncode is not None
                    and not proc.killed_by_scenario
                ):
                    self.aborted = f"{name} exited unexpectedly with {proc.returncode}"
                    return
            if now > deadline:
                self.aborted = "imu_bridge did not finish the scenario in time"
                return
            time.sleep(0.01)
        self._event("stream finished", "imu_bridge")

    def _target(self, service: str) -> ManagedProcess | None:
        """The process a scenario event names (``can_bus``: the CAN bus server)."""
        if service == CAN_BUS:
            return self.can_server
        return self.processes.get(service)

    def _pause(self, service: str, until_s: float) -> None:
        proc = self._target(service)
        if proc is None or proc.returncode is not None:
            log.warning("scenario asks to pause %s, which is not running", service)
            return
        paused_at = time.time()  # before the signal: see _resume_due
        proc.send_signal(signal.SIGSTOP)
        self._paused[service] = until_s
        self._event("paused by scenario", service, paused_at, signalled_wall_s=time.time())

    def _resume_due(self, now: float, everything: bool = False) -> None:
        for service, until_s in list(self._paused.items()):
            if everything or now >= until_s:
                del self._paused[service]
                # Stamped before the signal, as kills and pauses are: a resumed real-time
                # service outruns this (niced) launcher.
                resumed_at = time.time()
                target = self._target(service)
                assert target is not None
                target.send_signal(signal.SIGCONT)
                self._event("resumed", service, resumed_at)

    def _kill(self, service: str) -> None:
        proc = self._target(service)
        if proc is None:
            log.warning("scenario asks to kill %s, which is not running", service)
            return
        proc.killed_by_scenario = True
        # Stamped before the signal: the chain reacts to a death within a millisecond,
        # often before this niced launcher runs again (docs/safety.md, the kill matrix).
        killed_at = time.time()
        proc.send_signal(signal.SIGKILL)
        # And after it: the kill happened between the two (this niced launcher may wait
        # for the CPU in between; docs/safety.md, the kill matrix).
        self._event("killed by scenario", service, killed_at, signalled_wall_s=time.time())

    def _event(
        self, what: str, service: str, t_wall_s: float | None = None, **extra: float
    ) -> None:
        entry = {
            "t_wall_s": time.time() if t_wall_s is None else t_wall_s,
            "event": what,
            "service": service,
            **extra,
        }
        self.events.append(entry)
        if self.monitor is not None:
            self.monitor.log_event(f"{service}: {what}")
        log.info("%s: %s", service, what)

    def stop(self) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        self._lower_supervising_thread()
        self._resume_due(time.monotonic(), everything=True)  # a stopped process ignores TERM
        time.sleep(0.2)  # let the last samples of the stream drain through the chain
        if self.launcher_scheduling in ("fifo", "fifo-io"):
            for tid in threads(os.getpid()):
                try:
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                except OSError as exc:  # a thread may have ended meanwhile
                    log.debug("could not reset scheduling of %d: %s", tid, exc)
        for name in self.topology.stop_order:
            proc = self.processes.get(name)
            if proc is None or proc.popen is None:
                continue
            codes[name] = proc.stop(signal.SIGTERM)
            self._event(f"exited with {codes[name]}", name)
        recorder = self.processes.get(RECORDER)
        if recorder is not None and recorder.popen is not None:
            # Last of all (it must see everything) but before the CAN server, whose
            # frames it reads; it drains its queue and writes the MCAP summary.
            codes[RECORDER] = recorder.stop(signal.SIGTERM, timeout_s=RECORDER_STOP_TIMEOUT_S)
            self._event(f"exited with {codes[RECORDER]}", RECORDER)
        uplink = self.processes.get(UPLINK)
        if uplink is not None and uplink.popen is not None:
            # After everything it forwards has been sent.
            codes[UPLINK] = uplink.stop(signal.SIGTERM)
            self._event(f"exited with {codes[UPLINK]}", UPLINK)
        if self.can_server is not None:
            # python-can-remote shuts down cleanly on SIGINT (KeyboardInterrupt).
            self.can_server_code = self.can_server.stop(signal.SIGINT, timeout_s=3.0)
        if self.monitor is not None:
            self.monitor.close()
        return codes

    def __enter__(self) -> Stack:
        self.prepare()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            for proc in self.processes.values():
                if proc.returncode is None:
                    proc.stop(signal.SIGKILL, timeout_s=2.0)
            if self.can_server is not None and self.can_server.returncode is None:
                self.can_server.stop(signal.SIGKILL, timeout_s=2.0)
        finally:
            self.rt_throttling.restore()
