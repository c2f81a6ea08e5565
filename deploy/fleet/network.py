"""Simulated hosts: one network namespace per exo and one for the station, on a bridge.

Everything lives inside namespaces this module makes: the bridge has a namespace of
its own (the "switch"), each host a veth link to it, and the private test subnet
exists on the hosts' ends only. Nothing is added to the namespace the caller runs in,
so no packet of the fleet can reach the machine's own interfaces or any address
outside the namespaces. A namespace is removed with everything in it, on exit,
failure or Ctrl-C (``Fleet`` is a context manager), and namespaces left by a run that
was killed outright are removed by the next one (``remove_stale``).

Needs root and ``ip netns`` (iproute2).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("exo.fleet")

PREFIX = "exofleet"
NETNS_DIR = Path("/run/netns")
# A private subnet, present only inside the namespaces (RFC 1918; TEST-NET ranges are
# for documentation and some hosts drop them).
DEFAULT_SUBNET = "10.77.0.0/24"
HOST_INTERFACE = "eth0"


class FleetNetworkError(RuntimeError):
    """The namespaces could not be made (not root, no ``ip netns``, a command failed)."""


def netns_unavailable_reason() -> str | None:
    """Why this machine cannot make the fleet's namespaces, or None if it can."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) on this machine"
    if os.geteuid() != 0:
        return f"network namespaces need root (running as uid {os.geteuid()})"
    probe = f"{PREFIX}-probe-{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise FleetNetworkError(f"ip {' '.join(args)}: {result.stderr.strip()}")


def _owner_alive(name: str) -> bool:
    """A fleet namespace is named ``exofleet-{pid}-...`` after the run that made it."""
    try:
        pid = int(name.split("-")[1])
    except (IndexError, ValueError):
        return False
    return Path(f"/proc/{pid}").exists()


def remove_stale() -> list[str]:
    """Remove the namespaces of fleet runs whose process is gone (killed with -9)."""
    removed = []
    if not NETNS_DIR.is_dir():
        return removed
    for entry in sorted(NETNS_DIR.iterdir()):
        if entry.name.startswith(f"{PREFIX}-") and not _owner_alive(entry.name):
            subprocess.run(["ip", "netns", "del", entry.name], capture_output=True)
            removed.append(entry.name)
    if removed:
        log.warning("removed %d namespaces left by a killed fleet run", len(removed))
    return removed


@dataclass(frozen=True)
class Host:
    name: str  # "station", "exo1", ...
    netns: str
    address: str  # on the test subnet
    switch_port: str  # its veth end on the bridge, in the switch namespace

    def exec_prefix(self) -> list[str]:
        """Run a command on this host: ``[*host.exec_prefix(), "python", ...]``."""
        return ["ip", "netns", "exec", self.netns]


@dataclass
class Fleet:
    """The switch, the station and ``exos`` exo hosts (``exo1`` ... ``exoN``)."""

    exos: int
    subnet: str = DEFAULT_SUBNET
    tag: str = field(default_factory=lambda: str(os.getpid()))
    hosts: dict[str, Host] = field(default_factory=dict)
    _made: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not 1 <= self.exos <= 50:
            raise ValueError(f"--exos {self.exos}: give 1 to 50")
        network = ipaddress.ip_network(self.subnet)
        if not network.is_private or network.num_addresses < self.exos + 4:
            raise ValueError(f"subnet {self.subnet} must be private and hold every host")
        addresses = list(network.hosts())
        names = ["station", *(f"exo{k}" for k in range(1, self.exos + 1))]
        for index, name in enumerate(names):
            self.hosts[name] = Host(
                name=name,
                netns=f"{PREFIX}-{self.tag}-{name}",
                address=str(addresses[index]),
                switch_port=f"p{index}",
            )
        self.switch = f"{PREFIX}-{self.tag}-switch"
        self.prefix_length = network.prefixlen

    @property
    def station(self) -> Host:
        return self.hosts["station"]

    @property
    def exo_hosts(self) -> list[Host]:
        return [host for name, host in self.hosts.items() if name != "station"]

    def __enter__(self) -> Fleet:
        remove_stale()
        try:
            self._add_netns(self.switch)
            _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.switch, "link", "set", "br0", "up")
            _ip("-n", self.switch, "link", "set", "lo", "up")
            for host in self.hosts.values():
                self._add_netns(host.netns)
                # Made inside the switch namespace with its peer straight in the host's:
                # neither end ever exists in the caller's namespace.
                _ip(
                    "-n",
                    self.switch,
                    "link",
                    "add",
                    host.switch_port,
                    "type",
                    "veth",
                    "peer",
                    "name",
                    HOST_INTERFACE,
                    "netns",
                    host.netns,
                )
                _ip("-n", self.switch, "link", "set", host.switch_port, "master", "br0", "up")
                _ip("-n", host.netns, "link", "set", "lo", "up")
                _ip(
                    "-n",
                    host.netns,
                    "addr",
                    "add",
                    f"{host.address}/{self.prefix_length}",
                    "dev",
                    HOST_INTERFACE,
                )
                _ip("-n", host.netns, "link", "set", HOST_INTERFACE, "up")
        except BaseException:
            self.close()
            raise
        return self

    def _add_netns(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)

    def set_link(self, host: str, up: bool) -> None:
        """Cut or restore a host's cable (its interface toward the bridge)."""
        _ip("-n", self.hosts[host].netns, "link", "set", HOST_INTERFACE, "up" if up else "down")

    def close(self) -> None:
        for name in reversed(self._made):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        self._made.clear()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> dict[str, object]:
        return {
            "subnet": self.subnet,
            "switch": self.switch,
            "hosts": {
                name: {"netns": host.netns, "address": host.address}
                for name, host in self.hosts.items()
            },
        }
