"""The torque loop's ticks move until each phase estimate arrives just before one
(services/torque/tick_alignment.py), on a simulated clock."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.clock import PacedLoop
from exolink.errors import ConfigError
from services.torque.tick_alignment import EstimateWait, TickAligner

PERIOD = 1e-3


def simulate(offset_s: float, transport: np.ndarray, aligner: TickAligner) -> list[float]:
    """Estimates sent every 2 ms, each reaching the loop ``transport`` later; the loop's
    ticks at ``offset_s`` + k·period, moved by what the aligner returns. The waits seen."""
    waits = []
    tick_phase = offset_s
    for k, delay in enumerate(transport):
        sent = 2 * PERIOD * k
        arrival = sent + delay
        # The first tick at or after the arrival (the loop drains at its tick).
        ticks_before = np.ceil((arrival - tick_phase) / PERIOD)
        tick = tick_phase + ticks_before * PERIOD
        wait = tick - sent
        waits.append(wait)
        tick_phase += aligner.observe(wait)
    return waits


@given(offset=st.floats(0.0, PERIOD), seed=st.integers(0, 2**16))
@settings(max_examples=40, deadline=None)
def test_any_starting_offset_settles_near_the_margin_with_about_a_tenth_late(offset, seed):
    rng = np.random.default_rng(seed)
    # 0.1 ms median, a long tail (a few per cent past 0.5 ms), like the stack's transport.
    transport = 1e-4 + rng.lognormal(np.log(5e-5), 1.0, 6000)
    aligner = TickAligner(PERIOD)
    waits = np.array(simulate(offset, transport, aligner))
    settled = waits[3000:]
    late = float(np.mean(settled >= PERIOD))
    assert 0.02 < late < 0.2
    assert float(np.median(settled)) < 0.45e-3  # unaligned, the median wait is ~0.6 ms
    assert aligner.min_margin_s <= aligner.margin_s < 0.5 * PERIOD
    # A wait of two periods or more (a transport past 1 ms) says nothing of the offset.
    assert 0.99 * len(transport) <= aligner.hits + aligner.misses <= len(transport)


def test_each_observation_moves_the_ticks_a_bounded_step_and_nonsense_not_at_all():
    aligner = TickAligner(PERIOD)
    for wait in np.linspace(0.0, 2 * PERIOD, 41)[:-1]:
        assert abs(aligner.observe(float(wait))) <= aligner.max_shift_s
    before = (aligner.hits, aligner.misses, aligner.margin_s)
    for wait in (-1e-3, 2 * PERIOD, 1.0, float("nan")):
        assert aligner.observe(wait) == 0.0
    assert (aligner.hits, aligner.misses, aligner.margin_s) == before


def test_a_tick_too_late_moves_earlier_and_a_miss_raises_the_margin():
    aligner = TickAligner(PERIOD, margin_s=0.3e-3)
    assert aligner.observe(0.7e-3) < 0  # taken 0.4 ms later than needed
    assert aligner.observe(0.1e-3) > 0  # a tick so soon after the send leaves no margin
    margin = aligner.margin_s
    assert aligner.observe(1.2e-3) != 0 and aligner.misses == 1
    assert aligner.margin_s == pytest.approx(margin + aligner.miss_step_s)


@pytest.mark.parametrize(
    "settings_",
    [
        dict(period_s=0.0),
        dict(period_s=1e-3, margin_s=0.6e-3),
        dict(period_s=1e-3, min_margin_s=0.0),
        dict(period_s=1e-3, margin_s=0.05e-3),
    ],
)
def test_impossible_settings_are_refused(settings_):
    with pytest.raises(ConfigError):
        TickAligner(**settings_)


def test_a_paced_loop_moves_its_later_deadlines_by_at_most_half_a_period():
    loop = PacedLoop(PERIOD)
    deadline = loop._next
    loop.shift(30e-6)
    loop.shift(-1.0)
    assert loop._next == pytest.approx(deadline + 30e-6 - 0.5 * PERIOD)


# --- EstimateWait ------------------------------------------------------------------


def _waiter(budget_us: int = 300) -> EstimateWait:
    return EstimateWait(
        estimate_period_ns=2_000_000, tick_period_ns=1_000_000, budget_ns=budget_us * 1000
    )


def test_nothing_is_waited_for_before_the_first_estimate_or_with_no_budget():
    assert _waiter().deadline_ns(5_000_000) is None
    idle = _waiter(0)
    idle.taken([1_000_000])
    assert idle.deadline_ns(3_000_000) is None


def test_a_tick_waits_only_for_an_estimate_due_within_its_window():
    waiter = _waiter()
    waiter.taken([10_000_000])  # the next one is expected at 12.0 ms
    assert waiter.deadline_ns(11_000_000) is None  # not due: 1 ms early
    assert waiter.deadline_ns(11_600_000) is None  # due only after the budget
    assert waiter.deadline_ns(11_800_000) == 12_100_000  # due within the budget
    assert waiter.deadline_ns(12_150_000) == 12_450_000  # due, a little late
    assert waiter.deadline_ns(13_100_000) is None  # over a tick late: stalled


def test_the_newest_stamp_moves_the_expectation_on():
    waiter = _waiter()
    waiter.taken([10_000_000, 10_000_400])
    waiter.taken([9_000_000])  # an older estimate taken late changes nothing
    assert waiter.last_stamp_ns == 10_000_400
    waiter.waited(120_000, caught=True)
    waiter.waited(300_000, caught=False)
    waiter.waited(-5, caught=False)
    assert (waiter.waits, waiter.caught, waiter.waited_ns) == (3, 1, 420_000)


def test_a_wait_longer_than_half_a_tick_is_refused():
    with pytest.raises(ConfigError, match="within half the tick period"):
        EstimateWait(2_000_000, 1_000_000, 600_000)
