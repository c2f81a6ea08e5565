"""The docker-compose file is checked statically: schema, topology and network rule."""

import ipaddress
import json
import re
import shutil
import subprocess
from pathlib import Path

import jsonschema
import pytest
import yaml

from deploy.compose.provision import (
    DEFAULT_MOUNT,
    DEFAULT_ROUTER_ENDPOINT,
    router_config,
    write_compose_secrets,
)
from deploy.launch.topology import TOPOLOGY_PATH, Topology
from exolink.can_bus import CAN_SERVERS
from exolink.config import load_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
# compose_spec.json as shipped by docker-compose 1.29.2 (Apache-2.0).
SCHEMA = Path(__file__).resolve().parents[1] / "data" / "compose_spec.json"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_file_matches_the_compose_schema(compose):
    schema = json.loads(SCHEMA.read_text())
    jsonschema.validate(compose, schema)


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed")
def test_docker_compose_config_accepts_it_with_fresh_secrets(tmp_path):
    # The file names the secrets `exo compose secrets` writes; a copy of the deploy
    # folder gets its own, so the check neither needs nor touches a user's secrets.
    deploy = tmp_path / "deploy"
    deploy.mkdir()
    shutil.copy(COMPOSE, deploy / COMPOSE.name)
    write_compose_secrets(deploy / "compose" / "secrets")
    result = subprocess.run(
        ["docker-compose", "-f", str(deploy / COMPOSE.name), "config"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    resolved = yaml.safe_load(result.stdout)
    assert set(resolved["services"]) == set(yaml.safe_load(COMPOSE.read_text())["services"])
    # The CAN server's env file was found and read: its variables reach the service.
    assert resolved["services"]["can-bus"].get("environment"), resolved["services"]["can-bus"]


def test_compose_runs_the_same_services_as_the_topology(compose):
    topology = yaml.safe_load((TOPOLOGY_PATH).read_text())
    names = {entry["name"] for entry in topology["services"]}
    assert names <= set(compose["services"])
    for name in names:
        assert compose["services"][name]["command"][:2] == ["run", name]
    assert compose["services"]["zenoh-router"]["image"].startswith("eclipse/zenoh")
    assert "can-bus" in compose["services"]


def test_compose_pins_the_services_as_the_topology_does(compose):
    layout = Topology.load().cpus
    for entry in yaml.safe_load((TOPOLOGY_PATH).read_text())["services"]:
        cpuset = compose["services"][entry["name"]].get("cpuset")
        expected = layout.get(entry["name"])
        assert cpuset == (",".join(map(str, expected)) if expected else None), entry["name"]


def test_compose_stays_on_loopback(compose):
    for name, service in compose["services"].items():
        assert service.get("network_mode") == "host", name
        text = json.dumps(service)
        # Every IPv4 address the compose file names is loopback; no multicast CAN.
        for address in re.findall(r"\b\d{1,3}(?:\.\d{1,3}){3}\b", text):
            assert ipaddress.ip_address(address).is_loopback, (name, address)
        assert "multicast" not in text
    can_cmd = compose["services"]["can-bus"]["command"]
    assert can_cmd[can_cmd.index("-H") + 1] == "127.0.0.1"
    # The same CAN server as the native launcher.
    topology = Topology.load()
    entry = compose["services"]["can-bus"]["entrypoint"]
    assert entry == ["python", "-m", CAN_SERVERS[topology.can_server]]
    router = router_config(DEFAULT_ROUTER_ENDPOINT, DEFAULT_MOUNT)
    assert router["scouting"]["multicast"]["enabled"] is False
    assert router["listen"]["endpoints"] == ["tls/127.0.0.1:7447"]
    config = load_config(DEPLOY / "compose" / "service-base.yaml")
    assert config.zenoh.multicast_scouting is False
    assert all(ep.startswith("tls/127.0.0.1:") for ep in config.zenoh.connect)


def test_each_container_mounts_only_its_own_secrets(compose):
    for name in yaml.safe_load((TOPOLOGY_PATH).read_text())["services"]:
        service = compose["services"][name["name"]]
        mounts = sorted(volume.split(":")[0] for volume in service["volumes"])
        assert mounts == sorted(
            [f"./compose/secrets/config-{name['name']}.yaml", "./compose/secrets/tls/ca.pem"]
        ), name
        assert service["user"] == "${EXO_UID:-10001}:${EXO_GID:-10001}"
    router = compose["services"]["zenoh-router"]
    assert router["command"] == ["-c", "/secrets/router.json5"]
    assert not any("ca-key" in volume for volume in router["volumes"])
    assert compose["services"]["can-bus"]["env_file"] == "./compose/secrets/can.env"


def test_the_image_runs_as_an_unprivileged_user_and_a_failed_install_fails_the_build():
    lines = [
        line.strip()
        for line in (DEPLOY / "Dockerfile").read_text().splitlines()
        if line.strip() and not line.strip().startswith("#")
    ]
    users = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0"), users
    assert not any("|| true" in line or "|| :" in line for line in lines)
    install = next(i for i, line in enumerate(lines) if "pip install" in line)
    assert lines.index(f"USER {users[-1]}") > install  # installed as root, run as the user
