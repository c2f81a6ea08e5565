import os
import socket
import time
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    return Path(os.environ.get("EXO_SHARED_DIR", REPO.parent / "shared"))


@pytest.fixture
def shared() -> Path:
    path = shared_dir()
    if not path.is_dir():
        pytest.skip(f"shared reference data not found at {path} (set EXO_SHARED_DIR)")
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unique_can_channel(prefix: str = "test") -> str:
    """An exo-loopback channel no other run on this machine uses (a user's `exo up`
    on the default channel ``exo`` keeps running undisturbed)."""
    return f"{prefix}-{os.getpid()}-{time.monotonic_ns() % 10**9}"


def wait_until(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.01) -> bool:
    """Wait on a condition with a deadline (never a fixed sleep)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


def connect_remote_bus(url: str, deadline_s: float = 10.0, **kwargs: object):
    """A python-can ``remote`` client, retried until the server listens (or the deadline)."""
    import can

    deadline = time.monotonic() + deadline_s
    while True:
        try:
            return can.Bus(interface="remote", channel=url, **kwargs)
        except (OSError, can.CanError):  # server not listening yet: retried to the deadline
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
