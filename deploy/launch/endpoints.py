"""Loopback ports and the Zenoh mesh of the stack's peers."""

from __future__ import annotations

import socket
import time
from pathlib import Path
from typing import Any

from exolink.access import GUARDED, OBSERVERS, connects_to, read_password
from exolink.config import ZenohConfig


def free_ports(count: int) -> list[int]:
    """Distinct free TCP ports on 127.0.0.1 (held open together so they differ)."""
    sockets = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            sockets.append(s)
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # As the CAN server does: a port in TIME_WAIT from the previous run is free.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def wait_for_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def mesh(endpoints: dict[str, str], me: str, credentials: Path | None = None) -> ZenohConfig:
    """Each peer listens on its own loopback port; every pair is linked once, opened by
    the side exolink/access.py names (publishers open links to their consumers, so each
    consumer authenticates its sources). With ``credentials`` (the run's file), the
    session presents ``me``'s identity, takes only peers with a run credential, and, if
    it is a consumer of topics (``GUARDED``), applies its identity's access rules."""
    peers = [name for name in endpoints if name != me]
    settings: dict[str, Any] = {}
    if credentials is not None:
        settings = {
            "identity": me,
            "password": read_password(credentials.parent, me),
            "dictionary_file": str(credentials),
            "access_control": me in GUARDED or me in OBSERVERS,
        }
    return ZenohConfig(
        mode="peer",
        listen=[endpoints[me]],
        connect=[endpoints[name] for name in connects_to(me, peers)],
        **settings,
    )
