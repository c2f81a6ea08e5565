"""A leg that keeps its phase when its shank IMU is lost (pure: time comes with frames).

Two estimators run side by side on every frame: the configured one over thigh + shank
(the primary) and a thigh-only network (the fallback), so the fallback's memory is warm
at the moment it is needed. A :class:`SensorWatch` per IMU says which readings are
usable (services/phase/sensor_watch.py). Per frame:

- **thigh + shank usable**, primary in charge: the primary's estimate, source
  THIGH_SHANK.
- **shank lost**: the fallback's estimate from this very frame on (source THIGH). The
  primary is restarted, since its memory holds the lost sensor's last readings.
- **shank back**: the fresh primary runs beside the fallback and takes over again after
  ``return_strides`` of its own heel strikes with the shank usable all along (a
  connector that flickers keeps the leg on the thigh), at the first moment the two
  estimates agree to within ``agree_pct``.
- **thigh lost**: nothing can estimate this leg; the last phase is held with confidence
  0 (source NONE), so the torque service fades assistance out, as for any lost phase.
  Both estimators restart, and whichever the sensors then allow takes over.

Only the estimator in charge runs before the estimate leaves; the other sees the frame
in :meth:`catch_up`, which the phase service calls once both legs' estimates are out
(so the second network costs no latency). A window network (the CNN) costs next to
nothing while it stands by: its features and window are kept, the network is evaluated
only from the frame it takes over, its phase rate and stop state taken from the
primary's.

At a switch the two estimators disagree by a few percent of a stride; the reported phase
starts where the old source left it and the difference decays with ``blend_s``, so the
torque reference does not step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from exolink.messages import PhaseSource
from services.phase.oscillator import PhaseOutput
from services.phase.sensor_watch import Reading, SensorWatch, WatchParams

EstimatorFactory = Callable[[], object]


@dataclass(frozen=True)
class FallbackParams:
    return_strides: int = 3
    agree_pct: float = 1.0
    blend_s: float = 0.2
    watch: WatchParams = field(default_factory=WatchParams)

    def __post_init__(self) -> None:
        if self.return_strides < 1:
            raise ValueError(f"return_strides must be >= 1, got {self.return_strides}")
        if not (math.isfinite(self.blend_s) and self.blend_s >= 0):
            raise ValueError(f"blend_s must be finite and >= 0, got {self.blend_s}")


@dataclass(frozen=True)
class SourceSwitch:
    t_s: float
    source: PhaseSource
    reason: str


def _wrapped(d: float) -> float:
    return (d + 50.0) % 100.0 - 50.0


class SensorFallbackEstimator:
    """A leg estimator over thigh + shank that falls back to the thigh alone."""

    required_segments: tuple[str, ...] = ("thigh", "shank")
    # The phase service hands over whatever readings a frame has, missing ones absent.
    accepts_partial_frames = True

    def __init__(
        self,
        make_primary: EstimatorFactory,
        make_fallback: EstimatorFactory,
        params: FallbackParams | None = None,
    ) -> None:
        self.params = params or FallbackParams()
        self._make_primary = make_primary
        self._make_fallback = make_fallback
        self.primary = make_primary()
        self.fallback = make_fallback()
        if tuple(self.fallback.required_segments) != ("thigh",):  # type: ignore[attr-defined]
            raise ValueError("the fallback estimator must need the thigh IMU alone")
        self.watch = {s: SensorWatch(self.params.watch) for s in self.required_segments}
        self.source = PhaseSource.THIGH_SHANK
        self.switches: list[SourceSwitch] = []
        self._primary_dirty = False  # fed since its last restart
        self._fallback_dirty = False
        self._primary_wraps = 0
        self._primary_phase: float | None = None
        self._last: PhaseOutput | None = None
        self._offset = 0.0
        self._offset_t = 0.0
        self._old_now: float | None = None
        self._last_t = 0.0
        self._rate_pct_s = 100.0
        # The frame the estimator not in charge still has to see: (t, thigh, shank or
        # None for the fallback's turn).
        self._deferred: tuple[float, Reading | None, Reading | None] | None = None
        # The last frame each estimator saw, and what it made of it.
        self._primary_seen: tuple[float, PhaseOutput | None] = (math.nan, None)
        self._fallback_seen: tuple[float, PhaseOutput | None] = (math.inf, None)
        self._standby()

    @property
    def current_source(self) -> PhaseSource:
        return self.source

    def update(
        self, t_s: float, segment: str, gyro: Sequence[float], accel: Sequence[float]
    ) -> PhaseOutput | None:
        raise TypeError("SensorFallbackEstimator takes whole frames (update_frame)")

    def update_frame(self, t_s: float, readings: dict[str, Reading]) -> PhaseOutput | None:
        self.catch_up()
        thigh = readings.get("thigh")
        shank = readings.get("shank")
        thigh_ok = self.watch["thigh"].observe(t_s, thigh)
        shank_ok = self.watch["shank"].observe(t_s, shank)
        if not thigh_ok:
            self._restart_fallback()
        if not (thigh_ok and shank_ok):
            self._restart_primary()
        before = self.source
        self._choose(t_s, thigh_ok, shank_ok)
        if self.source is PhaseSource.NONE:
            held = self._last.phase_pct if self._last is not None else 0.0
            standing = self._last.standing if self._last is not None else True
            self._last = PhaseOutput(held, standing, 0.0)
            self._last_t = t_s
            return self._last
        if self.source is PhaseSource.THIGH_SHANK:
            out = self._feed_primary(t_s, thigh, shank)
            self._deferred = (t_s, thigh, None)
        else:
            out = self._feed_fallback(t_s, thigh)
            self._deferred = (t_s, thigh, shank) if shank_ok else None
        if self.source is not before:
            self._old_now = self._phase_now(t_s)
            self._offset = math.nan
        if out is None:
            return None
        return self._blended(t_s, out)

    def catch_up(self) -> None:
        """Feed the last frame to the estimator not in charge. The phase service calls
        this after both legs' estimates have left, so the second network adds no latency;
        otherwise the next frame does it first."""
        job, self._deferred = self._deferred, None
        if job is None:
            return
        t_s, thigh, shank = job
        if shank is None:
            self._feed_fallback(t_s, thigh)
        else:
            self._feed_primary(t_s, thigh, shank)

    def _feed_fallback(self, t_s: float, thigh: Reading | None) -> PhaseOutput | None:
        self._fallback_dirty = True
        out = self.fallback.update_frame(t_s, {"thigh": thigh})  # type: ignore[attr-defined]
        self._fallback_seen = (t_s, out)
        return out

    def _feed_primary(
        self, t_s: float, thigh: Reading | None, shank: Reading | None
    ) -> PhaseOutput | None:
        self._primary_dirty = True
        out = self.primary.update_frame(t_s, {"thigh": thigh, "shank": shank})  # type: ignore[attr-defined]
        self._primary_seen = (t_s, out)
        if out is not None and not out.standing:
            if self._primary_phase is not None and out.phase_pct < self._primary_phase - 50.0:
                self._primary_wraps += 1
            self._primary_phase = out.phase_pct
        return out

    def _restart_primary(self) -> None:
        if self._primary_dirty:
            self.primary = self._make_primary()
            self._primary_dirty = False
        self._primary_wraps = 0
        self._primary_phase = None

    def _restart_fallback(self) -> None:
        if self._fallback_dirty:
            self.fallback = self._make_fallback()
            self._fallback_dirty = False
            self._standby()

    def _choose(self, t_s: float, thigh_ok: bool, shank_ok: bool) -> None:
        if not thigh_ok:
            if self.source is not PhaseSource.NONE:
                self._switch(t_s, PhaseSource.NONE, f"thigh {self._fault('thigh')}")
            return
        if self.source is PhaseSource.NONE:
            # Both restarted: the sensors now usable decide (each warms up from standing).
            new = PhaseSource.THIGH_SHANK if shank_ok else PhaseSource.THIGH
            self._switch(t_s, new, "thigh back")
        elif self.source is PhaseSource.THIGH_SHANK and not shank_ok:
            self._switch(t_s, PhaseSource.THIGH, f"shank {self._fault('shank')}")
        elif (
            self.source is PhaseSource.THIGH
            and shank_ok
            and self._primary_wraps >= self.params.return_strides
            and self._agree()
        ):
            self._switch(
                t_s, PhaseSource.THIGH_SHANK, f"shank back for {self._primary_wraps} strides"
            )

    def _agree(self) -> bool:
        """The way back is chosen: at a moment the two estimates of one frame (the last)
        agree, the switch moves the phase by less than ``agree_pct`` (a loss gives no
        such choice)."""
        (t_p, primary), (t_f, fallback) = self._primary_seen, self._fallback_seen
        if t_p != t_f or primary is None or fallback is None:
            return False
        if primary.standing or fallback.standing:
            return False
        reported = fallback.phase_pct + self._offset_at(t_f)
        return abs(_wrapped(primary.phase_pct - reported)) <= self.params.agree_pct

    def _fault(self, segment: str) -> str:
        fault = self.watch[segment].fault
        return "lost" if fault is None else fault.value

    def _switch(self, t_s: float, source: PhaseSource, reason: str) -> None:
        self.switches.append(SourceSwitch(t_s, source, reason))
        self.source = source
        self._standby()

    def _standby(self) -> None:
        """A window network (the CNN) stands by while the primary is in charge: it keeps
        its window filled from every frame but is evaluated only once it takes over."""
        fallback = self.fallback
        if not getattr(fallback, "can_idle", False):
            return
        if self.source is PhaseSource.THIGH_SHANK:
            fallback.idle()  # type: ignore[attr-defined]
        else:
            standing = self._last.standing if self._last is not None else True
            fallback.wake(self._rate_pct_s, standing)  # type: ignore[attr-defined]

    def _offset_at(self, t_s: float) -> float:
        if not self._offset or math.isnan(self._offset) or self.params.blend_s <= 0:
            return 0.0
        return self._offset * math.exp(-(t_s - self._offset_t) / self.params.blend_s)

    def _phase_now(self, t_s: float) -> float | None:
        """Where the source that reported until now would stand at this frame: its last
        estimate carried on at its stride rate (it has not run on this frame: a lost
        shank leaves the primary nothing to estimate from, and on the way back the
        fallback's turn comes after the estimate has left)."""
        last = self._last
        if last is None or last.standing:
            return None
        return last.phase_pct + self._rate_pct_s * (t_s - self._last_t)

    def _blended(self, t_s: float, out: PhaseOutput) -> PhaseOutput:
        if math.isnan(self._offset):  # the first estimate of a new source
            old = self._old_now
            self._offset = 0.0 if old is None or out.standing else _wrapped(old - out.phase_pct)
            self._offset_t = t_s
        offset = self._offset_at(t_s)
        if abs(offset) < 1e-3:
            self._offset = 0.0
        elif offset:
            phase = (out.phase_pct + offset) % 100.0
            out = PhaseOutput(0.0 if phase >= 100.0 else phase, out.standing, out.confidence)
        self._last = out
        self._last_t = t_s
        in_charge = self.primary if self.source is PhaseSource.THIGH_SHANK else self.fallback
        self._rate_pct_s = getattr(in_charge, "rate_pct_s", 100.0)
        return out
