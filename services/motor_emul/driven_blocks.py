"""Exact multi-step updates of the current-controlled motor, for the torque-mode hot path.

In torque mode (kp = kd = 0) with the PI current loop out of saturation, one physics
step is linear in the state s = (I, ω_m, θ_m, ∫, θ_h) with constant inputs r = I_ref −
bias and θ̇_h:  s' = F·s + r·g_r + θ̇_h·g_θ  (θ_h advances by θ̇_h·dt per step). So n
steps are s_n = Fⁿ·s + r·Σ_{j<n}Fʲ·g_r + θ̇_h·Σ_{j<n}Fʲ·g_θ, with the matrices computed
once. The emulator runs 20 000 steps per second per motor; a 1 kHz command stream then
costs two block updates per command instead of twenty Python loop iterations.

The firmware takes this path only when it is exact: no position loop, and the PI
voltage well inside ±V_max at both ends of every block (else it steps one by one,
with the clamp and its anti-windup).
"""

from __future__ import annotations

import numpy as np

BLOCK_STEPS = (16, 8, 4, 2, 1)


class DrivenBlocks:
    """Fⁿ and the input offsets for each block length in ``BLOCK_STEPS``."""

    def __init__(
        self, coefficients: tuple[float, ...], kp_i: float, ki_dt: float, dt_s: float
    ) -> None:
        self.coefficients = coefficients
        a00, a01, a02, a10, a11, a12, a20, a21, a22, b00, b01, b02, b10, b11, b12, b20, b21, b22 = (
            coefficients
        )
        f = np.array(
            [
                [a00 - b00 * kp_i, a01, a02, b00, b01],
                [a10 - b10 * kp_i, a11, a12, b10, b11],
                [a20 - b20 * kp_i, a21, a22, b20, b21],
                [-ki_dt, 0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 0.0, 1.0],
            ]
        )
        g_r = np.array([b00 * kp_i, b10 * kp_i, b20 * kp_i, ki_dt, 0.0])
        g_th = np.array([b02, b12, b22, 0.0, dt_s])
        # Per block: (n, the 25 entries of Fⁿ row-major followed by the 5 r-offsets and
        # the 5 θ̇_h-offsets), flat so that ``apply`` is plain arithmetic.
        self.blocks: list[tuple[int, tuple[float, ...]]] = []
        for n in BLOCK_STEPS:
            power = np.eye(5)
            total = np.zeros((5, 5))
            for _ in range(n):
                total += power
                power = f @ power
            flat = (*power.ravel().tolist(), *(total @ g_r).tolist(), *(total @ g_th).tolist())
            self.blocks.append((n, flat))

    @staticmethod
    def apply(
        c: tuple[float, ...],
        s: tuple[float, float, float, float, float],
        r: float,
        theta_h_dot: float,
    ) -> tuple[float, float, float, float, float]:
        s0, s1, s2, s3, s4 = s
        return (
            c[0] * s0
            + c[1] * s1
            + c[2] * s2
            + c[3] * s3
            + c[4] * s4
            + c[25] * r
            + c[30] * theta_h_dot,
            c[5] * s0
            + c[6] * s1
            + c[7] * s2
            + c[8] * s3
            + c[9] * s4
            + c[26] * r
            + c[31] * theta_h_dot,
            c[10] * s0
            + c[11] * s1
            + c[12] * s2
            + c[13] * s3
            + c[14] * s4
            + c[27] * r
            + c[32] * theta_h_dot,
            c[15] * s0
            + c[16] * s1
            + c[17] * s2
            + c[18] * s3
            + c[19] * s4
            + c[28] * r
            + c[33] * theta_h_dot,
            c[20] * s0
            + c[21] * s1
            + c[22] * s2
            + c[23] * s3
            + c[24] * s4
            + c[29] * r
            + c[34] * theta_h_dot,
        )
