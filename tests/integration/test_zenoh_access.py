"""Zenoh access control with real sessions on loopback: a denied put or query never
reaches its target, and a peer without the run's credentials reaches nothing."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zenoh

from deploy.launch.endpoints import free_ports
from exolink import keys
from exolink.access import read_password, write_credentials
from exolink.config import ZenohConfig
from exolink.zenoh_session import open_session

DEVICE_KEYS = keys.for_device()

SETTLE_S = 1.0


class Counter:
    def __init__(self) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, item: zenoh.Sample | zenoh.Query) -> None:
        with self._lock:
            self.keys.append(str(item.key_expr))
        if isinstance(item, zenoh.Query):
            item.reply(DEVICE_KEYS.torque_control, b"ok")


@pytest.fixture
def run(tmp_path: Path):
    """A phase and a torque session with the run's rules, and a way to open others."""
    dictionary = write_credentials(tmp_path)
    torque_port, phase_port, observer_port = free_ports(3)
    torque_ep = f"tcp/127.0.0.1:{torque_port}"
    opened: list[zenoh.Session] = []

    def session(
        identity: str | None,
        *,
        listen: list[str] = (),
        connect: list[str] = (),
        acl: bool = True,
        mode: str = "peer",
        password: str | None = None,
    ) -> zenoh.Session:
        settings = ZenohConfig(
            mode=mode,
            listen=list(listen),
            connect=list(connect),
            identity=identity,
            password=password or (read_password(tmp_path, identity) if identity else None),
            dictionary_file=str(dictionary) if identity else None,
            access_control=acl and identity is not None,
        )
        s = open_session(settings)
        opened.append(s)
        return s

    torque = session("torque", listen=[torque_ep])
    phase = session("phase", listen=[f"tcp/127.0.0.1:{phase_port}"], connect=[torque_ep])
    phases, queries = Counter(), Counter()
    torque.declare_subscriber(DEVICE_KEYS.all_phase, phases)
    torque.declare_queryable(DEVICE_KEYS.torque_control, queries)
    time.sleep(SETTLE_S)
    yield {
        "torque": torque_ep,
        "phase": phase,
        "phases": phases,
        "queries": queries,
        "session": session,
        "observer_ep": f"tcp/127.0.0.1:{observer_port}",
    }
    for s in reversed(opened):
        s.close()


def ask(session: zenoh.Session) -> list[zenoh.Reply]:
    return list(session.get(f"{DEVICE_KEYS.torque_control}?action=reset&side=all", timeout=1.0))


def test_the_owner_of_a_topic_reaches_its_consumer(run) -> None:
    run["phase"].put(DEVICE_KEYS.phase("right"), b"estimate")
    time.sleep(0.3)
    assert run["phases"].keys == [DEVICE_KEYS.phase("right")]


def test_an_observer_reads_but_its_put_and_its_command_never_arrive(run) -> None:
    recorder = run["session"]("recorder", connect=[run["torque"]], listen=[run["observer_ep"]])
    seen = Counter()
    recorder.declare_subscriber(DEVICE_KEYS.all_phase, seen)
    time.sleep(SETTLE_S)
    recorder.put(DEVICE_KEYS.phase("left"), b"forged")
    assert ask(recorder) == []
    time.sleep(0.3)
    assert run["phases"].keys == []
    assert run["queries"].keys == []


def test_an_observer_takes_each_topic_only_from_its_owner(run) -> None:
    monitor = run["session"]("monitor", listen=[run["observer_ep"]])
    seen = Counter()
    monitor.declare_subscriber(DEVICE_KEYS.all_data, seen)
    # As exo up links them: the publisher opens the link to the observer.
    publisher = run["session"]("phase", connect=[run["observer_ep"]])
    torque = run["session"]("torque", connect=[run["observer_ep"]], acl=False)
    time.sleep(SETTLE_S)
    publisher.put(DEVICE_KEYS.phase("right"), b"estimate")
    publisher.put(DEVICE_KEYS.torque_state("right"), b"forged")
    publisher.put(DEVICE_KEYS.status("torque"), b"forged")
    publisher.put(DEVICE_KEYS.status("phase"), b"status")
    torque.put(DEVICE_KEYS.phase("left"), b"forged")
    torque.put(DEVICE_KEYS.torque_state("left"), b"state")
    time.sleep(0.3)
    assert sorted(seen.keys) == sorted(
        [DEVICE_KEYS.phase("right"), DEVICE_KEYS.status("phase"), DEVICE_KEYS.torque_state("left")]
    )


def test_only_the_operator_reaches_the_control_queryable(run) -> None:
    phase_as_operator = ask(run["phase"])
    operator = run["session"]("operator", connect=[run["torque"]], acl=False, mode="client")
    time.sleep(SETTLE_S)
    replies = ask(operator)
    assert phase_as_operator == []
    assert [r.ok is not None for r in replies] == [True]
    assert run["queries"].keys == [DEVICE_KEYS.torque_control]


STRANGERS = {
    "no credentials": {"identity": None},
    "a wrong password": {"identity": "operator", "password": "not-the-password", "acl": False},
}


@pytest.mark.parametrize("credentials", STRANGERS)
def test_a_client_without_the_runs_credentials_cannot_open_a_session(run, credentials) -> None:
    stranger = STRANGERS[credentials]
    settings = dict(stranger)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        run["session"](settings.pop("identity"), connect=[run["torque"]], mode="client", **settings)


@pytest.mark.parametrize("credentials", STRANGERS)
def test_a_peer_without_the_runs_credentials_reaches_nothing(run, credentials) -> None:
    stranger_settings = dict(STRANGERS[credentials])
    stranger = run["session"](
        stranger_settings.pop("identity"), connect=[run["torque"]], **stranger_settings
    )
    seen = Counter()
    stranger.declare_subscriber(DEVICE_KEYS.all_data, seen)
    time.sleep(SETTLE_S)
    run["phase"].put(DEVICE_KEYS.phase("right"), b"estimate")
    stranger.put(DEVICE_KEYS.phase("left"), b"forged")
    replies = ask(stranger)
    time.sleep(0.3)
    assert replies == []
    assert run["queries"].keys == []
    assert run["phases"].keys == [DEVICE_KEYS.phase("right")]
    assert [k for k in seen.keys if k != DEVICE_KEYS.phase("left")] == []  # only its own put
