"""The compose bring-up's router, run for real on loopback with what ``exo compose
secrets`` writes: TLS, usrpwd and the router's access rules (exolink/access.py,
router_acl). A denied put, query or liveliness token never reaches a subscriber, and
a client without the deployment's credentials or CA opens no session at all."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from deploy.compose.provision import write_compose_secrets
from deploy.launch.endpoints import free_ports
from exolink import keys
from exolink.access import CREDENTIALS_FILE, IDENTITIES, read_password
from exolink.config import ZenohConfig, load_config
from exolink.errors import ConfigError
from exolink.zenoh_session import open_session

DEVICE_KEYS = keys.for_device()

SETTLE_S = 1.0
ROUTER = """
import sys, time, zenoh
session = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
print("ready", flush=True)
sys.stdin.read()  # until the test closes the pipe
session.close()
"""


class Seen:
    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [payload for _, payload in self.items]


@pytest.fixture
def deployment(tmp_path: Path):
    secrets_dir = tmp_path / "secrets"
    (port,) = free_ports(1)
    endpoint = f"tls/127.0.0.1:{port}"
    write_compose_secrets(secrets_dir, mount=str(secrets_dir), router_endpoint=endpoint)
    router = subprocess.Popen(
        [sys.executable, "-c", ROUTER, str(secrets_dir / "router.json5")],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    opened: list[zenoh.Session] = []
    try:
        assert router.stdout is not None and router.stdout.readline().strip() == "ready"

        def client(
            identity: str | None,
            *,
            ca: Path | None = secrets_dir / "tls" / "ca.pem",
            to: str = endpoint,
        ) -> zenoh.Session:
            settings = ZenohConfig(
                mode="client",
                connect=[to],
                tls_root_ca=None if ca is None else str(ca),
                identity=identity,
                password=read_password(secrets_dir, identity) if identity else None,
            )
            session = open_session(settings)
            opened.append(session)
            return session

        yield {"dir": secrets_dir, "endpoint": endpoint, "port": port, "client": client}
    finally:
        for session in opened:
            session.close()
        if router.stdin is not None:
            router.stdin.close()
        try:
            router.wait(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()


def test_the_secrets_are_private_and_each_service_gets_its_own(deployment):
    secrets_dir: Path = deployment["dir"]
    assert secrets_dir.stat().st_mode & 0o777 == 0o700
    for path in secrets_dir.rglob("*"):
        if path.is_file():
            assert path.stat().st_mode & 0o777 == 0o600, path
    users = [line.split(":")[0] for line in (secrets_dir / CREDENTIALS_FILE).read_text().split()]
    assert users == list(IDENTITIES)
    secrets_seen = set()
    for service in ("imu_bridge", "phase", "torque", "motor_emul", "optimizer"):
        config = load_config(secrets_dir / f"config-{service}.yaml")
        assert config.zenoh.mode == "client"
        assert config.zenoh.identity == service
        assert config.zenoh.password == read_password(secrets_dir, service)
        assert config.zenoh.connect == [deployment["endpoint"]]
        assert config.can.channel.startswith("ws://127.0.0.1:")
        secrets_seen.add(config.can.channel.rsplit("/", 1)[1])
        # A container's file holds its own password and no other.
        text = (secrets_dir / f"config-{service}.yaml").read_text()
        for other in IDENTITIES:
            if other != service:
                assert read_password(secrets_dir, other) not in text
    assert len(secrets_seen) == 1 and len(secrets_seen.pop()) >= 24
    router = yaml.safe_load((secrets_dir / "router.json5").read_text())
    assert router["scouting"]["multicast"]["enabled"] is False
    assert "ca-key" not in (secrets_dir / "router.json5").read_text()


def test_existing_secrets_are_kept_unless_forced(tmp_path: Path):
    write_compose_secrets(tmp_path / "s")
    before = (tmp_path / "s" / CREDENTIALS_FILE).read_text()
    with pytest.raises(ConfigError, match=r"already holds compose secrets; --force replaces"):
        write_compose_secrets(tmp_path / "s")
    assert (tmp_path / "s" / CREDENTIALS_FILE).read_text() == before
    write_compose_secrets(tmp_path / "s", force=True)
    assert (tmp_path / "s" / CREDENTIALS_FILE).read_text() != before


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"router_endpoint": "tcp/127.0.0.1:7447"}, r"must be tls/HOST:PORT"),
        ({"mount": "secrets"}, r"must be an absolute path"),
        ({"hosts": ["exo station"]}, r"neither a host name nor an IP address"),
        ({"can_port": 70000}, r"is not a TCP port"),
    ],
)
def test_bad_options_are_refused_with_a_reason(tmp_path: Path, kwargs, message):
    with pytest.raises(ConfigError, match=message):
        write_compose_secrets(tmp_path / "s", **kwargs)
    assert not (tmp_path / "s" / CREDENTIALS_FILE).exists()


def test_a_tls_endpoint_without_a_ca_is_a_config_error():
    with pytest.raises(ValueError, match=r"is TLS: set zenoh.tls_root_ca"):
        ZenohConfig(mode="client", connect=["tls/127.0.0.1:7447"])


def test_no_session_without_credentials_the_ca_or_tls(deployment, tmp_path: Path):
    client = deployment["client"]
    with pytest.raises(zenoh.ZError):
        client(None)  # no user and password
    other = write_compose_secrets(tmp_path / "other").out
    with pytest.raises(zenoh.ZError):
        client("imu_bridge", ca=other / "tls" / "ca.pem")  # a CA that did not sign it
    with pytest.raises(zenoh.ZError):
        open_session(
            ZenohConfig(
                mode="client",
                connect=[f"tcp/127.0.0.1:{deployment['port']}"],
                identity="imu_bridge",
                password=read_password(deployment["dir"], "imu_bridge"),
            )
        )
    with pytest.raises(zenoh.ZError):
        open_session(
            ZenohConfig(
                mode="client",
                connect=[deployment["endpoint"]],
                tls_root_ca=str(deployment["dir"] / "tls" / "ca.pem"),
                identity="imu_bridge",
                password="not-the-password",
            )
        )


def test_each_identity_puts_only_on_its_own_topics(deployment):
    client = deployment["client"]
    seen = Seen()
    reader = client("recorder")
    reader.declare_subscriber(DEVICE_KEYS.all_data, seen)
    imu, phase, recorder = client("imu_bridge"), client("phase"), client("recorder")
    time.sleep(SETTLE_S)
    # Each session sends its denied puts first: a link delivers in order, so once the
    # allowed put has arrived, a denied one that got through would be there too.
    imu.put(DEVICE_KEYS.phase("left"), b"imu as phase")
    imu.put(DEVICE_KEYS.imu_frame, b"imu frame")
    phase.put(DEVICE_KEYS.imu_frame, b"phase as imu")
    phase.put(DEVICE_KEYS.torque_state("left"), b"phase as torque")
    phase.put(DEVICE_KEYS.phase("left"), b"phase estimate")
    recorder.put(DEVICE_KEYS.status("torque"), b"recorder as torque status")
    recorder.put(DEVICE_KEYS.status("recorder"), b"recorder status")
    deadline = time.monotonic() + 5.0
    wanted = {b"imu frame", b"phase estimate", b"recorder status"}
    while time.monotonic() < deadline and not wanted <= set(seen.payloads()):
        time.sleep(0.05)
    assert sorted(seen.payloads()) == sorted(wanted)


def test_only_the_operator_reaches_the_torque_control(deployment):
    client = deployment["client"]
    torque = client("torque")
    asked: list[str] = []

    def answer(query: zenoh.Query) -> None:
        asked.append(str(query.selector))
        query.reply(DEVICE_KEYS.torque_control, b"ok")

    torque.declare_queryable(DEVICE_KEYS.torque_control, answer)
    phase, operator = client("phase"), client("operator")
    time.sleep(SETTLE_S)
    denied = [
        r
        for r in phase.get(f"{DEVICE_KEYS.torque_control}?action=reset", timeout=1.0)
        if r.ok is not None
    ]
    replies = [
        r.ok.payload.to_bytes()
        for r in operator.get(f"{DEVICE_KEYS.torque_control}?action=status", timeout=3.0)
        if r.ok is not None
    ]
    assert denied == []
    assert replies == [b"ok"]
    assert asked == [f"{DEVICE_KEYS.torque_control}?action=status"]


def test_a_liveliness_token_only_under_its_own_name(deployment):
    client = deployment["client"]
    torque = client("torque")
    alive: list[str] = []
    torque.liveliness().declare_subscriber(
        DEVICE_KEYS.all_alive, lambda s: alive.append(str(s.key_expr))
    )
    time.sleep(SETTLE_S / 2)
    impostor, phase = client("imu_bridge"), client("phase")
    fake = impostor.liveliness().declare_token(DEVICE_KEYS.alive("phase"))
    time.sleep(SETTLE_S)
    assert alive == []  # imu_bridge may not say that phase lives
    real = phase.liveliness().declare_token(DEVICE_KEYS.alive("phase"))
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not alive:
        time.sleep(0.05)
    time.sleep(0.3)
    assert alive == [DEVICE_KEYS.alive("phase")]
    fake.undeclare()
    real.undeclare()
