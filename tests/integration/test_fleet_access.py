"""A clinic station's router, run for real on loopback as ``exo fleet up`` runs it:
TLS with a certificate made for the run, the fleet's identities (usrpwd) and its access
rules (exolink/access.py, fleet_router_acl). An exo publishes only under its own
device, only the operator reaches an exo's torque/control, and a session without the
fleet's credentials opens nothing."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from deploy.compose.provision import CA_CERT, ROUTER_CERT, ROUTER_KEY, make_certificates
from deploy.launch.endpoints import free_ports
from exolink import keys
from tests.conftest import wait_until

pytestmark = pytest.mark.integration

SETTLE_S = 1.0
DEVICES = ["exo1", "exo2"]
STATION = ["recorder", "dashboard", "optimizer", "operator"]


class Seen:
    def __init__(self) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))


@pytest.fixture
def station(tmp_path: Path):
    passwords = {name: f"pw-{name}-{i}" for i, name in enumerate([*DEVICES, *STATION])}
    dictionary = tmp_path / "fleet-credentials.txt"
    dictionary.write_text("".join(f"{n}:{p}\n" for n, p in passwords.items()))
    for name, pem in make_certificates(["127.0.0.1"]).items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_bytes(pem)
    (port,) = free_ports(1)
    endpoint = f"tls/127.0.0.1:{port}"
    router = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.fleet.router",
            "--listen",
            endpoint,
            "--dictionary",
            str(dictionary),
            "--fleet-devices",
            ",".join(DEVICES),
            "--tls-certificate",
            str(tmp_path / ROUTER_CERT),
            "--tls-key",
            str(tmp_path / ROUTER_KEY),
        ]
    )
    opened: list[zenoh.Session] = []

    def session(identity: str | None, password: str | None = None) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5(
            "transport/link/tls/root_ca_certificate", json.dumps(str(tmp_path / CA_CERT))
        )
        if identity is not None:
            usrpwd = {"user": identity, "password": password or passwords[identity]}
            conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        opened.append(zenoh.open(conf))
        return opened[-1]

    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                session("recorder")
                break
            except zenoh.ZError:
                assert time.monotonic() < deadline, "the station's router never came up"
                time.sleep(0.2)
        yield session
    finally:
        for s in opened:
            s.close()
        router.terminate()
        router.wait(timeout=10)


def test_an_exo_publishes_under_its_own_device_only(station) -> None:
    recorder = station("recorder")
    seen = Seen()
    recorder.declare_subscriber(keys.EVERYTHING, seen)
    exo1, exo2 = station("exo1"), station("exo2")
    time.sleep(SETTLE_S)
    exo1.put(keys.for_device("exo1").imu_frame, b"exo1's own")
    exo1.put(keys.for_device("exo2").imu_frame, b"exo1 as exo2")
    exo1.put(keys.for_device("station").status("recorder"), b"exo1 as the station")
    exo2.put(keys.for_device("exo2").phase("left"), b"exo2's own")
    exo2.put("exo/left/phase", b"a key of no device")
    assert wait_until(lambda: len(seen.keys) >= 2, 5)
    time.sleep(SETTLE_S)
    assert sorted(seen.keys) == sorted(
        [keys.for_device("exo1").imu_frame, keys.for_device("exo2").phase("left")]
    )


def test_only_the_operator_reaches_an_exos_torque_control(station) -> None:
    asked: list[str] = []

    def answer(query: zenoh.Query) -> None:
        asked.append(str(query.selector))
        query.reply(query.key_expr, b"ok")

    exo1 = station("exo1")
    exo1.declare_queryable(keys.for_device("exo1").torque_control, answer)
    time.sleep(SETTLE_S)
    control = f"{keys.for_device('exo1').torque_control}?action=reset"
    for intruder in ("exo2", "recorder", "dashboard"):
        replies = [r for r in station(intruder).get(control, timeout=1.0) if r.ok is not None]
        assert replies == [], intruder
    replies = [r for r in station("operator").get(control, timeout=3.0) if r.ok is not None]
    assert len(replies) == 1 and asked == [control]


def test_a_session_without_the_fleets_credentials_opens_nothing(station) -> None:
    with pytest.raises(zenoh.ZError):
        station(None)
    with pytest.raises(zenoh.ZError):
        station("exo1", password="guessed")
    with pytest.raises(zenoh.ZError):
        station("exo9", password="not in the fleet")
