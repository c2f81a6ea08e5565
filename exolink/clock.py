"""Clocks and a soft real-time loop.

Cores never read a clock: nodes pass time in. ``PacedLoop`` is the only place that
sleeps; it paces on ``time.monotonic`` against absolute deadlines so jitter does
not accumulate, and counts overruns instead of hiding them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    max_lateness_s: float = 0.0
    # When the worst lateness happened: monotonic clock, and wall clock to line it up
    # with the logs.
    max_lateness_at_s: float = 0.0
    max_lateness_wall_s: float = 0.0


class PacedLoop:
    """Yields tick times at a fixed period; call ``next_tick()`` once per iteration."""

    def __init__(self, period_s: float, *, spin_s: float = 0.0, catch_up: bool = False) -> None:
        if period_s <= 0:
            raise ValueError("period must be positive")
        self.period_s = period_s
        self._spin_s = spin_s
        # A sensor stream must keep its sample clock: late ticks are served at once
        # (catch_up). A control loop must act on fresh data: late ticks are skipped.
        self._catch_up = catch_up
        self._next = time.monotonic()
        self.started_s = self._next
        self.stats = LoopStats()

    def shift(self, delta_s: float) -> None:
        """Move every later deadline by ``delta_s`` (at most half a period per call), for
        a loop that aligns its ticks to a stream (services/torque/tick_alignment.py)."""
        limit = 0.5 * self.period_s
        self._next += min(max(delta_s, -limit), limit)

    def next_tick(self) -> float:
        """Wait for the next deadline and return the current monotonic time."""
        self._next += self.period_s
        now = time.monotonic()
        lateness = now - self._next
        if lateness > self.period_s:
            self.stats.overruns += 1
            if lateness > self.stats.max_lateness_s:
                self.stats.max_lateness_s = lateness
                self.stats.max_lateness_at_s = now
                self.stats.max_lateness_wall_s = time.time()
            if not self._catch_up:
                self._next = now
        else:
            remaining = self._next - now
            if remaining > self._spin_s:
                time.sleep(remaining - self._spin_s)
            while time.monotonic() < self._next:
                pass
        self.stats.ticks += 1
        return time.monotonic()
