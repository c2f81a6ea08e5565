"""Who may do what on the stack's Zenoh network: identities and their access rules.

This is Zenoh's own authentication (usrpwd) and access control, configured per session;
there is no scheme of ours on the wire. ``exo up`` gives every process an identity with
a per-run password (docs/safety.md, "Who may do what on Zenoh"):

* every session's listener takes only peers that present a run credential, so a
  process without one opens no session with the stack: it reads nothing and reaches no
  queryable;
* the guarded sessions (:data:`GUARDED`: the consumers that act on what they take in)
  accept a put only from the identity that owns the topic (only phase publishes phase,
  only imu_bridge the IMU and truth topics, only torque the torque topics), a query on
  ``exo/{device}/torque/control`` only from the operator, and from the observers (monitor,
  recorder, dashboard) nothing but subscriptions and their own status: they are
  read-only;
* the observers' sessions take in everything but a put on a topic another identity
  owns (:func:`observer_acl`), so what they record came from the topic's owner.

Why the links have a direction: usrpwd authenticates the side that opens a link to
the side that accepts it, not the other way, so only the accepting side knows who is at
the other end. Each rule above is therefore enforced where the publisher opened the
link: a publisher connects to its consumers (imu_bridge to phase and motor_emul, phase
to torque, every service to the observers) and the operator to the torque service
(:func:`connects_to`). An observer outside the run (``exo record --run-dir``) is a
client of the monitor, which authenticates it and forwards it the topics. What a
session accepts from a peer it opened a link to itself (an endpoint the launcher gave
it) is only what carries no authority: declarations, liveliness tokens, replies, and the
flush and optimizer queries.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

from exolink import keys
from exolink.errors import ConfigError

# What each service publishes besides its own status (exo/{device}/status/{service}),
# as keys below its device (exolink/keys).
SERVICE_TOPICS: dict[str, tuple[str, ...]] = {
    "imu_bridge": ("imu", "sim/truth/*"),
    "phase": ("*/phase",),
    "torque": ("*/torque/state",),
    "motor_emul": (),
    "optimizer": (),
}
# The uplink (exo up --uplink, deploy/fleet/router.py) takes in what the station asks
# for and forwards it; to the stack's own sessions it is one more observer.
OBSERVERS = ("monitor", "recorder", "dashboard", "uplink")
# The sessions that apply the deny-by-default rules of acl_for: the consumers that act
# on what they take in (phase on IMU frames, motor_emul on the wearer's knee, torque on
# phase estimates and commands), the ones between the network and the motor. The
# observers apply observer_acl; imu_bridge and the optimizer take in nothing with
# authority and apply no rules.
GUARDED = ("phase", "motor_emul", "torque")
OPERATOR = "operator"
IDENTITIES = (*SERVICE_TOPICS, *OBSERVERS, OPERATOR)
# Who opens the link to whom (a session connects to every one after it): publishers
# before their consumers, so each consumer accepts, and so authenticates, its sources.
CONNECT_ORDER = (
    "imu_bridge",
    "phase",
    "motor_emul",
    # The uplink opens its links to torque and to the observers, so they authenticate
    # it: torque takes the station operator's commands from it (acl_for).
    "uplink",
    "torque",
    "optimizer",
    "monitor",
    "recorder",
    "dashboard",
)

# In a run directory: every identity's ``user:password``, the listeners' dictionary
# (zenoh's format), readable by the run's user only.
CREDENTIALS_FILE = "zenoh-credentials.txt"
# In the compose bring-up's secrets directory (deploy/compose/provision.py): the CA that
# signed its router's TLS certificate.
CA_CERTIFICATE_FILE = "tls/ca.pem"

_DECLARATIONS = [
    "declare_subscriber",
    "declare_queryable",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def _open_queries(device: keys.DeviceKeys) -> list[str]:
    """Queries anyone on the stack may send: a subscriber's flush check and a design query."""
    return [f"{device.root}/flush/**", device.optimizer_design]


def connects_to(me: str, peers: list[str]) -> list[str]:
    """The peers ``me`` opens links to: those after it in CONNECT_ORDER (names not in
    it come last, in the order given)."""
    order = [
        *(name for name in CONNECT_ORDER if name in peers or name == me),
        *(name for name in peers if name not in CONNECT_ORDER),
    ]
    if me not in order:
        order.append(me)
    return [name for name in order[order.index(me) + 1 :] if name in peers]


class _AccessRules:
    """An ``access_control`` section being built: subjects, rules, and the policies
    that tie each rule to the subjects it binds."""

    def __init__(self, subjects: list[dict[str, Any]] | None = None) -> None:
        self.subjects: list[dict[str, Any]] = list(subjects or [])
        self._rules: list[dict[str, Any]] = []
        self._policies: list[dict[str, Any]] = []

    def user(self, name: str) -> None:
        self.subjects.append({"id": name, "usernames": [name]})

    def rule(
        self,
        permission: str,
        rule_id: str,
        who: list[str],
        flows: list[str],
        messages: list[str],
        key_exprs: list[str],
    ) -> None:
        self._rules.append(
            {
                "id": rule_id,
                "permission": permission,
                "flows": flows,
                "messages": messages,
                "key_exprs": key_exprs,
            }
        )
        self._policies.append({"rules": [rule_id], "subjects": who})

    def section(self, default_permission: str) -> dict[str, Any]:
        return {
            "enabled": True,
            "default_permission": default_permission,
            "rules": self._rules,
            "subjects": self.subjects,
            "policies": self._policies,
        }


def owned_topics(name: str, device: keys.DeviceKeys) -> list[str]:
    """The keys ``name`` alone may put on: its topics and its status, on ``device``."""
    return [
        *(f"{device.root}/{below}" for below in SERVICE_TOPICS.get(name, ())),
        device.status(name),
    ]


def acl_for(
    identity: str, device: str = keys.DEFAULT_DEVICE, *, local_operator: bool = True
) -> dict[str, Any]:
    """The ``access_control`` section of ``identity``'s session on ``device``'s stack
    (deny by default: nothing of another device is taken in). Without
    ``local_operator``, only a station's operator, through the device's uplink, may
    send torque commands."""
    if identity not in IDENTITIES:
        raise ValueError(f"unknown identity {identity!r}; known: {', '.join(IDENTITIES)}")
    own = keys.for_device(device)
    # Every link: only the stack's processes can open one (usrpwd), and a link this
    # session opened goes to an endpoint the launcher named.
    acl = _AccessRules([{"id": "stack", "link_protocols": ["tcp"]}])
    root = own.all_data
    acl.rule(
        "allow",
        "declarations",
        ["stack"],
        ["ingress", "egress"],
        [*_DECLARATIONS, "liveliness_token", "reply"],
        [root],
    )
    acl.rule("allow", "open-queries", ["stack"], ["ingress"], ["query"], _open_queries(own))
    acl.rule("allow", "send-anything", ["stack"], ["egress"], ["put", "delete", "query"], [root])
    for name in (*SERVICE_TOPICS, *OBSERVERS):
        acl.user(name)
        acl.rule(
            "allow", f"{name}-publishes", [name], ["ingress"], ["put"], owned_topics(name, own)
        )
    acl.user(OPERATOR)
    commanders = [OPERATOR] if local_operator else []
    if device not in IDENTITIES:
        # A clinic's station commands this exo through its uplink, which presents the
        # device's fleet identity (deploy/fleet): the station's router lets only the
        # station's operator send these queries (fleet_router_acl).
        acl.user(device)
        commanders.append(device)
    acl.rule("allow", "operator-commands", commanders, ["ingress"], ["query"], [own.torque_control])
    return acl.section("deny")


def observer_acl(device: str = keys.DEFAULT_DEVICE) -> dict[str, Any]:
    """The ``access_control`` section of an observer's session (monitor, recorder,
    dashboard): everything is allowed but a put on a topic another identity owns, so
    what an observer records or reports as torque came from torque, phase from phase
    and the IMU and truth streams from imu_bridge.

    Allow by default, not deny: with the guarded sessions' deny-by-default rules on the
    observers too, the chain lost its phase more often while a recorder was stopped
    and resumed (docs/performance.md, change 21), and an observer acts on nothing.
    """
    owners = (*SERVICE_TOPICS, *OBSERVERS)
    own = keys.for_device(device)
    acl = _AccessRules()
    for name in (*owners, OPERATOR):
        foreign = [key for other in owners if other != name for key in owned_topics(other, own)]
        acl.user(name)
        acl.rule("deny", f"{name}-not-others", [name], ["ingress"], ["put", "delete"], foreign)
    return acl.section("allow")


def router_acl(device: str = keys.DEFAULT_DEVICE) -> dict[str, Any]:
    """The ``access_control`` section of the compose bring-up's router (deploy/compose).

    There every service is a client of one router, so the router authenticates every
    link (each client opens its own) and applies the rules of :func:`acl_for` to what
    each identity sends in: a put only on the topics it owns and its own status, a
    query on ``exo/{device}/torque/control`` only from the operator, a liveliness token only
    under its own name (a token is how torque sees that its phase source lives). Deny
    by default; what the router forwards to its clients is not restricted.
    """
    own = keys.for_device(device)
    acl = _AccessRules()
    for name in IDENTITIES:
        acl.user(name)
    everyone = list(IDENTITIES)
    root = own.all_data
    acl.rule(
        "allow", "declarations", everyone, ["ingress", "egress"], [*_DECLARATIONS, "reply"], [root]
    )
    acl.rule("allow", "open-queries", everyone, ["ingress"], ["query"], _open_queries(own))
    acl.rule(
        "allow",
        "deliver",
        everyone,
        ["egress"],
        ["put", "delete", "query", "liveliness_token"],
        [root],
    )
    for name in (*SERVICE_TOPICS, *OBSERVERS):
        acl.rule(
            "allow", f"{name}-publishes", [name], ["ingress"], ["put"], owned_topics(name, own)
        )
        acl.rule(
            "allow",
            f"{name}-is-alive",
            [name],
            ["ingress"],
            ["liveliness_token"],
            [own.alive(name)],
        )
    acl.rule("allow", "operator-commands", [OPERATOR], ["ingress"], ["query"], [own.torque_control])
    return acl.section("deny")


def write_credentials(run_dir: Path) -> Path:
    """A fresh password for every identity, in ``run_dir/CREDENTIALS_FILE`` (mode 0600)."""
    path = run_dir / CREDENTIALS_FILE
    lines = "".join(f"{name}:{secrets.token_urlsafe(18)}\n" for name in IDENTITIES)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as out:
        out.write(lines)
    os.chmod(path, 0o600)
    return path


def tls_root_ca(run_dir: Path | None, endpoint: str) -> str | None:
    """The CA to trust for ``endpoint``: the directory's, for a ``tls/`` endpoint."""
    if run_dir is None or not endpoint.startswith("tls/"):
        return None
    path = run_dir / CA_CERTIFICATE_FILE
    if not path.exists():
        raise ConfigError(
            f"{endpoint} is TLS, and {run_dir} holds no {CA_CERTIFICATE_FILE} "
            "(exo compose secrets writes it)"
        )
    return str(path)


def read_password(run_dir: Path, identity: str) -> str:
    """``identity``'s password for the run in ``run_dir`` (ConfigError if there is none)."""
    path = run_dir / CREDENTIALS_FILE
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ConfigError(f"cannot read the run's credentials {path}: {exc.strerror}") from exc
    for line in lines:
        user, _, password = line.partition(":")
        if user == identity and password:
            return password
    raise ConfigError(f"{path} holds no credential for {identity!r}")


# A clinic's station (deploy/fleet): its own services, under the device "station", and
# the operator who commands the exos.
STATION_DEVICE = "station"
STATION_IDENTITIES = ("recorder", "dashboard", "optimizer", OPERATOR)


def fleet_router_acl(devices: list[str]) -> dict[str, Any]:
    """The ``access_control`` section of a clinic station's router (deploy/fleet).

    Each exo's uplink authenticates as its device's name: it may put, and declare
    liveliness tokens, only under ``exo/{its device}/``. The station's services may put
    only under ``exo/station/``. A query on an exo's ``torque/control`` is taken in only
    from the operator. Deny by default; what the router forwards is not restricted.
    """
    for device in devices:
        keys.check_device(device)
    acl = _AccessRules()
    for name in (*devices, *STATION_IDENTITIES):
        acl.user(name)
    everyone = [*devices, *STATION_IDENTITIES]
    every_key = keys.EVERYTHING
    acl.rule(
        "allow",
        "declarations",
        everyone,
        ["ingress", "egress"],
        [*_DECLARATIONS, "reply"],
        [every_key],
    )
    acl.rule(
        "allow",
        "deliver",
        everyone,
        ["egress"],
        ["put", "delete", "query", "liveliness_token"],
        [every_key],
    )
    anyone = keys.DeviceKeys.any()
    station = keys.for_device(STATION_DEVICE)
    acl.rule(
        "allow",
        "open-queries",
        everyone,
        ["ingress"],
        ["query"],
        [f"{anyone.root}/flush/**", station.optimizer_design],
    )
    for device in devices:
        own = keys.for_device(device).all_data
        acl.rule("allow", f"{device}-publishes", [device], ["ingress"], ["put", "delete"], [own])
        acl.rule("allow", f"{device}-is-alive", [device], ["ingress"], ["liveliness_token"], [own])
    services = [name for name in STATION_IDENTITIES if name != OPERATOR]
    acl.rule(
        "allow",
        "station-publishes",
        services,
        ["ingress"],
        ["put", "delete", "liveliness_token"],
        [station.all_data],
    )
    acl.rule(
        "allow", "operator-commands", [OPERATOR], ["ingress"], ["query"], [anyone.torque_control]
    )
    return acl.section("deny")
