"""Two real Zenoh peers on loopback: typed pub/sub, malformed payloads, liveliness."""

import threading
import time

import pytest

from exolink import keys
from exolink.config import ExoConfig, ZenohConfig
from exolink.messages import GaitTruth, PhaseEstimate, encode_batch
from exolink.node import NodeRuntime
from exolink.zenoh_session import TelemetryBatch
from tests.conftest import free_port, wait_until

DEVICE_KEYS = keys.for_device()

pytestmark = pytest.mark.integration


@pytest.fixture
def two_peers(tmp_path):
    a_port, b_port = free_port(), free_port()
    a_ep, b_ep = f"tcp/127.0.0.1:{a_port}", f"tcp/127.0.0.1:{b_port}"
    conf_a = ExoConfig(zenoh=ZenohConfig(listen=[a_ep], connect=[b_ep]))
    conf_b = ExoConfig(zenoh=ZenohConfig(listen=[b_ep], connect=[a_ep]))
    conf_a.run.stats_dir = str(tmp_path)
    with (
        NodeRuntime("pub", conf_a, handle_signals=False) as a,
        NodeRuntime("sub", conf_b, handle_signals=False) as b,
    ):
        yield a, b


def test_typed_messages_arrive_in_order_with_sequence_numbers(two_peers):
    a, b = two_peers
    got: list[PhaseEstimate] = []
    b.subscribe(DEVICE_KEYS.phase("left"), PhaseEstimate, got.append)
    b.ready()
    assert not a.wait_for_peers(["sub"], timeout_s=10)
    pub = a.publisher(DEVICE_KEYS.phase("left"), PhaseEstimate)
    for i in range(200):
        pub.put(PhaseEstimate(side="left", phase_pct=i * 0.5))
    assert wait_until(lambda: len(got) == 200, 10)
    assert [m.seq for m in got] == list(range(1, 201))
    assert all(m.stamp_ns > 0 and m.origin_ns == m.stamp_ns for m in got)
    assert b.counters.snapshot()["gaps"] == {}


def test_malformed_payloads_are_counted_and_never_delivered(two_peers):
    a, b = two_peers
    got: list[PhaseEstimate] = []
    b.subscribe(DEVICE_KEYS.phase("right"), PhaseEstimate, got.append)
    b.ready()
    assert not a.wait_for_peers(["sub"], timeout_s=10)
    raw = a.session.declare_publisher(DEVICE_KEYS.phase("right"))
    raw.put(b"garbage")
    raw.put(PhaseEstimate(phase_pct=150.0).encode())  # out of range
    raw.put(PhaseEstimate(phase_pct=float("nan")).encode())
    raw.put(PhaseEstimate(phase_pct=42.0, seq=1).encode())
    assert wait_until(lambda: len(got) == 1, 10)
    assert got[0].phase_pct == 42.0
    assert wait_until(
        lambda: b.counters.snapshot()["malformed"].get(DEVICE_KEYS.phase("right")) == 3, 5
    )
    raw.undeclare()


def test_liveliness_shows_who_is_up(two_peers):
    a, b = two_peers
    b.ready()
    assert a.wait_for_peers(["sub"], timeout_s=10) == []
    assert a.wait_for_peers(["nobody"], timeout_s=0.3) == ["nobody"]


def test_stop_event_and_stats_file(tmp_path):
    conf = ExoConfig(zenoh=ZenohConfig(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    conf.run.stats_dir = str(tmp_path)
    with NodeRuntime("solo", conf, handle_signals=False) as rt:
        rt.metrics["answer"] = 42
        timer = threading.Timer(0.1, rt.stop_event.set)
        timer.start()
        assert rt.stop_event.wait(5)
    stats = (tmp_path / "solo.json").read_text()
    assert '"answer": 42' in stats


def test_a_closing_publisher_waits_until_a_slow_subscriber_has_everything(two_peers):
    """Closing a session discards what is still queued for a reader that is behind;
    the publisher's close flushes first, so a slow observer misses nothing."""
    a, b = two_peers
    got: list[int] = []

    def slow_reader(message: PhaseEstimate) -> None:
        got.append(message.seq)
        time.sleep(0.0005)  # a starved reader: its receive path is blocked meanwhile

    b.subscribe(DEVICE_KEYS.phase("left"), PhaseEstimate, slow_reader)
    b.ready()
    assert not a.wait_for_peers(["sub"], timeout_s=10)
    pub = a.publisher(DEVICE_KEYS.phase("left"), PhaseEstimate)
    sent = 3000
    for i in range(sent):
        pub.put(PhaseEstimate(side="left", phase_pct=(i % 200) * 0.5))
    behind_at_close = sent - len(got)
    a.close()
    assert behind_at_close > 100, "the reader was not behind; the test proves nothing"
    # The flush proves the samples reached the reader's session; its callback thread
    # may still be working through them.
    wait_until(lambda: len(got) == sent, 10)
    missing = sorted(set(range(1, sent + 1)) - set(got))
    assert not missing, f"{len(missing)} of {behind_at_close} lost: {missing[:3]}..{missing[-3:]}"
    assert got == list(range(1, sent + 1))
    assert a.metrics["flush"]["answered"] == ["sub"]


def test_a_batch_arrives_as_its_messages_with_their_own_sequence_numbers(two_peers):
    a, b = two_peers
    got: list[GaitTruth] = []
    polled: list[GaitTruth] = []
    b.subscribe(DEVICE_KEYS.truth("left"), GaitTruth, got.append)
    feed = b.subscribe_polled(DEVICE_KEYS.truth("left"), GaitTruth)
    columns = b.subscribe_columns(DEVICE_KEYS.truth("left"), GaitTruth)
    b.ready()
    assert not a.wait_for_peers(["sub"], timeout_s=10)
    pub = a.publisher(DEVICE_KEYS.truth("left"), GaitTruth)
    batch = TelemetryBatch(10)
    for i in range(25):
        batch.add(
            pub,
            GaitTruth(side="left", phase_pct=float(i), sim_time_s=i * 0.002),
            stamp_ns=1_000 + i,
        )
        batch.tick()
    batch.flush()
    assert wait_until(lambda: len(got) == 25, 10)
    assert [m.seq for m in got] == list(range(1, 26))
    assert [m.stamp_ns for m in got] == [1_000 + i for i in range(25)]
    assert [m.phase_pct for m in got] == [float(i) for i in range(25)]
    assert wait_until(lambda: feed.drain(polled.append) > 0 or len(polled) == 25, 5)
    while feed.drain(polled.append):
        pass
    assert [m.seq for m in polled] == list(range(1, 26))
    rows = columns.drain()
    assert [len(r) for r in rows] == [10, 10, 5]  # a payload (batch) at a time
    assert [int(s) for r in rows for s in r["seq"]] == list(range(1, 26))
    assert [int(s) for r in rows for s in r["stamp_ns"]] == [1_000 + i for i in range(25)]
    assert [float(p) for r in rows for p in r["phase_pct"]] == [float(i) for i in range(25)]
    counters = b.counters.snapshot()
    assert counters["gaps"] == {}
    assert a.counters.snapshot()["published"][DEVICE_KEYS.truth("left")] == 25


def test_a_batch_with_one_bad_item_is_dropped_whole_and_counted_once(two_peers):
    a, b = two_peers
    got: list[GaitTruth] = []
    b.subscribe(DEVICE_KEYS.truth("right"), GaitTruth, got.append)
    columns = b.subscribe_columns(DEVICE_KEYS.truth("right"), GaitTruth)
    b.ready()
    assert not a.wait_for_peers(["sub"], timeout_s=10)
    raw = a.session.declare_publisher(DEVICE_KEYS.truth("right"))
    good = GaitTruth(side="right", phase_pct=10.0).encode_with(1, 5, 5)
    bad = GaitTruth(side="right", knee_angle_rad=float("nan")).encode_with(2, 6, 6)
    raw.put(encode_batch([good, bad], 7))
    raw.put(encode_batch([good], 7)[:-3])  # cut short
    raw.put(encode_batch([GaitTruth(side="right", phase_pct=20.0).encode_with(3, 8, 8)], 9))
    assert wait_until(lambda: len(got) == 1, 10)
    assert got[0].phase_pct == 20.0
    # Both subscriptions judge alike, and each counts what it dropped.
    assert wait_until(
        lambda: b.counters.snapshot()["malformed"].get(DEVICE_KEYS.truth("right")) == 2, 5
    )
    rows = columns.drain()
    assert [float(r["phase_pct"][0]) for r in rows] == [20.0]
    assert b.counters.snapshot()["malformed"][DEVICE_KEYS.truth("right")] == 4
    raw.undeclare()


def test_a_one_slot_handoff_keeps_the_newest_and_a_wake_stops_its_reader(two_peers):
    a, b = two_peers
    feed = b.subscribe_polled(DEVICE_KEYS.phase("left"), PhaseEstimate, capacity=1)
    b.ready()
    assert not a.wait_for_peers(["sub"], timeout_s=10)
    pub = a.publisher(DEVICE_KEYS.phase("left"), PhaseEstimate)
    got: list[int] = []
    busy = threading.Event()
    stop = threading.Event()

    def take(message: PhaseEstimate) -> None:
        got.append(message.seq)
        if message.seq == 1:
            busy.wait(5.0)  # a reader that falls behind while more frames arrive

    reader = threading.Thread(
        target=lambda: [None for _ in iter(lambda: feed.receive(take, stop), False)], daemon=True
    )
    reader.start()
    pub.put(PhaseEstimate(side="left", phase_pct=1.0))
    assert wait_until(lambda: got == [1], 10)
    for i in range(2, 11):
        pub.put(PhaseEstimate(side="left", phase_pct=float(i)))
    time.sleep(0.5)  # all of them are in, one slot holds the newest
    busy.set()
    assert wait_until(lambda: got == [1, 10], 10), got
    # What was skipped is a sequence gap, as any loss is.
    assert b.counters.gaps.get(DEVICE_KEYS.phase("left"), 0) == 8  # seq 2-9
    stop.set()
    feed.wake()
    reader.join(5.0)
    assert not reader.is_alive()
    assert got == [1, 10]
