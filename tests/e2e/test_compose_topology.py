"""The docker-compose topology, run natively: every service a client of one Zenoh router
over TLS, with the configs, credentials and access rules ``exo compose secrets`` wrote.

No Docker engine runs here, so the test starts what the compose file starts, as
processes on loopback: the router (a zenoh session in router mode is a real router),
the CAN bus server with its secret, and each service with its container's config. It
passes when both legs assist through the router, and every service exits cleanly.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from deploy.compose.provision import CAN_ENV, service_config_name, write_compose_secrets
from deploy.launch.endpoints import free_ports
from exolink import keys
from exolink.access import read_password
from exolink.config import ZenohConfig
from exolink.errors import DecodeError
from exolink.messages import AssistState, TorqueState, decode_all
from exolink.zenoh_session import open_session
from tests.conftest import wait_until

DEVICE_KEYS = keys.for_device()

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parents[2]
ROUTER = """
import sys, zenoh
session = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
print("ready", flush=True)
sys.stdin.read()
session.close()
"""
SERVICES = ("motor_emul", "torque", "phase", "optimizer", "imu_bridge")  # compose's order
ASSIST_WITHIN_S = 40.0
WALK_ON_S = 3.0


class Legs:
    """The newest torque state of each leg, and the largest reference seen in ASSIST."""

    def __init__(self) -> None:
        self.assisting: dict[str, float] = {}
        self.latest: dict[str, AssistState] = {}
        self.states = 0
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError, ValueError):
            for state in decode_all(sample.payload.to_bytes(), TorqueState):
                with self._lock:
                    self.states += 1
                    self.latest[state.side] = state.assist_state
                    if state.assist_state == AssistState.ASSIST:
                        self.assisting[state.side] = max(
                            self.assisting.get(state.side, 0.0), abs(state.ref_nm)
                        )


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_both_legs_assist_through_the_authenticated_router(tmp_path: Path):
    router_port, can_port = free_ports(2)
    endpoint = f"tls/127.0.0.1:{router_port}"
    secrets_dir = write_compose_secrets(
        tmp_path / "secrets",
        mount=str(tmp_path / "secrets"),
        router_endpoint=endpoint,
        can_port=can_port,
    ).out
    env = dict(os.environ)
    can_env = dict(
        line.split("=", 1)
        for line in (secrets_dir / CAN_ENV).read_text().splitlines()
        if "=" in line
    )
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    session = None
    try:
        procs["zenoh-router"] = subprocess.Popen(
            [sys.executable, "-c", ROUTER, str(secrets_dir / "router.json5")],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert procs["zenoh-router"].stdout.readline().strip() == "ready"
        procs["can-bus"] = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "deploy.can_relay",
                "-i",
                "virtual",
                "-c",
                "exo",
                "-H",
                "127.0.0.1",
                "-p",
                str(can_port),
            ],
            env={**env, **can_env},
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        assert wait_until(lambda: _port_open(can_port), 30, 0.05), "the bus server never came up"
        session = open_session(
            ZenohConfig(
                mode="client",
                connect=[endpoint],
                tls_root_ca=str(secrets_dir / "tls" / "ca.pem"),
                identity="recorder",
                password=read_password(secrets_dir, "recorder"),
            )
        )
        legs = Legs()
        session.declare_subscriber(DEVICE_KEYS.all_torque_state, legs)
        for name in SERVICES:
            logs[name] = (tmp_path / f"{name}.log").open("w")
            procs[name] = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "deploy.cli",
                    "run",
                    name,
                    "--config",
                    str(secrets_dir / service_config_name(name)),
                ],
                cwd=REPO,
                env=env,
                stdout=logs[name],
                stderr=subprocess.STDOUT,
            )
        both = wait_until(
            lambda: (
                {"left", "right"} <= {side for side, ref in legs.assisting.items() if ref > 1.0}
            ),
            ASSIST_WITHIN_S,
            0.2,
        )
        died = {name: proc.returncode for name, proc in procs.items() if proc.poll() is not None}
        assert not died, f"exited early: {died}; logs in {tmp_path}"
        assert both, (
            f"legs assisting after {ASSIST_WITHIN_S} s: {legs.assisting} "
            f"({legs.states} torque states seen; logs in {tmp_path})"
        )
        # Walking on through the router for a few seconds, both legs keep assisting.
        time.sleep(WALK_ON_S)
        assert legs.latest == {"left": AssistState.ASSIST, "right": AssistState.ASSIST}, (
            f"after {WALK_ON_S} s more: {legs.latest}; logs in {tmp_path}"
        )
    finally:
        if session is not None:
            session.close()
        codes = {}
        for name in reversed(SERVICES):
            proc = procs.get(name)
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for name in reversed(SERVICES):
            proc = procs.get(name)
            if proc is not None:
                try:
                    codes[name] = proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    codes[name] = "killed"
        for name in ("can-bus", "zenoh-router"):
            proc = procs.get(name)
            if proc is None:
                continue
            if name == "zenoh-router" and proc.stdin is not None:
                proc.stdin.close()
            else:
                proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        for log in logs.values():
            log.close()
    assert all(code == 0 for code in codes.values()), f"exit codes {codes}; logs in {tmp_path}"
