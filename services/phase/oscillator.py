"""Phase-oscillator gait-phase estimator: the paper's non-learning baseline (§4.3.2).

The thigh's phase portrait (angle against angular velocity, each shifted and
scaled to roughly [-1, 1]) traces one loop per stride; the polar angle of the
current point is a continuous phase variable (Quintero et al.; De La Fuente et al.
2020, "A robust phase oscillator design for wearable robotic systems").

* **Normalisation** is adaptive: per-stride exponential trackers of the thigh
  angle and velocity extremes give the centre and half-range of each axis.
* **Heel-strike alignment**: the portrait angle is 0 where the thigh peaks (most
  flexed, late swing). ``peak_flexion_phase_pct`` says which gait phase that is, so
  that 0 % lands on heel strike.
* **Stops**: when the (posture-independent) portrait radius collapses the
  estimator reports ``standing`` and holds the last phase. It reacts with a few
  hundred ms of delay by design; it is the baseline the learned estimators beat.

Pure and clock-injected: time comes in as ``t_s`` and nothing here reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from exolink.errors import ConfigError, ExoError

_TWO_PI = 2.0 * math.pi


class InvalidPhaseOutputError(ExoError, ValueError):
    """A :class:`PhaseOutput` was built with an out-of-range or non-finite field."""


@dataclass(frozen=True)
class PhaseOutput:
    """One estimate.

    ``phase_pct`` is in [0, 100); while ``standing`` it is the held last walking
    phase (the true phase is undefined then). ``confidence`` in [0, 1] is trust in
    ``phase_pct``: 0 while standing, before adaptation, or for a rejected sample.
    """

    phase_pct: float
    standing: bool
    confidence: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.phase_pct) and 0.0 <= self.phase_pct < 100.0):
            raise InvalidPhaseOutputError(f"phase_pct must be in [0, 100), got {self.phase_pct!r}")
        if not (math.isfinite(self.confidence) and 0.0 <= self.confidence <= 1.0):
            raise InvalidPhaseOutputError(f"confidence must be in [0, 1], got {self.confidence!r}")


@dataclass(frozen=True)
class OscillatorParams:
    """Tuning of :class:`PhaseOscillator`. Defaults suit normal walking."""

    # Gait phase [%] at portrait angle 0 (thigh most flexed, late swing: 87–100 % in
    # the gait-real data). The default is the circular mean, over the six gait-real
    # legs, of the offset that removes the estimator's mean phase bias (per leg
    # 92.8–98.8 %, mean 95.6 %). Real thigh loops are not circles, so this differs
    # from the median sample of peak flexion (86.6–98.3 %, one leg at 1.4 %).
    peak_flexion_phase_pct: float = 95.5
    # Weight of the newest stride in the extreme trackers (1 = last stride only).
    tracker_weight: float = 0.5
    # Starting extremes before any stride has been seen: a typical adult thigh.
    initial_angle_min_rad: float = math.radians(-20.0)
    initial_angle_max_rad: float = math.radians(30.0)
    initial_velocity_min_rad_s: float = -2.5
    initial_velocity_max_rad_s: float = 3.5
    # Floors on the half-ranges so sensor noise while standing is never blown up
    # into a full-size portrait.
    min_angle_half_range_rad: float = math.radians(5.0)
    min_velocity_half_range_rad_s: float = 0.5
    # Stop detector: smoothed radius below stop_radius -> standing; above
    # resume_radius -> walking again (hysteresis avoids chatter).
    stop_radius: float = 0.3
    resume_radius: float = 0.5
    radius_time_constant_s: float = 0.15
    # The stop radius uses the angle minus its slow mean, so a wearer who stops with
    # the leg forward (or in crouch) still reads as "no motion".
    posture_time_constant_s: float = 1.0
    # Loops shorter than this are noise, not strides; windows longer than max are
    # used to re-centre the trackers even if no loop closed (bad initial centre).
    min_stride_s: float = 0.3
    max_stride_s: float = 3.0
    # Plausibility gate: anything beyond is a corrupt sample, not a thigh.
    max_abs_angle_rad: float = math.pi
    max_abs_velocity_rad_s: float = 50.0

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not math.isfinite(value):
                raise ConfigError(f"{name} must be finite, got {value!r}")
        if not 0.0 <= self.peak_flexion_phase_pct < 100.0:
            raise ConfigError("peak_flexion_phase_pct must be in [0, 100)")
        if not 0.0 < self.tracker_weight <= 1.0:
            raise ConfigError("tracker_weight must be in (0, 1]")
        if not self.initial_angle_min_rad < self.initial_angle_max_rad:
            raise ConfigError("initial_angle_min_rad must be < initial_angle_max_rad")
        if not self.initial_velocity_min_rad_s < self.initial_velocity_max_rad_s:
            raise ConfigError("initial_velocity_min_rad_s must be < initial_velocity_max_rad_s")
        if not 0.0 < self.stop_radius < self.resume_radius:
            raise ConfigError("need 0 < stop_radius < resume_radius")
        if not 0.0 < self.min_stride_s < self.max_stride_s:
            raise ConfigError("need 0 < min_stride_s < max_stride_s")
        for name in (
            "min_angle_half_range_rad",
            "min_velocity_half_range_rad_s",
            "radius_time_constant_s",
            "posture_time_constant_s",
            "max_abs_angle_rad",
            "max_abs_velocity_rad_s",
        ):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"{name} must be > 0")


@dataclass
class _Extremes:
    lo: float
    hi: float

    def centre(self) -> float:
        return 0.5 * (self.hi + self.lo)

    def half_range(self, floor: float) -> float:
        return max(0.5 * (self.hi - self.lo), floor)


class PhaseOscillator:
    """Thigh phase-portrait gait-phase estimator. Feed every sample to :meth:`update`."""

    def __init__(self, params: OscillatorParams | None = None) -> None:
        self.params = params if params is not None else OscillatorParams()
        self.reset()

    def reset(self) -> None:
        p = self.params
        self._angle = _Extremes(p.initial_angle_min_rad, p.initial_angle_max_rad)
        self._velocity = _Extremes(p.initial_velocity_min_rad_s, p.initial_velocity_max_rad_s)
        self._last_t: float | None = None
        self._posture_rad = 0.0
        self._radius = 0.0
        self._standing = True
        self._phase_pct = 0.0
        self._portrait_u: float | None = None  # portrait angle as a fraction of a turn
        self._armed = False  # the loop has passed half-way since the last wrap
        self._strides = 0
        self._start_window(0.0, from_wrap=False)

    @property
    def strides_seen(self) -> int:
        """Complete strides used to adapt the normalisation so far."""
        return self._strides

    def _start_window(self, t_s: float, *, from_wrap: bool) -> None:
        self._win_start_t = t_s
        self._win_from_wrap = from_wrap
        self._win_angle = _Extremes(math.inf, -math.inf)
        self._win_velocity = _Extremes(math.inf, -math.inf)

    def _adapt(self) -> None:
        """Move the trackers toward the extremes of the window just closed."""
        w = self.params.tracker_weight
        for tracker, window in (
            (self._angle, self._win_angle),
            (self._velocity, self._win_velocity),
        ):
            if window.lo <= window.hi:  # the window saw at least one sample
                tracker.lo += w * (window.lo - tracker.lo)
                tracker.hi += w * (window.hi - tracker.hi)

    def _held(self) -> PhaseOutput:
        return PhaseOutput(self._phase_pct, self._standing, 0.0)

    def update(
        self, t_s: float, thigh_angle_rad: float, thigh_velocity_rad_s: float
    ) -> PhaseOutput:
        """Fold in one sample (time [s], thigh pitch [rad], its rate [rad/s]).

        A non-finite or implausible sample, or time going backwards, is rejected:
        the state is untouched and the held output comes back with confidence 0.
        """
        p = self.params
        values = (t_s, thigh_angle_rad, thigh_velocity_rad_s)
        if (
            not all(math.isfinite(v) for v in values)
            or abs(thigh_angle_rad) > p.max_abs_angle_rad
            or abs(thigh_velocity_rad_s) > p.max_abs_velocity_rad_s
            or (self._last_t is not None and t_s < self._last_t)
        ):
            return self._held()

        if self._last_t is None:
            self._posture_rad = thigh_angle_rad
            self._start_window(t_s, from_wrap=False)
            dt_s = 0.0
        else:
            dt_s = t_s - self._last_t
        self._last_t = t_s

        angle_half = self._angle.half_range(p.min_angle_half_range_rad)
        velocity_half = self._velocity.half_range(p.min_velocity_half_range_rad_s)
        x = (thigh_angle_rad - self._angle.centre()) / angle_half
        v = (thigh_velocity_rad_s - self._velocity.centre()) / velocity_half

        # Stop detector on a posture-independent radius.
        self._posture_rad += (1.0 - math.exp(-dt_s / p.posture_time_constant_s)) * (
            thigh_angle_rad - self._posture_rad
        )
        motion = math.hypot((thigh_angle_rad - self._posture_rad) / angle_half, v)
        self._radius += (1.0 - math.exp(-dt_s / p.radius_time_constant_s)) * (motion - self._radius)

        if self._standing:
            if self._radius > p.resume_radius:
                self._standing = False
                # A partial stride around the stop would mis-train the trackers.
                self._portrait_u = None
                self._armed = False
                self._start_window(t_s, from_wrap=False)
            else:
                return self._held()
        elif self._radius < p.stop_radius:
            self._standing = True
            return self._held()

        # Walking. Portrait angle, increasing with gait progression: with
        # θ = c + A·cos(α) the velocity is -A·α'·sin(α), so α = atan2(-v, x).
        u = (math.atan2(-v, x) / _TWO_PI) % 1.0
        if u >= 1.0:  # float rounding of a tiny negative angle
            u = 0.0

        self._win_angle.lo = min(self._win_angle.lo, thigh_angle_rad)
        self._win_angle.hi = max(self._win_angle.hi, thigh_angle_rad)
        self._win_velocity.lo = min(self._win_velocity.lo, thigh_velocity_rad_s)
        self._win_velocity.hi = max(self._win_velocity.hi, thigh_velocity_rad_s)

        window_s = t_s - self._win_start_t
        if 0.4 <= u <= 0.6:
            self._armed = True
        wrapped = self._portrait_u is not None and self._portrait_u > 0.75 and u < 0.25
        if wrapped and self._armed and window_s >= p.min_stride_s:
            if self._win_from_wrap and window_s <= p.max_stride_s:
                self._adapt()
                self._strides += 1
            self._armed = False
            self._start_window(t_s, from_wrap=True)
        elif window_s > p.max_stride_s:
            # No loop closed for a long time while moving: the centre estimate is
            # probably outside the loop. Re-centre on what the thigh actually did.
            self._adapt()
            self._start_window(t_s, from_wrap=False)
        self._portrait_u = u

        self._phase_pct = (p.peak_flexion_phase_pct + 100.0 * u) % 100.0
        if self._phase_pct >= 100.0:
            self._phase_pct = 0.0
        span = p.resume_radius - p.stop_radius
        confidence = min(max((self._radius - p.stop_radius) / span, 0.0), 1.0)
        if self._strides < 2:
            confidence *= 0.5
        return PhaseOutput(self._phase_pct, False, confidence)
