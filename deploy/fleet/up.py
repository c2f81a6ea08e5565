"""``exo fleet up``: a clinic simulated on one machine, N exo hosts and a station.

Each host is a network namespace (deploy/fleet/network.py). The station runs a Zenoh
router, the recorder (one MCAP for every exo), the dashboard (one rerun recording per
exo) and the optimizer queryable. Each exo
host runs its whole control stack locally, ``exo up --device exoK --uplink ROUTER``:
phase → torque → CAN never leaves the host, and only the uplink, a router of its own,
carries the exo's topics to the station. Optional events test what a clinic's network
does to the exos: a cable cut (``--cut exo1@10:2``) and a router restart
(``--restart-router-at 18``). Everything is torn down at the end, on failure and on
Ctrl-C.

The report (``DIR/fleet.json``) gives, per exo, its own run (tracking, lateness, CPU,
its CAN trace through the cut) and, at the station, what reached the recording: every
device's sequence gaps, its exo → station latency, the gaps each event made, and how
long after each event each device's stream resumed.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy.compose.provision import (
    CA_CERT,
    ROUTER_CERT,
    ROUTER_KEY,
    make_certificates,
    write_private,
)
from deploy.fleet.network import Fleet, Host
from deploy.launch.processes import ManagedProcess
from exolink.access import CREDENTIALS_FILE, STATION_DEVICE, STATION_IDENTITIES
from exolink.config import ExoConfig, ZenohConfig, dump_config

log = logging.getLogger("exo.fleet")

ROUTER_PORT = 7447
# Named as an exo up run dir's, so `exo torque ... --run-dir SECRETS` acts as the
# station's operator (the CA is at tls/ca.pem in both).
DICTIONARY = CREDENTIALS_FILE
OPERATOR_CHECK_AT_S = 1.0
START_TIMEOUT_S = 90.0
STREAM_LINE = "streaming "  # imu_bridge's log line when its stream starts


class FleetError(RuntimeError):
    """The fleet could not be brought up or did not finish."""


@dataclass(frozen=True)
class LinkCut:
    device: str
    at_s: float
    for_s: float

    @classmethod
    def parse(cls, text: str) -> LinkCut:
        """``exo1@10:2``: exo1's cable cut 10 s into the walk, for 2 s."""
        try:
            device, timing = text.split("@")
            at, length = timing.split(":")
            cut = cls(device, float(at), float(length))
        except ValueError as exc:
            raise ValueError(f"--cut {text!r}: write DEVICE@AT_S:FOR_S, e.g. exo1@10:2") from exc
        if cut.at_s < 0 or cut.for_s <= 0:
            raise ValueError(f"--cut {text!r}: the cut starts at or after 0 s and lasts > 0 s")
        return cut


@dataclass
class FleetOptions:
    report_dir: Path
    exos: int = 2
    duration_s: float = 30.0
    scenario: str = "walk-1.0"
    # Two exos and a station share this 2-core machine: each exo drives one leg, so the
    # three simulated computers fit where one bilateral exo would (docs/fleet.md).
    sides: list[str] = field(default_factory=lambda: ["right"])
    cut: LinkCut | None = None
    restart_router_at_s: float | None = None
    router_down_s: float = 0.5
    overrides: list[str] = field(default_factory=list)
    # The links between hosts: TLS with a certificate made for this run (False: plain
    # TCP). The fleet's identities and access rules apply either way.
    tls: bool = True

    def __post_init__(self) -> None:
        if self.duration_s <= 0:
            raise ValueError(f"--duration {self.duration_s}: give a positive time")
        devices = {f"exo{k}" for k in range(1, self.exos + 1)}
        if self.cut is not None:
            if self.cut.device not in devices:
                raise ValueError(f"--cut names {self.cut.device}; the exos are {sorted(devices)}")
            if self.cut.at_s + self.cut.for_s >= self.duration_s:
                raise ValueError("--cut must end before the walk does")
        if self.restart_router_at_s is not None and not (
            0 <= self.restart_router_at_s < self.duration_s - self.router_down_s
        ):
            raise ValueError("--restart-router-at must fall within the walk")


@dataclass
class _Run:
    options: FleetOptions
    fleet: Fleet
    processes: dict[str, ManagedProcess] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    passwords: dict[str, str] = field(default_factory=dict)

    @property
    def router_endpoint(self) -> str:
        scheme = "tls" if self.options.tls else "tcp"
        return f"{scheme}/{self.fleet.station.address}:{ROUTER_PORT}"

    @property
    def secrets(self) -> Path:
        return self.options.report_dir / "secrets"

    @property
    def ca_certificate(self) -> Path | None:
        return self.secrets / CA_CERT if self.options.tls else None

    def start(self, name: str, host: Host, argv: list[str], log_name: str) -> ManagedProcess:
        proc = ManagedProcess(
            name, [*host.exec_prefix(), *argv], self.options.report_dir / "logs" / log_name
        )
        proc.start(dict(os.environ))
        self.processes[name] = proc
        return proc

    def event(self, what: str, **details: Any) -> None:
        entry = {"t_wall_s": time.time(), "event": what, **details}
        self.events.append(entry)
        log.info("%s %s", what, details or "")


def _listening(host: Host, port: int) -> bool:
    result = subprocess.run(
        [*host.exec_prefix(), "ss", "-Hltn", f"sport = :{port}"],
        capture_output=True,
        text=True,
    )
    return result.returncode == 0 and bool(result.stdout.strip())


def _wait(condition: Any, timeout_s: float, what: str, *alive: ManagedProcess) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        for proc in alive:
            if proc.returncode is not None:
                raise FleetError(f"{proc.name} exited with {proc.returncode}: {what} never came")
        if time.monotonic() > deadline:
            raise FleetError(f"{what} did not happen within {timeout_s:.0f} s")
        time.sleep(0.1)


def _write_secrets(run: _Run) -> None:
    """This run's identities (a password each) and, for TLS, a CA and the station's
    certificate, made now and removed at the end: nothing of it outlives the run."""
    devices = [host.name for host in run.fleet.exo_hosts]
    run.passwords = {name: secrets.token_urlsafe(18) for name in (*devices, *STATION_IDENTITIES)}
    write_private(run.secrets / DICTIONARY, "".join(f"{n}:{p}\n" for n, p in run.passwords.items()))
    if run.options.tls:
        for name, pem in make_certificates([run.fleet.station.address]).items():
            write_private(run.secrets / name, pem)
    for device in devices:
        write_private(
            run.secrets / f"{device}.json",
            json.dumps(
                {
                    "user": device,
                    "password": run.passwords[device],
                    "root_ca": None if run.ca_certificate is None else str(run.ca_certificate),
                }
            ),
        )


def _station_config(run: _Run, service: str) -> Path:
    out = run.options.report_dir / "station"
    config = ExoConfig()
    config.zenoh = ZenohConfig(
        mode="peer",
        connect=[run.router_endpoint],
        identity=service,
        password=run.passwords[service],
        tls_root_ca=None if run.ca_certificate is None else str(run.ca_certificate),
    )
    config.run.device = STATION_DEVICE
    config.run.stats_dir = str(out)
    out.mkdir(parents=True, exist_ok=True)
    path = run.secrets / f"config-{service}.json"
    dump_config(config, path)
    path.chmod(0o600)
    return path


def _start_router(run: _Run) -> ManagedProcess:
    station = run.fleet.station
    proc = run.start(
        "router",
        station,
        [
            sys.executable,
            "-m",
            "deploy.fleet.router",
            "--listen",
            run.router_endpoint,
            "--stats",
            str(run.options.report_dir / "station" / "router.json"),
            "--dictionary",
            str(run.secrets / DICTIONARY),
            "--fleet-devices",
            ",".join(host.name for host in run.fleet.exo_hosts),
            *(
                [
                    "--tls-certificate",
                    str(run.secrets / ROUTER_CERT),
                    "--tls-key",
                    str(run.secrets / ROUTER_KEY),
                ]
                if run.options.tls
                else []
            ),
        ],
        f"router-{len([e for e in run.events if e['event'] == 'router started'])}.log",
    )
    _wait(lambda: _listening(station, ROUTER_PORT), 20.0, "the station's router", proc)
    run.event("router started", pid=proc.popen.pid if proc.popen else None)
    return proc


def _start_station(run: _Run) -> None:
    station, out = run.fleet.station, run.options.report_dir
    run.start(
        "recorder",
        station,
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "record",
            "--config",
            str(_station_config(run, "recorder")),
            "--no-can",
            "--out",
            str(out / "station.mcap"),
        ],
        "station-recorder.log",
    )
    run.start(
        "dashboard",
        station,
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "dashboard",
            "--config",
            str(_station_config(run, "dashboard")),
            "--no-can",
            "--device",
            "*",
            "--save",
            str(out / "station.rrd"),
        ],
        "station-dashboard.log",
    )
    run.start(
        "optimizer",
        station,
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "run",
            "optimizer",
            "--config",
            str(_station_config(run, "optimizer")),
        ],
        "station-optimizer.log",
    )


def _exo_argv(run: _Run, device: str) -> list[str]:
    out = run.options.report_dir / device
    sides = ",".join(run.options.sides)
    return [
        sys.executable,
        "-m",
        "deploy.cli",
        "up",
        "--device",
        device,
        "--uplink",
        run.router_endpoint,
        "--uplink-identity",
        str(run.secrets / f"{device}.json"),
        "--scenario",
        run.options.scenario,
        "--duration",
        str(run.options.duration_s),
        "--report",
        str(out / "report.json"),
        "--run-dir",
        str(out / "run"),
        "--set",
        f"torque.sides=[{sides}]",
        "--set",
        f"phase.sides=[{sides}]",
        # A clinic's exo takes its commands from the station's operator alone.
        "--set",
        "run.local_operator=false",
        *(item for override in run.options.overrides for item in ("--set", override)),
    ]


def _start_can_trace(run: _Run, device: str) -> Path:
    """python-can's own logger on the exo's bus: the exo's CAN trace, as on a bench."""
    path = run.options.report_dir / device / "can.log"
    path.parent.mkdir(parents=True, exist_ok=True)
    config = ExoConfig()
    run.start(
        f"{device}-can-trace",
        run.fleet.hosts[device],
        [
            sys.executable,
            "-m",
            "can.logger",
            "-i",
            config.can.interface,
            "-c",
            config.can.channel,
            "-f",
            str(path),
        ],
        f"{device}-can-trace.log",
    )
    return path


def _stream_started(run: _Run, device: str) -> bool:
    log_path = run.options.report_dir / device / "run" / "logs" / "imu_bridge.log"
    try:
        return STREAM_LINE in log_path.read_text(errors="replace")
    except OSError:
        return False


def _play_events(run: _Run, walk_started_s: float) -> None:
    """The cut and the router restart, at their times into the walk (wall clock)."""
    options = run.options
    todo: list[tuple[float, str]] = []
    if options.duration_s > OPERATOR_CHECK_AT_S + 1:
        todo.append((OPERATOR_CHECK_AT_S, "operator status"))
    if options.cut is not None:
        todo += [(options.cut.at_s, "cut"), (options.cut.at_s + options.cut.for_s, "restore")]
    if options.restart_router_at_s is not None:
        todo += [
            (options.restart_router_at_s, "kill router"),
            (options.restart_router_at_s + options.router_down_s, "start router"),
        ]
    askers: list[threading.Thread] = []
    for at_s, action in sorted(todo):
        delay = walk_started_s + at_s - time.time()
        if delay > 0:
            time.sleep(delay)
        if action == "cut":
            run.fleet.set_link(options.cut.device, up=False)  # type: ignore[union-attr]
            run.event("link down", device=options.cut.device)  # type: ignore[union-attr]
        elif action == "restore":
            run.fleet.set_link(options.cut.device, up=True)  # type: ignore[union-attr]
            run.event("link up", device=options.cut.device)  # type: ignore[union-attr]
        elif action == "operator status":
            # Its own thread: the query takes seconds, the events after it keep time.
            asking = threading.Thread(target=_operators_ask, args=(run,), daemon=True)
            asking.start()
            askers.append(asking)
        elif action == "kill router":
            run.processes["router"].stop(signal.SIGKILL, timeout_s=5.0)
            run.event("router killed")
        else:
            _start_router(run)
    for asking in askers:
        asking.join(timeout=40)


def _ask_status(run: _Run, host: Host, event: str, *options: str, **details: Any) -> None:
    """``exo torque status OPTIONS`` on ``host``; its answers go into the run's events."""
    started = time.monotonic()
    result = subprocess.run(
        [*host.exec_prefix(), sys.executable, "-m", "deploy.cli", "torque", "status", *options],
        capture_output=True,
        text=True,
        timeout=30,
    )
    run.event(
        event,
        **details,
        exit_code=result.returncode,
        answers=[line for line in result.stdout.splitlines() if ":" in line],
        errors=result.stderr.strip()[-500:],
        took_s=round(time.monotonic() - started, 3),
    )


def _operators_ask(run: _Run) -> None:
    """The station's operator, then the first exo's own: one after the other, so the
    station's query is over before the cut (two `exo` start-ups at once on this loaded
    machine take twice as long)."""
    _operator_status(run)
    _local_operator_status(run, run.fleet.exo_hosts[0].name)


def _operator_status(run: _Run) -> None:
    """The station's operator asks every exo its state, through the router and each
    exo's uplink (`exo torque status --device '*'`, as a therapist would)."""
    _ask_status(
        run,
        run.fleet.station,
        "operator asked status",
        "--device",
        "*",
        "--connect",
        run.router_endpoint,
        "--run-dir",
        str(run.secrets),
    )


def _local_operator_status(run: _Run, device: str) -> None:
    """The exo's own per-run operator, on the exo's host, asks the same: a clinic's exo
    (``run.local_operator: false``) takes commands from its station's operator alone,
    so this query must go unanswered."""
    _ask_status(
        run,
        run.fleet.hosts[device],
        "local operator asked status",
        "--run-dir",
        str(run.options.report_dir / device / "run"),
        device=device,
    )


def fleet_up(options: FleetOptions) -> dict[str, Any]:
    """Run the fleet, tear it down, and return (and write) the report."""
    from deploy.fleet.report import build_report

    out = options.report_dir
    out.mkdir(parents=True, exist_ok=True)
    walk_started_s: float | None = None
    error: str | None = None
    with Fleet(options.exos) as fleet:
        run = _Run(options, fleet)
        try:
            run.event("network up", **fleet.describe())
            _write_secrets(run)
            _start_router(run)
            _start_station(run)
            if options.cut is not None:
                _start_can_trace(run, options.cut.device)
            exos = {}
            for host in fleet.exo_hosts:
                exos[host.name] = run.start(
                    host.name, host, _exo_argv(run, host.name), f"{host.name}-up.log"
                )
            _wait(
                lambda: all(_stream_started(run, name) for name in exos),
                START_TIMEOUT_S,
                "every exo's walk",
                *exos.values(),
            )
            walk_started_s = time.time()
            run.event("walks started")
            _play_events(run, walk_started_s)
            deadline = time.monotonic() + options.duration_s + START_TIMEOUT_S
            for name, proc in exos.items():
                while proc.returncode is None and time.monotonic() < deadline:
                    time.sleep(0.2)
                if proc.returncode is None:
                    raise FleetError(f"{name}'s exo up did not finish")
                run.event("exo finished", device=name, exit_code=proc.returncode)
        except FleetError as exc:
            error = str(exc)
            run.event("failed", reason=error)
        finally:
            codes = _stop_everything(run)
            shutil.rmtree(run.secrets, ignore_errors=True)
    # The namespaces are gone by now; what is left to read is on disk.
    report = build_report(run, walk_started_s, codes, error)
    (out / "fleet.json").write_text(json.dumps(report, indent=1))
    if error is not None:
        raise FleetError(f"{error} (report: {out / 'fleet.json'}, logs: {out / 'logs'})")
    return report


def _stop_rank(name: str) -> int:
    """Stopped in the order that loses nothing: the exos, the CAN traces, then the
    station's optimizer and recorder (which finishes its MCAP), the router last."""
    if name == "router":
        return 4
    if name == "recorder":
        return 3
    if name in ("optimizer", "dashboard"):
        return 2
    if name.endswith("-can-trace"):
        return 1
    return 0


def _stop_everything(run: _Run) -> dict[str, int | None]:
    codes: dict[str, int | None] = {}
    for name in sorted(run.processes, key=_stop_rank):
        proc = run.processes[name]
        if proc.returncode is None:
            # python-can's logger closes its file on SIGINT (KeyboardInterrupt).
            sig = signal.SIGINT if name.endswith("-can-trace") else signal.SIGTERM
            codes[name] = proc.stop(sig, timeout_s=60.0 if name == "recorder" else 30.0)
        else:
            codes[name] = proc.returncode
    return codes
