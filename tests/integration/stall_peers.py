"""Two real Zenoh peers for the stalled-observer test: a paced publisher and a reader.

    python -m tests.integration.stall_peers publish LISTEN_PORT SECONDS RATE_HZ OUT.json
    python -m tests.integration.stall_peers read CONNECT_PORT OUT.json

The publisher uses the stack's own TypedPublisher and session config. Both are bounded:
the publisher stops after SECONDS, the reader when its parent test sends SIGTERM (or
after 120 s at most), and each writes what it counted as JSON.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

from exolink.config import ZenohConfig
from exolink.messages import ImuSample
from exolink.zenoh_session import (
    RateLimitedLog,
    TopicCounters,
    TypedPublisher,
    make_decoding_handler,
    open_session,
)

KEY = "exo/test/stall"


def publish(port: int, seconds: float, rate_hz: float, out: str) -> None:
    # Small socket buffers: the stall fills them in a second instead of a minute.
    settings = ZenohConfig(listen=[f"tcp/127.0.0.1:{port}#so_sndbuf=65536"], connect=[])
    counters = TopicCounters()
    with open_session(settings) as session:
        publisher = TypedPublisher(session, KEY, ImuSample, counters)
        time.sleep(2.0)  # the reader connects and subscribes
        sample = ImuSample(
            side="left",
            segment="thigh",
            sim_time_s=0.0,
            gyro=(0.1, 0.2, 0.3),
            accel=(0.0, 0.0, 9.81),
        )
        period = 1.0 / rate_hz
        started = time.perf_counter()
        longest_put = 0.0
        worst_lateness = 0.0
        n = 0
        while time.perf_counter() - started < seconds:
            target = started + n * period
            now = time.perf_counter()
            if target > now:
                time.sleep(target - now)
            else:
                worst_lateness = max(worst_lateness, now - target)
            before = time.perf_counter()
            publisher.put(sample)
            longest_put = max(longest_put, time.perf_counter() - before)
            n += 1
        with open(out, "w") as f:
            json.dump(
                {"published": n, "longest_put_s": longest_put, "worst_lateness_s": worst_lateness},
                f,
            )
        publisher.undeclare()


def read(port: int, out: str) -> None:
    settings = ZenohConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}#so_rcvbuf=65536"])
    counters = TopicCounters()
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    handler = make_decoding_handler(
        ImuSample,
        counters,
        lambda _m: None,
        RateLimitedLog(__import__("logging").getLogger("stall")),
    )
    with open_session(settings) as session:
        subscriber = session.declare_subscriber(KEY, handler)
        print("subscribed", flush=True)
        done.wait(120.0)
        subscriber.undeclare()
        snapshot = counters.snapshot()
    with open(out, "w") as f:
        json.dump(
            {"received": snapshot["received"].get(KEY, 0), "gaps": snapshot["gaps"].get(KEY, 0)}, f
        )


if __name__ == "__main__":
    if sys.argv[1] == "publish":
        publish(int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), sys.argv[5])
    else:
        read(int(sys.argv[2]), sys.argv[3])
