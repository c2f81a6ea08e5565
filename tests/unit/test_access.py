"""The stack's identities, link directions and access rules (exolink/access.py)."""

from __future__ import annotations

import itertools
import stat

import pytest
from pydantic import ValidationError

from exolink import keys
from exolink.access import (
    IDENTITIES,
    OBSERVERS,
    SERVICE_TOPICS,
    acl_for,
    connects_to,
    observer_acl,
    owned_topics,
    read_password,
    router_acl,
    write_credentials,
)
from exolink.config import ZenohConfig
from exolink.errors import ConfigError

DEVICE_KEYS = keys.for_device()

STACK = ["imu_bridge", "phase", "motor_emul", "torque", "optimizer", "monitor", "recorder"]


def opens(me: str) -> set[str]:
    return set(connects_to(me, [n for n in STACK if n != me]))


def test_every_pair_is_linked_once() -> None:
    for a, b in itertools.combinations(STACK, 2):
        assert (b in opens(a)) != (a in opens(b)), (a, b)


@pytest.mark.parametrize(
    ("source", "consumer"),
    [
        ("imu_bridge", "phase"),
        ("imu_bridge", "motor_emul"),
        ("phase", "torque"),
        ("motor_emul", "torque"),
        *((s, o) for s in SERVICE_TOPICS for o in ("monitor", "recorder")),
    ],
)
def test_a_source_opens_the_link_to_its_consumer(source, consumer) -> None:
    # Only the accepting side of a link learns (authenticated) who is at the other end.
    assert consumer in opens(source)


def test_a_name_outside_the_order_is_linked_to_by_everyone() -> None:
    assert connects_to("tester", ["phase", "torque"]) == []
    assert "tester" in connects_to("torque", ["phase", "tester"])


def rules_of(identity: str, subject: str) -> list[dict]:
    acl = acl_for(identity)
    ids = {rule for p in acl["policies"] if subject in p["subjects"] for rule in p["rules"]}
    return [r for r in acl["rules"] if r["id"] in ids]


@pytest.mark.parametrize("identity", [*SERVICE_TOPICS, *OBSERVERS])
def test_each_session_denies_by_default_and_takes_puts_only_from_owners(identity) -> None:
    acl = acl_for(identity)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    ingress_puts = {
        subject: [
            k
            for r in rules_of(identity, subject)
            if "ingress" in r["flows"] and "put" in r["messages"]
            for k in r["key_exprs"]
        ]
        for subject in ("stack", *IDENTITIES)
    }
    assert ingress_puts["stack"] == []
    assert ingress_puts["operator"] == []
    assert ingress_puts["phase"] == ["exo/exo1/*/phase", "exo/exo1/status/phase"]
    for observer in OBSERVERS:
        assert ingress_puts[observer] == [f"exo/exo1/status/{observer}"]


def test_only_the_operator_may_query_the_torque_control() -> None:
    for subject in ("stack", *IDENTITIES):
        queries = [
            k
            for r in rules_of("torque", subject)
            if "ingress" in r["flows"] and "query" in r["messages"]
            for k in r["key_exprs"]
        ]
        assert ("exo/exo1/torque/control" in queries) == (subject == "operator"), subject


def test_an_unknown_identity_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown identity 'intruder'"):
        acl_for("intruder")
    with pytest.raises(ValidationError, match="zenoh identity 'intruder' is not one of"):
        ZenohConfig(identity="intruder", password="x")


def test_credentials_go_together() -> None:
    with pytest.raises(ValidationError, match="identity and password go together"):
        ZenohConfig(identity="phase")
    with pytest.raises(ValidationError, match="access_control needs an identity"):
        ZenohConfig(identity="phase", password="x", access_control=True)


def test_the_credentials_file_is_private_and_holds_every_identity(tmp_path) -> None:
    path = write_credentials(tmp_path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    passwords = {name: read_password(tmp_path, name) for name in IDENTITIES}
    assert len(set(passwords.values())) == len(IDENTITIES)
    assert write_credentials(tmp_path) and read_password(tmp_path, "phase") != passwords["phase"]
    with pytest.raises(ConfigError, match="no credential for 'nobody'"):
        read_password(tmp_path, "nobody")
    with pytest.raises(ConfigError, match="cannot read the run's credentials"):
        read_password(tmp_path / "absent", "phase")


def test_an_observer_allows_all_but_a_put_on_a_topic_another_identity_owns() -> None:
    acl = observer_acl()
    assert acl["enabled"] and acl["default_permission"] == "allow"
    assert all(
        rule["permission"] == "deny" and rule["flows"] == ["ingress"] for rule in acl["rules"]
    )
    denied = {
        policy["subjects"][0]: next(r for r in acl["rules"] if r["id"] == policy["rules"][0])[
            "key_exprs"
        ]
        for policy in acl["policies"]
    }
    assert set(denied) == set(IDENTITIES)
    for identity in IDENTITIES:
        own = set(owned_topics(identity, DEVICE_KEYS))
        assert not own & set(denied[identity])
        for other in (*SERVICE_TOPICS, *OBSERVERS):
            if other != identity:
                assert set(owned_topics(other, DEVICE_KEYS)) <= set(denied[identity])


@pytest.mark.parametrize("identity", [*SERVICE_TOPICS, *OBSERVERS, "operator"])
def test_a_stacks_rules_name_its_own_device_only(identity: str) -> None:
    """A session of exo2's stack grants nothing on exo1's keys (nor on keys of no device)."""
    for section in (acl_for(identity, "exo2"), observer_acl("exo2"), router_acl("exo2")):
        patterns = [k for rule in section["rules"] for k in rule["key_exprs"]]
        assert patterns and all(k.startswith("exo/exo2/") for k in patterns), patterns


def test_a_clinics_exo_takes_commands_from_its_stations_operator_only() -> None:
    """run.local_operator false: torque's rules name the device's uplink identity (the
    station's operator, forwarded) and no longer the run's own operator."""

    def commanders(section: dict) -> list[str]:
        [rule] = [r for r in section["rules"] if r["id"] == "operator-commands"]
        [policy] = [p for p in section["policies"] if p["rules"] == ["operator-commands"]]
        assert rule["key_exprs"] == ["exo/exo2/torque/control"]
        return policy["subjects"]

    assert commanders(acl_for("torque", "exo2")) == ["operator", "exo2"]
    assert commanders(acl_for("torque", "exo2", local_operator=False)) == ["exo2"]
