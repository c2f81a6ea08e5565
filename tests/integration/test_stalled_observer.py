"""A reader that stops (SIGSTOP) never holds up a publisher, and what it missed is counted.

Real processes on loopback: a publisher of the stack's own kind (TypedPublisher, the
stack's session config) at 10 kHz, and a reader that is stopped for 6 s, long enough
for the kernel's socket buffers and Zenoh's queue to fill. With blocking congestion
control the publisher's puts would then wait for the reader for seconds.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import free_port, wait_until

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]
PEERS = [sys.executable, "-m", "tests.integration.stall_peers"]


def test_a_stopped_reader_costs_the_publisher_nothing_and_its_loss_is_counted(tmp_path):
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    pub_out, read_out = tmp_path / "pub.json", tmp_path / "read.json"
    publisher = subprocess.Popen(
        [*PEERS, "publish", str(port), "14", "10000", str(pub_out)], cwd=REPO, env=env
    )
    reader = subprocess.Popen(
        [*PEERS, "read", str(port), str(read_out)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert reader.stdout is not None and "subscribed" in reader.stdout.readline()
        time.sleep(3.0)  # streaming
        reader.send_signal(signal.SIGSTOP)
        time.sleep(6.0)
        reader.send_signal(signal.SIGCONT)
        assert publisher.wait(timeout=60) == 0
        time.sleep(1.0)  # the reader drains what reached it
        reader.send_signal(signal.SIGTERM)
        assert reader.wait(timeout=30) == 0
    finally:
        for proc in (publisher, reader):
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)
                proc.kill()
                proc.wait()
    assert wait_until(lambda: pub_out.exists() and read_out.exists(), 5)
    published = json.loads(pub_out.read_text())
    seen = json.loads(read_out.read_text())
    # The publisher never waited on the stopped reader (a blocked put lasts seconds).
    assert published["longest_put_s"] < 0.05, published
    assert published["worst_lateness_s"] < 0.2, published
    # The reader lost samples while stopped, and every one of them is counted.
    assert seen["gaps"] > 0, seen
    assert seen["received"] + seen["gaps"] <= published["published"]
    assert (
        published["published"] - seen["received"] - seen["gaps"] < 0.01 * published["published"]
    ), (published, seen)
