"""The step-by-step plan of a synthetic walk: step clock, walking envelope, speed, stops.

A walk is a sequence of *segments*. Every segment except a stand is one **step**: the step
clock ``s`` rises by exactly 1 from one heel strike to the next heel strike of the other leg.
Left heel strikes are at even ``s``, right ones at odd ``s``; the left leg's phase in cycles is
``s/2`` and the right leg's ``(s − 1)/2``, so the legs run half a cycle apart. Segment kinds:

- ``WALK``: envelope E = 1.
- ``STOP``: E falls 1 → 0 (quintic) over ``min(0.5 s, nominal step)``: the last step.
- ``STAND``: E = 0, the clock is frozen.
- ``START``: E rises 0 → 1 over one nominal step: the first step after standing.

Within a step of duration T the clock rate is ``ds/dt = r0 + (r1 − r0)·S3(u) + k·u²(1−u)²``
with ``u = (t − t0)/T`` and S3 the cubic smoothstep; ``k = 30·(1/T − (r0 + r1)/2)`` makes the
step integrate to exactly one. ``r0`` is the previous step's end rate and d²s/dt² = 0 at
every boundary, so the clock is C² although every step has its own seeded duration: joint
angular accelerations, and hence the synthetic accelerometer, stay continuous.

Speed commands ramp the gait speed ``v`` with a 1-s quintic; overlapping ramps superpose, so
``v`` stays twice differentiable. A command to speed 0 is a stop without a planned restart.

Stop semantics (documented contract, see docs/frames.md):

- A stop takes effect at the first heel strike at or after its command time (of either leg;
  call that leg A). Leg A's heel strike there is its last: from it, leg A is *standing*.
  The following step is a STOP step, after which the other leg (B) heel-strikes with E = 0
  and is standing from then. Both legs are motionless for ``duration_s``; then a START step
  follows, ending in the first heel strike of leg A after the restart, which is where leg A
  walks again; leg B walks again at its first heel strike one step later.
- Ground-truth phase is defined only on *walking strides*: a stride of a leg (two steps from
  one of its heel strikes to the next) is walking when its first step is a WALK and its
  second a WALK or the final STOP. Elsewhere phase is NaN and ``walking`` is False.
- Stop commands that arrive while the walker is already stopping or standing are merged
  into that stop (the stand lasts until the later of the end times); those arriving during a
  START step take effect at the heel strike that ends it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np

from exolink.errors import ConfigError, ExoError
from gaitsim.gait_model import (
    PATTERNS,
    SPEED_RANGE_MPS,
    GaitParams,
    Jet,
    Num,
    smoothstep5,
    stride_frequency_hz,
)

SPEED_RAMP_S = 1.0  # duration of a speed change
STOP_DECEL_MAX_S = 0.5  # the envelope reaches standing at most this long after the last HS
STRIDE_NOISE_CLIP = 3.0  # seeded step-time deviations are clipped at ±3σ
AMPLITUDE_RANGE = (0.8, 1.2)  # clip for the per-step amplitude factor


class SegmentKind(IntEnum):
    WALK = 0
    START = 1
    STOP = 2
    STAND = 3


@dataclass(frozen=True, slots=True)
class GaitCommand:
    """A scenario event: change speed, or stop for ``duration_s`` and resume."""

    t_s: float
    action: Literal["speed", "stop"]
    value: float | None = None
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.t_s, int | float) and math.isfinite(self.t_s) and self.t_s >= 0):
            raise ConfigError(f"command time must be finite and >= 0, got {self.t_s!r}")
        if self.action == "speed":
            if self.value is None or self.duration_s is not None:
                raise ConfigError("a speed command needs value (m/s) and no duration_s")
            lo, hi = SPEED_RANGE_MPS
            if not (math.isfinite(self.value) and lo <= self.value <= hi):
                raise ConfigError(f"speed {self.value} outside [{lo}, {hi}] m/s")
        elif self.action == "stop":
            if self.value is not None or self.duration_s is None:
                raise ConfigError("a stop command needs duration_s and no value")
            if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= 600):
                raise ConfigError(f"stop duration must be in (0, 600] s, got {self.duration_s}")
        else:
            raise ConfigError(f"unknown command action {self.action!r}; use 'speed' or 'stop'")


@dataclass(frozen=True, slots=True)
class Segment:
    """One step (or a stand). ``duration`` is ``math.inf`` for a stand that never ends."""

    kind: SegmentKind
    t0: float
    duration: float
    clock0: int
    r0: float
    r1: float
    k: float
    env0: float
    env1: float
    alpha0_left: float
    alpha0_right: float
    alpha1_left: float
    alpha1_right: float

    @property
    def end(self) -> float:
        return self.t0 + self.duration


def clock_jet(seg: Segment, t: Num) -> Jet:
    """Step clock s(t) with its analytic first and second derivatives (floats or arrays)."""
    dt = t - seg.t0
    u = dt / seg.duration  # 0 for an infinite stand
    dr = seg.r1 - seg.r0
    k = seg.k
    u2 = u * u
    # ∫ of S3 is u³ − u⁴/2, ∫ of u²(1−u)² is u³/3 − u⁴/2 + u⁵/5; T·u² is written dt·u so
    # that an infinite stand (u = 0) never forms inf·0.
    s = seg.clock0 + dt * (
        seg.r0 + u * (dr * (u - 0.5 * u2) + k * (u / 3.0 - 0.5 * u2 + 0.2 * u2 * u))
    )
    w = u * (1.0 - u)
    sd = seg.r0 + dr * u2 * (3.0 - 2.0 * u) + k * w * w
    sdd = w * (6.0 * dr + 2.0 * k * (1.0 - 2.0 * u)) / seg.duration
    return (s, sd, sdd)


def envelope_jet(seg: Segment, t: Num) -> Jet:
    u = (t - seg.t0) / seg.duration
    sm, dsm, ddsm = smoothstep5(u)
    de = seg.env1 - seg.env0
    return (seg.env0 + de * sm, de * dsm / seg.duration, de * ddsm / (seg.duration * seg.duration))


def alpha_jets(seg: Segment, clock: Jet) -> tuple[Jet, Jet]:
    """Per-leg amplitude factors, blended across the step in clock time (C² at heel strikes)."""
    w = clock[0] - seg.clock0
    sm, dsm, ddsm = smoothstep5(w)
    d1 = dsm * clock[1]
    d2 = ddsm * clock[1] * clock[1] + dsm * clock[2]
    out = []
    for a0, a1 in ((seg.alpha0_left, seg.alpha1_left), (seg.alpha0_right, seg.alpha1_right)):
        da = a1 - a0
        out.append((a0 + da * sm, da * d1, da * d2))
    return out[0], out[1]


@dataclass(frozen=True, slots=True)
class _StopRequest:
    t_s: float
    duration_s: float | None  # None: stand until a positive speed command


class SpeedProfile:
    """Gait speed v(t) > 0 (the speed the legs move at when walking) as a C² function."""

    def __init__(self, initial_mps: float, ramps: Sequence[tuple[float, float]]) -> None:
        self.initial_mps = initial_mps
        self.ramps = tuple(ramps)  # (start time, speed change), sorted by time

    def jet(self, t: Num, vectorised: bool) -> Jet:
        v: Num = self.initial_mps
        vd: Num = 0.0
        vdd: Num = 0.0
        inv = 1.0 / SPEED_RAMP_S
        for t0, delta in self.ramps:
            if vectorised:
                u = np.clip((t - t0) * inv, 0.0, 1.0)
            elif t < t0:
                break  # later ramps contribute exactly 0
            else:
                u = min((t - t0) * inv, 1.0)
            sm, dsm, ddsm = smoothstep5(u)
            v = v + delta * sm
            vd = vd + delta * dsm * inv
            vdd = vdd + delta * ddsm * inv * inv
        return (v, vd, vdd)


@dataclass(slots=True)
class _Draft:
    """A segment whose kind and duration are decided but whose end rate r1 is not yet."""

    kind: SegmentKind
    t0: float
    duration: float
    clock0: int
    alpha1: tuple[float, float]
    request: _StopRequest | None = None

    @property
    def end(self) -> float:
        return self.t0 + self.duration


class GaitPlanner:
    """Lazily plans segments from parameters, a command timeline and a seeded generator.

    Time only moves forward through :meth:`segment_at`; :meth:`extend_until` plans ahead for
    vectorised evaluation. The plan is a pure function of (params, timeline, rng state).
    """

    def __init__(
        self,
        params: GaitParams,
        timeline: Sequence[GaitCommand],
        rng: np.random.Generator,
    ) -> None:
        self.params = params
        self._pattern = PATTERNS[params.pattern]
        self._rng = rng
        times = [c.t_s for c in timeline]
        if any(b < a for a, b in zip(times, times[1:], strict=False)):
            raise ConfigError("timeline commands must be sorted by t_s")
        self._speed_cmds = [(c.t_s, float(c.value)) for c in timeline if c.action == "speed"]
        self.speed = self._build_speed_profile(params, self._speed_cmds)
        self._requests = self._build_requests(params, timeline)
        self._next_request = 0
        self.segments: list[Segment] = []
        self._starts: list[float] = []
        self._steps: dict[int, int] = {}  # step clock at start → index into segments
        self._walk_cache: dict[int, bool] = {}
        self._cursor = 0
        self._alpha = self._draw_alpha()
        if params.speed_mps > 0:
            # Walking is already under way at t = 0: a virtual step ends in a left heel strike.
            t_virtual = self._draw_step_time(0.0)
            first = _Draft(SegmentKind.WALK, -t_virtual, t_virtual, -1, self._draw_alpha())
            self._prev_r1: float | None = 1.0 / t_virtual
        else:
            end = self._stand_end(0.0, _StopRequest(0.0, None))
            first = _Draft(SegmentKind.STAND, 0.0, end, 0, self._alpha)
            self._prev_r1 = None
        self._pending = first

    # --- construction helpers ---------------------------------------------------------
    @staticmethod
    def _build_speed_profile(params: GaitParams, cmds: list[tuple[float, float]]) -> SpeedProfile:
        positive = [v for _, v in cmds if v > 0]
        initial = params.speed_mps if params.speed_mps > 0 else (positive[0] if positive else 1.0)
        ramps = []
        current = initial
        for t, v in cmds:
            if v > 0 and v != current:
                ramps.append((t, v - current))
                current = v
        return SpeedProfile(initial, ramps)

    @staticmethod
    def _build_requests(params: GaitParams, timeline: Sequence[GaitCommand]) -> list[_StopRequest]:
        requests = []
        target = params.speed_mps
        for c in timeline:
            if c.action == "stop":
                requests.append(_StopRequest(c.t_s, c.duration_s))
            else:
                if c.value == 0 and target > 0:
                    requests.append(_StopRequest(c.t_s, None))
                target = c.value
        return requests

    def _target_speed(self, t: float) -> float:
        target = self.params.speed_mps
        for t_cmd, v in self._speed_cmds:
            if t_cmd > t:
                break
            target = v
        return target

    def _next_positive_command(self, t: float) -> float:
        for t_cmd, v in self._speed_cmds:
            if t_cmd > t and v > 0:
                return t_cmd
        return math.inf

    def _draw_alpha(self) -> tuple[float, float]:
        z0, z1 = (float(z) for z in self._rng.standard_normal(2))
        lo, hi = AMPLITUDE_RANGE
        cv = self._pattern.amplitude_cv
        return (min(max(1.0 + cv * z0, lo), hi), min(max(1.0 + cv * z1, lo), hi))

    def nominal_step_time(self, t: float) -> float:
        """Half the stride time at the gait speed expected in the middle of a step from t."""
        h = self.params.height_m
        f = self._pattern.cadence_factor
        guess = 0.5 / (f * stride_frequency_hz(self.speed.jet(t, False)[0], h))
        return 0.5 / (f * stride_frequency_hz(self.speed.jet(t + 0.5 * guess, False)[0], h))

    def _draw_step_time(self, t: float) -> float:
        # Two independent steps per stride: σ_step = √2·CV_stride gives the stride CV.
        sigma = math.sqrt(2.0) * self._pattern.stride_cv
        z = min(max(float(self._rng.standard_normal()), -STRIDE_NOISE_CLIP), STRIDE_NOISE_CLIP)
        return self.nominal_step_time(t) * (1.0 + sigma * z)

    # --- stop bookkeeping -------------------------------------------------------------
    def _take_stop_request(self, boundary: float) -> _StopRequest | None:
        if self._next_request < len(self._requests):
            req = self._requests[self._next_request]
            if req.t_s <= boundary:
                self._next_request += 1
                return req
        return None

    def _stand_end(self, t_rest: float, request: _StopRequest) -> float:
        end = t_rest + (request.duration_s or 0.0)
        while True:
            changed = False
            while self._next_request < len(self._requests):
                req = self._requests[self._next_request]
                if req.t_s > end:
                    break
                self._next_request += 1  # merged into this stop
                if req.duration_s is not None and req.t_s + req.duration_s > end:
                    end = req.t_s + req.duration_s
                    changed = True
            if self._target_speed(end) == 0:
                end = self._next_positive_command(end)
                if math.isinf(end):
                    return end
                changed = True
            if not changed:
                return end

    # --- planning ---------------------------------------------------------------------
    def _decide_after(self, prev: _Draft) -> _Draft:
        b = prev.end
        if prev.kind == SegmentKind.STAND:
            return _Draft(
                SegmentKind.START, b, self._draw_step_time(b), prev.clock0, self._draw_alpha()
            )
        clock = prev.clock0 + 1
        if prev.kind == SegmentKind.STOP:
            assert prev.request is not None
            end = self._stand_end(b, prev.request)
            if end > b:
                return _Draft(SegmentKind.STAND, b, end - b, clock, prev.alpha1)
            return _Draft(SegmentKind.START, b, self._draw_step_time(b), clock, self._draw_alpha())
        request = self._take_stop_request(b)
        if request is not None:
            t_stop = min(STOP_DECEL_MAX_S, self.nominal_step_time(b))
            return _Draft(SegmentKind.STOP, b, t_stop, clock, self._draw_alpha(), request)
        return _Draft(SegmentKind.WALK, b, self._draw_step_time(b), clock, self._draw_alpha())

    def _finalise_pending(self) -> None:
        cur = self._pending
        alpha0 = self._alpha
        if cur.kind == SegmentKind.STAND:
            seg = Segment(
                cur.kind,
                cur.t0,
                cur.duration,
                cur.clock0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                *alpha0,
                *alpha0,
            )
            self._prev_r1 = None
            if math.isinf(cur.duration):
                self._append(seg)
                return  # nothing ever follows
            nxt = self._decide_after(cur)
        else:
            nxt = self._decide_after(cur)
            mean_rate = 1.0 / cur.duration
            r0 = self._prev_r1 if self._prev_r1 is not None else mean_rate
            if nxt.kind == SegmentKind.STAND:
                r1 = mean_rate
            else:
                r1 = 0.5 * (mean_rate + 1.0 / nxt.duration)
            k = 30.0 * (mean_rate - 0.5 * (r0 + r1))
            lowest = min(
                r0 + (r1 - r0) * u * u * (3 - 2 * u) + k * (u * (1 - u)) ** 2
                for u in (0.0, 0.25, 0.5, 0.75, 1.0)
            )
            if lowest <= 0:
                raise ExoError(f"step clock would run backwards (r0={r0}, r1={r1}, k={k})")
            env0, env1 = {
                SegmentKind.WALK: (1.0, 1.0),
                SegmentKind.START: (0.0, 1.0),
                SegmentKind.STOP: (1.0, 0.0),
            }[cur.kind]
            seg = Segment(
                cur.kind,
                cur.t0,
                cur.duration,
                cur.clock0,
                r0,
                r1,
                k,
                env0,
                env1,
                *alpha0,
                *cur.alpha1,
            )
            self._prev_r1 = r1
        self._alpha = cur.alpha1
        self._append(seg)
        self._pending = nxt

    def _append(self, seg: Segment) -> None:
        self.segments.append(seg)
        self._starts.append(seg.t0)
        if seg.kind != SegmentKind.STAND:
            self._steps[seg.clock0] = len(self.segments) - 1

    @property
    def finished(self) -> bool:
        return bool(self.segments) and math.isinf(self.segments[-1].end)

    def extend_until(self, t: float) -> None:
        """Plan until a segment starts after t (so the step after the current one is known)."""
        while not self.finished and (not self.segments or self.segments[-1].t0 <= t):
            self._finalise_pending()

    def segment_at(self, t: float) -> Segment:
        """The segment containing t; t must not decrease between calls."""
        self.extend_until(t)
        segs = self.segments
        i = self._cursor
        while i + 1 < len(segs) and segs[i + 1].t0 <= t:
            i += 1
        self._cursor = i
        return segs[i]

    def segment_index(self, t: np.ndarray) -> np.ndarray:
        self.extend_until(float(t[-1]))
        return np.searchsorted(np.asarray(self._starts), t, side="right") - 1

    # --- ground truth -----------------------------------------------------------------
    def step(self, clock: int) -> Segment | None:
        i = self._steps.get(clock)
        return None if i is None else self.segments[i]

    def stride_is_walking(self, m: int) -> bool:
        """Whether the stride of clock m..m+2 is a walking stride (False if not yet planned)."""
        known = self._walk_cache.get(m)
        if known is not None:
            return known
        first = self.step(m)
        if first is not None and first.kind != SegmentKind.WALK:
            result = False
        else:
            second = self.step(m + 1)
            if first is None or second is None:
                return False  # not (yet) planned: do not cache
            result = second.kind in (SegmentKind.WALK, SegmentKind.STOP)
        self._walk_cache[m] = result
        return result

    def heel_strike_is_real(self, m: int) -> bool:
        """The leg touches down at clock m while walking (start or end of a walking stride)."""
        return self.stride_is_walking(m) or self.stride_is_walking(m - 2)

    def leg_truth(self, seg: Segment, t: float, parity: int) -> tuple[float, bool, int, int]:
        """(phase %, walking, stride index, stride clock m) of one leg; parity 0 left, 1 right."""
        m = seg.clock0 - ((seg.clock0 - parity) & 1)
        stride_index = (m + parity) // 2
        if not self.stride_is_walking(m):
            return math.nan, False, stride_index, m
        start = self.segments[self._steps[m]].t0
        end = self.segments[self._steps[m + 1]].end
        return 100.0 * (t - start) / (end - start), True, stride_index, m

    def step_arrays(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Lookup tables by stride clock m (index m − base): walking flag, start, end, real HS.

        Covers every clock a sample in the planned range can map to (two below the first
        step for the virtual stride before t = 0).
        """
        clocks = [seg.clock0 for seg in self.segments]
        base = min(clocks) - 2
        n = max(clocks) - base + 2
        walking = np.zeros(n, dtype=bool)
        start = np.full(n, np.nan)
        end = np.full(n, np.nan)
        real_hs = np.zeros(n, dtype=bool)
        for i in range(n):
            m = base + i
            walking[i] = self.stride_is_walking(m)
            real_hs[i] = self.heel_strike_is_real(m)
            if walking[i]:
                start[i] = self.segments[self._steps[m]].t0
                end[i] = self.segments[self._steps[m + 1]].end
        return base, walking, start, end, real_hs
