"""Feed-forward of the torque the actuator itself absorbs while the knee moves.

At the output, τ_a = n·τ_m − n²J_m·θ̈_2 − n²b_m·θ̇_2 (Eq. 3–5): with Table 3's b_m the
drag n²b_m·θ̇ reaches several N·m at 2 m/s, so a PID alone lags it by the integrator's
time constant. Adding the drag back makes the sensor read the reference at once.

The velocity fed forward must be the *wearer's* knee velocity θ̇_h, not the output
velocity θ̇_2: θ̇_2 = θ̇_h + τ̇_a/k_c also carries the coupling's own deflection, and
feeding that part back cancels the structural mode's damping (with 2–5 ms of bus
delay the loop then oscillates). So θ̇_h = θ̇_2 − τ̇_a/k_c, both low-passed alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class FeedForwardParams:
    drag_nms_per_rad: float = 0.0  # n²·b_m; 0 disables the feed-forward
    inertia_kgm2: float = 0.0  # n²·J_m
    coupling_stiffness_nm_per_rad: float = 0.0  # k_c; 0 feeds θ̇_2 forward unchanged
    cutoff_hz: float = 20.0

    @property
    def enabled(self) -> bool:
        return self.drag_nms_per_rad > 0 or self.inertia_kgm2 > 0


class _LowPass:
    """First order, for irregular sample times (bus jitter)."""

    def __init__(self, cutoff_hz: float) -> None:
        self._omega = 2.0 * math.pi * cutoff_hz
        self.value: float | None = None

    def update(self, dt_s: float, x: float) -> float:
        if self.value is None:
            self.value = x
        else:
            self.value += (1.0 - math.exp(-self._omega * dt_s)) * (x - self.value)
        return self.value


class KneeMotionFeedForward:
    """Fed with each new encoder velocity and torque-sensor reading (with their arrival
    times); returns the feed-forward torque in the same frame as the readings."""

    def __init__(self, params: FeedForwardParams) -> None:
        self.params = params
        self._velocity = _LowPass(params.cutoff_hz)
        self._torque_rate = _LowPass(params.cutoff_hz)
        self._last_velocity_s: float | None = None
        self._last_torque: tuple[float, float] | None = None
        self._human_velocity = 0.0
        self._acceleration = 0.0

    def observe_torque(self, received_s: float, torque_nm: float) -> None:
        last = self._last_torque
        if last is not None and received_s > last[0]:
            self._torque_rate.update(
                received_s - last[0], (torque_nm - last[1]) / (received_s - last[0])
            )
        if last is None or received_s > last[0]:
            self._last_torque = (received_s, torque_nm)

    def observe_velocity(self, received_s: float, output_velocity_rad_s: float) -> None:
        last = self._last_velocity_s
        if last is not None and received_s <= last:
            return
        dt = 1e-3 if last is None else received_s - last
        self._last_velocity_s = received_s
        velocity = self._velocity.update(dt, output_velocity_rad_s)
        k_c = self.params.coupling_stiffness_nm_per_rad
        deflection_rate = (self._torque_rate.value or 0.0) / k_c if k_c > 0 else 0.0
        human = velocity - deflection_rate
        if last is not None:
            self._acceleration = (human - self._human_velocity) / dt
        self._human_velocity = human

    @property
    def human_velocity_rad_s(self) -> float:
        return self._human_velocity

    def torque_nm(self) -> float:
        if not self.params.enabled or self._last_velocity_s is None:
            return 0.0
        return (
            self.params.drag_nms_per_rad * self._human_velocity
            + self.params.inertia_kgm2 * self._acceleration
        )


class ReferenceDynamicsFeedForward:
    """The torque it takes to move the rotor through the coupling's deflection.

    To make τ_a follow τ_ref the output must lead the knee by τ_ref/k_c, so the rotor
    needs n²J_m·τ̈_ref/k_c + n²b_m·τ̇_ref/k_c on top of τ_ref (Eq. 3–5 with the knee's
    own motion left to KneeMotionFeedForward). It is computed from the reference alone,
    never from a measurement, so it shapes the command without touching the loop's
    stability. On a soft coupling (zhang2023-measured: k_c 24.4, a 30.8 Hz mode with
    ζ 0.32) it is what keeps the mode from amplifying the reference's fast parts.
    The derivatives are taken of the reference each tick and low-passed at ``cutoff_hz``.
    """

    def __init__(
        self, inertia_kgm2: float, drag_nms_per_rad: float, k_c: float, cutoff_hz: float
    ) -> None:
        self._inertia_gain = inertia_kgm2 / k_c if k_c > 0 else 0.0
        self._drag_gain = drag_nms_per_rad / k_c if k_c > 0 else 0.0
        self._omega = 2.0 * math.pi * cutoff_hz
        self.reset()

    @property
    def enabled(self) -> bool:
        return self._inertia_gain > 0 or self._drag_gain > 0

    def reset(self) -> None:
        self._last_ref: float | None = None
        self._rate = 0.0
        self._acceleration = 0.0

    def update(self, dt_s: float, ref_nm: float) -> float:
        if self._last_ref is None or dt_s <= 0:
            self._last_ref = ref_nm
            return 0.0
        blend = 1.0 - math.exp(-self._omega * dt_s)
        rate = self._rate + blend * ((ref_nm - self._last_ref) / dt_s - self._rate)
        self._acceleration += blend * ((rate - self._rate) / dt_s - self._acceleration)
        self._rate = rate
        self._last_ref = ref_nm
        return self._inertia_gain * self._acceleration + self._drag_gain * self._rate
