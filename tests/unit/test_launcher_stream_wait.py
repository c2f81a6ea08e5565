"""The launcher's wait for the stream: it lasts while the bridge runs, and says why not."""

from __future__ import annotations

import threading
import time

from deploy.launch.stack import wait_for_stream


def test_a_monitor_that_sees_the_stream_late_is_waited_for_while_the_bridge_runs() -> None:
    seen = threading.Event()
    threading.Timer(0.3, seen.set).start()  # later than a short fixed start-up timeout
    assert wait_for_stream(seen, lambda: None, timeout_s=5.0, poll_s=0.05) is None


def test_a_bridge_that_exits_before_the_monitor_saw_anything_is_reported() -> None:
    seen = threading.Event()
    started = time.monotonic()
    assert (
        wait_for_stream(seen, lambda: 3, timeout_s=5.0, poll_s=0.05)
        == "imu_bridge exited with 3 before streaming"
    )
    reason = wait_for_stream(seen, lambda: 0, timeout_s=5.0, poll_s=0.05)
    assert reason is not None and "starved" in reason
    assert time.monotonic() - started < 2.0  # an exit ends the wait, not the timeout


def test_a_first_sample_seen_as_the_bridge_exits_counts_as_seen() -> None:
    seen = threading.Event()

    def exited() -> int:
        seen.set()  # the monitor got to it between the wait and the exit check
        return 0

    assert wait_for_stream(seen, exited, timeout_s=5.0, poll_s=0.01) is None


def test_a_silent_running_bridge_times_out() -> None:
    started = time.monotonic()
    assert (
        wait_for_stream(threading.Event(), lambda: None, timeout_s=0.3, poll_s=0.05)
        == "imu_bridge never started streaming"
    )
    assert 0.3 <= time.monotonic() - started < 2.0
