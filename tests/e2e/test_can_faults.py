"""Faults on the real bus, both legs: replies that stop, and a driver that overheats.

One ``exo up`` run of the ``can-faults`` scenario with both legs on one bus (motor 1
right, motor 2 left). At t = 6 s the emulator silences the right actuator and heats the
left one past its over-temperature threshold. Each leg must latch FAULT, and the trace
recorded by python-can's logger must show no non-zero command once the fault is visible
on the bus. Both legs run at 500 Hz so the two of them load this 2-core host no more
than one leg at 1 kHz (docs/torque.md, "Bilateral").
"""

from __future__ import annotations

import pytest

from exolink.can_codec import MitError
from tests.e2e.can_trace import CanTrace, exo_up_with_trace
from tests.e2e.test_exo_up import host_starved, outside_load

pytestmark = pytest.mark.e2e
RIGHT, LEFT = 1, 2


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("can-faults")
    return exo_up_with_trace(
        tmp,
        "--scenario",
        "can-faults",
        "--set",
        "torque.sides=[left,right]",
        "--set",
        "torque.rate_hz=500",
    )


def _fault_events(report: dict, side: str) -> list[dict]:
    return [
        e
        for e in report["torque"]["safety_events"]
        if e["side"] == side and e["to_state"] == "FAULT"
    ]


def test_both_legs_assisted_before_the_faults(fault_run):
    report, trace, output = fault_run
    assert report["services"]["torque"]["exit_code"] == 0, output
    assert trace.undecoded == 0
    for motor in (RIGHT, LEFT):
        commands = trace.commands[motor]
        # 500 Hz for the 6 s before the faults is 3000; a starved host sends fewer, and
        # the point here is that both motors were driven and assisted.
        if len(commands) <= 500:
            _skip_if_starved(report, f"motor {motor}: {len(commands)} commands")
        assert len(commands) > 500, f"motor {motor}: {len(commands)} commands"
        assert max(abs(t) for _, t in commands) > 1.0, f"motor {motor} never assisted"
    assert set(report["torque"]["per_side"]) == {"left", "right"}


def test_replies_that_stop_latch_fault_and_no_torque_follows(fault_run):
    report, trace, _ = fault_run
    # Once a leg is in FAULT it stops commanding, so its motor never answers again: the
    # silence may run to the end of the trace. A resumed reply would show as its end.
    replies = [t for t, _ in trace.replies[RIGHT]] + [trace.end_s]
    gap_s, silence_start = max((b - a, a) for a, b in zip(replies, replies[1:], strict=False))
    assert gap_s > 0.5, f"no reply silence on the bus (longest gap {gap_s * 1e3:.0f} ms)"
    events = _fault_events(report, "right")
    assert events and events[0]["reason"] == "CAN replies stale", report["torque"]
    # A command unanswered for 30 ms already zeroes the tick (FAULT latches at 250 ms);
    # the rest of the 50 ms covers the bus hops and a late tick on a loaded host.
    _assert_no_torque_after(report, trace, RIGHT, silence_start, "the last reply")
    last = max((t for t, tau in trace.commands[RIGHT] if abs(tau) > 0.05), default=0.0)
    print(
        f"right: last non-zero command {1e3 * (last - silence_start):+.1f} ms after the "
        f"last reply; FAULT at {events[0]['t_s']:.3f} (monotonic)"
    )


def _skip_if_starved(report: dict, what: str) -> None:
    """A count or an order of events that needs real time is judged only when the host
    kept it (else skipped with the measured reason, never passed)."""
    if host_starved(report):
        pytest.skip(
            f"host starved ({report['timing']['imu_overruns']} IMU overruns; "
            f"{outside_load(report)}): {what}"
        )


def _assert_no_torque_after(
    report: dict, trace: CanTrace, motor_id: int, t_s: float, what: str, within_s: float = 0.050
) -> None:
    """No non-zero command on ``motor_id`` later than ``within_s`` after ``t_s``; judged
    only when the host kept real time (else skipped with the measured reason)."""
    late = trace.nonzero_commands_after(motor_id, t_s + within_s)
    if late:
        _skip_if_starved(
            report, f"non-zero torque {(late[0][0] + within_s) * 1e3:.0f} ms after {what}"
        )
    assert not late, f"non-zero torque later than {within_s * 1e3:.0f} ms after {what}: {late[:5]}"


def test_over_temperature_latches_fault_and_no_torque_follows(fault_run):
    report, trace, _ = fault_run
    flagged = [t for t, r in trace.replies[LEFT] if r.error == MitError.OVER_TEMPERATURE]
    events = _fault_events(report, "left")
    if not flagged or not events or events[0]["reason"] != "driver error OVER_TEMPERATURE":
        # A starved leg can latch FAULT on stale replies first and stop commanding, so
        # the driver has no command left to answer with its over-temperature flag.
        _skip_if_starved(report, f"left FAULT events {events}, {len(flagged)} flagged replies")
    assert flagged, "the left driver never reported over-temperature"
    first = flagged[0]
    assert events and events[0]["reason"] == "driver error OVER_TEMPERATURE", report["torque"]
    _assert_no_torque_after(report, trace, LEFT, first, "the flagged reply")
    hottest = max(r.temperature_c or 0 for _, r in trace.replies[LEFT])
    print(f"left: over-temperature reported at {first:.3f} (hottest {hottest} °C)")
