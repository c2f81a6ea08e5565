"""The newest phase estimate, projected to the control tick's own time.

The torque loop runs at 1 kHz on estimates that arrive at the IMU rate (200 Hz) and a few ms late;
after the host deschedules the loop, the newest estimate it holds can be 20 ms old
(2 % of a stride at 1 m/s, up to 1 N·m of reference error on the profile's steep
flanks). Advancing the estimate by its age at the wearer's cadence keeps Eq. 13's
reference on the current instant of the gait. The cadence comes from successive
estimates' own sample times, so bus jitter does not enter it.
"""

from __future__ import annotations

from exolink.messages import GaitState, PhaseEstimate

# A walking stride lasts 0.4–5 s: cadence outside this is a reset or a glitch.
MIN_RATE_PCT_S = 20.0
MAX_RATE_PCT_S = 250.0


class PhaseExtrapolator:
    def __init__(self, max_horizon_s: float, smoothing: float = 0.05) -> None:
        self.max_horizon_s = max_horizon_s
        self._smoothing = smoothing
        self.rate_pct_s: float | None = None
        self._last: PhaseEstimate | None = None

    def observe(self, phase: PhaseEstimate) -> None:
        last = self._last
        if last is phase:
            return
        self._last = phase
        if last is None or phase.state != GaitState.WALKING or last.state != GaitState.WALKING:
            return
        dt = phase.sim_time_s - last.sim_time_s
        if dt <= 0.0:
            return
        rate = ((phase.phase_pct - last.phase_pct + 50.0) % 100.0 - 50.0) / dt
        if not MIN_RATE_PCT_S <= rate <= MAX_RATE_PCT_S:
            return
        if self.rate_pct_s is None:
            self.rate_pct_s = rate
        else:
            self.rate_pct_s += self._smoothing * (rate - self.rate_pct_s)

    def phase_at(self, phase: PhaseEstimate, age_s: float) -> float:
        """``phase`` advanced by ``age_s`` (clamped to the horizon), in [0, 100)."""
        if phase.state != GaitState.WALKING or self.rate_pct_s is None:
            return phase.phase_pct
        age = min(max(age_s, 0.0), self.max_horizon_s)
        advanced = (phase.phase_pct + self.rate_pct_s * age) % 100.0
        return 0.0 if advanced >= 100.0 else advanced
