"""Places the torque loop's ticks just after the phase estimates arrive (pure).

Why: the loop takes the phase in at its tick. Its 1 kHz ticks and the IMU frames (200 Hz)
run on independent schedules, so an estimate waits for the next tick anywhere between
0 and a whole period: half a millisecond of IMU→CAN latency on average, for nothing.
Both schedules are paced on one monotonic clock, so their offset stays put once set: the
loop moves its own deadlines a few µs at a time until each estimate is published a
margin before a tick.

What is observed, for each new estimate the loop takes: its wait, from the phase
service's send stamp to the tick that took it. Below one period it was taken by the
first tick after it was sent (wait = that tick's offset); at a period or more it
arrived after that tick, a miss. The offset is steered to the margin, and the margin
adapts to the transport's tail: up a step at each miss, down a little at each hit, so
about ``hit_step_s / (hit_step_s + miss_step_s)`` of the estimates miss (10 % by
default) and pay one period more.

Why 10 %: the transport from the phase service to the torque loop has a long tail, and
aiming at far fewer misses pushes the margin towards half a period, which gives the
median estimate back the wait it had unaligned (docs/performance.md, change 24, has
the measurements).
"""

from __future__ import annotations

from dataclasses import dataclass

from exolink.errors import ConfigError


@dataclass
class TickAligner:
    period_s: float
    margin_s: float = 0.3e-3
    min_margin_s: float = 0.1e-3
    gain: float = 0.1
    max_shift_s: float = 20e-6
    miss_step_s: float = 20e-6
    hit_step_s: float = 2.2e-6

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ConfigError(f"tick period must be > 0, got {self.period_s}")
        if not 0 < self.min_margin_s <= self.margin_s <= 0.5 * self.period_s:
            raise ConfigError(
                f"need 0 < min margin {self.min_margin_s} <= margin {self.margin_s} <= half "
                f"the period {0.5 * self.period_s}"
            )
        self.misses = 0
        self.hits = 0
        self.shifted_s = 0.0

    def observe(self, wait_s: float) -> float:
        """One estimate's wait (send stamp to the tick that took it, s); returns how far
        to move the loop's later deadlines (negative: earlier)."""
        period = self.period_s
        if not 0.0 <= wait_s < 2.0 * period:
            return 0.0  # a stalled loop or stamp, not the steady offset: no information
        if wait_s >= period:
            self.misses += 1
            self.margin_s = min(self.margin_s + self.miss_step_s, 0.5 * period)
        else:
            self.hits += 1
            self.margin_s = max(self.margin_s - self.hit_step_s, self.min_margin_s)
        offset = wait_s % period
        error = offset - self.margin_s
        # The offset is circular: an error past half a period is the other way round.
        if error >= 0.5 * period:
            error -= period
        elif error < -0.5 * period:
            error += period
        shift = min(max(-self.gain * error, -self.max_shift_s), self.max_shift_s)
        self.shifted_s += shift
        return shift


@dataclass
class EstimateWait:
    """Whether a tick waits, briefly, for an estimate that is due (pure).

    Why: the aligned tick still misses about 10 % of the estimates (the transport's
    tail), and each miss waits for the next tick, a whole period: that tail is the
    chain's IMU→CAN p99. A tick whose estimate is due but not yet in waits up to
    ``budget_ns`` for it instead, so a late estimate costs its lateness, not a period.
    Only then: an estimate is due when the last one taken plus the IMU period falls
    within the tick's window; one overdue by more than a tick means the stream has
    stalled or stopped, and nothing is waited for.
    """

    estimate_period_ns: int
    tick_period_ns: int
    budget_ns: int

    def __post_init__(self) -> None:
        if self.estimate_period_ns <= 0 or self.tick_period_ns <= 0:
            raise ConfigError("estimate and tick periods must be > 0")
        if not 0 <= self.budget_ns <= self.tick_period_ns // 2:
            raise ConfigError(
                f"an estimate wait of {self.budget_ns} ns must be within half "
                f"the tick period ({self.tick_period_ns // 2} ns)"
            )
        self.last_stamp_ns: int | None = None
        self.waits = 0
        self.caught = 0
        self.waited_ns = 0

    def taken(self, stamps_ns: list[int]) -> None:
        if stamps_ns:
            newest = max(stamps_ns)
            if self.last_stamp_ns is None or newest > self.last_stamp_ns:
                self.last_stamp_ns = newest

    def deadline_ns(self, tick_ns: int) -> int | None:
        """Until when this tick waits (same clock as the stamps), or None: it does not."""
        if self.budget_ns == 0 or self.last_stamp_ns is None:
            return None
        expected = self.last_stamp_ns + self.estimate_period_ns
        if not tick_ns - self.tick_period_ns <= expected <= tick_ns + self.budget_ns:
            return None
        return tick_ns + self.budget_ns

    def waited(self, waited_ns: int, caught: bool) -> None:
        self.waits += 1
        self.waited_ns += max(0, waited_ns)
        if caught:
            self.caught += 1
