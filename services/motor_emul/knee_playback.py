"""Plays the wearer's knee on the emulator's clock from the time-stamped truth stream.

Why: truth samples cross processes, so they arrive in bursts whenever the host
stalls (tens of ms on a shared VM). Applied on arrival, the knee would freeze and
then jump — with a stiff cuff (k_c ≈ 170 N·m/rad) a 20 ms freeze at 5 rad/s is a
17 N·m spike no real wearer produces. Instead the samples go through a jitter
buffer: the knee is interpolated at ``now − offset − delay`` on the *simulation*
clock of the samples, where ``offset`` maps the emulator's clock onto simulation
time (estimated from the least-delayed arrivals) and ``delay`` absorbs stalls.
Pure and clock-injected.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from exolink.errors import ConfigError


@dataclass(frozen=True, slots=True)
class KneeState:
    theta_rad: float
    theta_dot_rad_s: float


class KneePlayback:
    def __init__(
        self,
        delay_s: float = 0.040,
        horizon_s: float = 1.0,
        max_extrapolation_s: float = 0.1,
        offset_drift_s_per_s: float = 0.002,
        extrapolation_decay_s: float = 0.020,
    ) -> None:
        if delay_s < 0 or horizon_s <= delay_s or max_extrapolation_s < 0:
            raise ConfigError("need 0 <= delay_s < horizon_s and max_extrapolation_s >= 0")
        self.delay_s = delay_s
        self.horizon_s = horizon_s
        self.max_extrapolation_s = max_extrapolation_s
        # Past the newest sample the knee coasts to a stop with this time constant, so
        # it moves at most θ̇·decay (0.16 rad at 8 rad/s) however long the stream
        # stalls: straight-line extrapolation at swing velocity for 100 ms swept the
        # knee 0.8 rad, past full extension.
        self.extrapolation_decay_s = extrapolation_decay_s
        # The offset estimate may creep up this fast, so a source that runs slightly
        # slower than real time is followed instead of starving the buffer.
        self.offset_drift_s_per_s = offset_drift_s_per_s
        self._sim_t: deque[float] = deque()
        self._theta: deque[float] = deque()
        self._theta_dot: deque[float] = deque()
        self._offset: float | None = None
        self._offset_updated_s = 0.0
        self.underflows = 0
        self.rejected = 0

    @property
    def offset_s(self) -> float | None:
        return self._offset

    def push(
        self, arrival_s: float, sim_t_s: float, theta_rad: float, theta_dot_rad_s: float
    ) -> None:
        """Add one truth sample that arrived at ``arrival_s`` (emulator clock)."""
        if not all(math.isfinite(v) for v in (arrival_s, sim_t_s, theta_rad, theta_dot_rad_s)):
            self.rejected += 1
            return
        if self._sim_t and sim_t_s <= self._sim_t[-1]:
            self.rejected += 1  # out of order or duplicate: the stream is ordered
            return
        candidate = arrival_s - sim_t_s
        if self._offset is None:
            self._offset = candidate
        else:
            crept = self._offset + self.offset_drift_s_per_s * max(
                0.0, arrival_s - self._offset_updated_s
            )
            self._offset = min(crept, candidate)
        self._offset_updated_s = arrival_s
        self._sim_t.append(sim_t_s)
        self._theta.append(theta_rad)
        self._theta_dot.append(theta_dot_rad_s)
        while self._sim_t and self._sim_t[0] < sim_t_s - self.horizon_s:
            self._sim_t.popleft()
            self._theta.popleft()
            self._theta_dot.popleft()

    def push_many(
        self,
        arrival_s: Sequence[float],
        sim_t_s: Sequence[float],
        theta_rad: Sequence[float],
        theta_dot_rad_s: Sequence[float],
    ) -> None:
        """``push`` for each sample in order (the same checks and state), for a batch."""
        times, thetas, theta_dots = self._sim_t, self._theta, self._theta_dot
        offset, updated = self._offset, self._offset_updated_s
        drift = self.offset_drift_s_per_s
        isfinite = math.isfinite
        for arrival, sim_t, theta, theta_dot in zip(
            arrival_s, sim_t_s, theta_rad, theta_dot_rad_s, strict=True
        ):
            if not (
                isfinite(arrival) and isfinite(sim_t) and isfinite(theta) and isfinite(theta_dot)
            ):
                self.rejected += 1
                continue
            if times and sim_t <= times[-1]:
                self.rejected += 1  # out of order or duplicate: the stream is ordered
                continue
            candidate = arrival - sim_t
            if offset is None:
                offset = candidate
            else:
                crept = offset + drift * max(0.0, arrival - updated)
                offset = min(crept, candidate)
            updated = arrival
            times.append(sim_t)
            thetas.append(theta)
            theta_dots.append(theta_dot)
        self._offset, self._offset_updated_s = offset, updated
        if times:
            oldest = times[-1] - self.horizon_s
            while times and times[0] < oldest:
                times.popleft()
                thetas.popleft()
                theta_dots.popleft()

    def at(self, now_s: float) -> KneeState | None:
        """The knee at emulator time ``now_s`` (None before the first sample)."""
        if self._offset is None or not self._sim_t:
            return None
        target = now_s - self._offset - self.delay_s
        times = self._sim_t
        if target <= times[0]:
            return KneeState(self._theta[0], self._theta_dot[0])
        if target >= times[-1]:
            self.underflows += 1
            ahead = min(target - times[-1], self.max_extrapolation_s)
            tau = self.extrapolation_decay_s
            if tau <= 0:
                return KneeState(self._theta[-1] + self._theta_dot[-1] * ahead, self._theta_dot[-1])
            fading = math.exp(-ahead / tau)
            return KneeState(
                self._theta[-1] + self._theta_dot[-1] * tau * (1.0 - fading),
                self._theta_dot[-1] * fading,
            )
        i = bisect.bisect_right(times, target)
        t0, t1 = times[i - 1], times[i]
        w = (target - t0) / (t1 - t0)
        theta = self._theta[i - 1] + w * (self._theta[i] - self._theta[i - 1])
        theta_dot = self._theta_dot[i - 1] + w * (self._theta_dot[i] - self._theta_dot[i - 1])
        return KneeState(theta, theta_dot)
