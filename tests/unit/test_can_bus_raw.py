"""recv_raw / send_raw on a bus that is not exo-loopback: python-can's own Messages,
converted, so the 1 kHz loops run unchanged on socketcan or the remote relay."""

from __future__ import annotations

import time

import can

from exolink.can_bus import recv_raw, send_raw
from exolink.can_loopback import EXTENDED


def test_any_python_can_bus_gives_and_takes_raw_frames() -> None:
    channel = f"raw-{time.monotonic_ns()}"
    with (
        can.Bus(interface="virtual", channel=channel) as a,
        can.Bus(interface="virtual", channel=channel) as b,
    ):
        assert not hasattr(a, "recv_raw")
        assert recv_raw(b, 8) == []
        started = time.monotonic()
        assert recv_raw(b, 8, timeout=0.05) == [] and time.monotonic() - started >= 0.04
        send_raw(a, [(1, bytes(range(8))), (2, b"\x05")])
        a.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
        frames = recv_raw(b, 2, timeout=1.0)
        assert [(f[0], f[1], f[2]) for f in frames] == [(1, 0, bytes(range(8))), (2, 0, b"\x05")]
        rest = recv_raw(b, 8, timeout=1.0)
        assert [(f[0], f[1], f[2]) for f in rest] == [(0x1ABCDE, EXTENDED, b"\x01")]
