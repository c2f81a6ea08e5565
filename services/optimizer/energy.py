"""Beyond the paper: the copper loss of one gait cycle, an energy objective for Eq. 1.

The paper mentions energy as an alternative objective but does not define it. We use the
Joule heating ∫ R·I(t)² dt over one gait cycle of the motor current that produces the
assistance profile *while the output follows the knee*:

    k_t·I(t) = −τ_assist(t)/n + n·(b_m·θ̇_h(t) + J_m·θ̈_h(t))

(flexion-positive output frame; the assistance of Eq. 13 is extension-positive, hence
the minus sign). τ_assist is the torque service's profile M_bio(φ) scaled to 30 % of
Eq. 2's peak knee moment, the assistance level τ_a,req was sized for before its safety
factor of 2; θ_h is the design's knee trajectory, both phase-referenced at heel strike.

Expanding the square gives closed-form integrals, so the loss broadcasts over a whole
(r_g, n) grid at the cost of a few array operations:

    E = (R/k_t²)·[A/n² + 2(b_m·C_v + J_m·C_a) + n²·(b_m²·V_vv + 2·b_m·J_m·V_va + J_m²·V_aa)]

The first term falls with n (less current per N·m of assistance), the last rises with n
(the rotor must be dragged along with the knee), so at a given r_g there is a best n.
R/k_t² ∝ 1/r_g³ under Table 3's scaling, so the loss falls steadily with motor size:
without a mass budget the energy optimum runs to the largest radius allowed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from exolink.knee_moment_profile import normalised_knee_moment
from services.optimizer.model import (
    FloatArray,
    KneeTrajectory,
    MotorParams,
    peak_knee_moment,
    scale_motor,
)

#: Fraction of Eq. 2's peak knee moment the exoskeleton assists (§3.3.1: 30 %).
ASSIST_FRACTION = 0.3
CYCLE_SAMPLES = 1000


def assistance_peak(body_mass_kg: float) -> float:
    """Peak assistance torque the profile is scaled to [N·m]: 0.3·M_knee,max(W)."""
    return ASSIST_FRACTION * float(peak_knee_moment(body_mass_kg))


def _cycle_integrals(
    trajectory: KneeTrajectory, assist_peak_nm: float, samples: int = CYCLE_SAMPLES
) -> dict[str, float]:
    """∫ over one cycle of the products the loss expands into (rectangle rule on a
    periodic grid, which is exact for the trigonometric trajectory up to aliasing)."""
    period = 1.0 / trajectory.frequency_hz
    t = np.arange(samples) * period / samples
    phase = 100.0 * np.arange(samples) / samples
    assist = -assist_peak_nm * np.asarray(normalised_knee_moment(phase))
    velocity = trajectory.velocity(t)
    w = trajectory.angular_frequencies
    accel = (
        -np.asarray(trajectory.amplitudes_rad)
        * w**2
        * np.cos(w * t[:, None] + np.asarray(trajectory.phases_rad))
    ).sum(axis=-1)
    dt = period / samples

    def integral(x: np.ndarray) -> float:
        return float(np.sum(x) * dt)

    return {
        "A": integral(assist**2),
        "C_v": integral(assist * velocity),
        "C_a": integral(assist * accel),
        "V_vv": integral(velocity**2),
        "V_va": integral(velocity * accel),
        "V_aa": integral(accel**2),
    }


def cycle_copper_loss(
    motor: MotorParams,
    trajectory: KneeTrajectory,
    body_mass_kg: float,
    gap_radius_m: ArrayLike,
    gear_ratio: ArrayLike,
) -> FloatArray:
    """Joule heating ∫R·I² dt over one gait cycle [J], broadcast over (r_g, n)."""
    if not math.isfinite(body_mass_kg):
        raise ValueError("body mass must be finite")
    r, n = np.broadcast_arrays(np.asarray(gap_radius_m, float), np.asarray(gear_ratio, float))
    m = scale_motor(motor, r)
    k = _cycle_integrals(trajectory, assistance_peak(body_mass_kg))
    drag = m.b_m**2 * k["V_vv"] + 2.0 * m.b_m * m.J_m * k["V_va"] + m.J_m**2 * k["V_aa"]
    bracket = k["A"] / n**2 + 2.0 * (m.b_m * k["C_v"] + m.J_m * k["C_a"]) + n**2 * drag
    return m.R / m.k_t**2 * bracket
