"""The actuator + wearable structure as a linear state space (paper Eq. 3–5), stepped exactly.

States x = (I, ω_m, θ_m); inputs u = (V, θ_h, θ̇_h); θ_2 = θ_m/n is the output angle.

    L·İ      = V − R·I − k_b·ω_m
    J_m·ω̇_m  = k_t·I − b_m·ω_m − τ_2/n
    θ̇_m      = ω_m
    τ_2      = k_c(θ_2 − θ_h) + b_c(θ̇_2 − θ̇_h)      (τ_a = τ_2, what the torque sensor reads)

The model is discretised once with an exact zero-order hold (inputs constant over a step:
the matrix exponential of the augmented system, as ``scipy.signal.cont2discrete`` computes
it, done here in NumPy because importing scipy.signal costs the emulator a second of CPU
at every start), so a 50 µs step is exact for piecewise-constant
inputs however stiff k_c is. Stepping is plain float arithmetic: the 3×3 and 3×3 matrices
are unrolled into attributes, which is several times faster than numpy for a 3-vector.

With the driver's gate off ("open circuit", outside motor mode or faulted) the winding
carries no current: I ≡ 0 and only the mechanical states (ω_m, θ_m) evolve, with their
own exact discretisation. Back-EMF above the bus voltage (body-diode conduction) would
need ω_m > V_max/k_b = 1200 rad/s, far beyond gait speeds, so it is not modelled.
"""

from __future__ import annotations

import numpy as np

from exolink.errors import ConfigError
from services.motor_emul.actuator import ActuatorParams

OPEN_MACRO_STEPS = 10


def continuous_matrices(params: ActuatorParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of ẋ = A x + B u for x = (I, ω_m, θ_m), u = (V, θ_h, θ̇_h)."""
    p = params
    n = p.gear_ratio
    a = np.array(
        [
            [-p.r_ohm / p.l_h, -p.k_b / p.l_h, 0.0],
            [p.k_t / p.j_m, -(p.b_m + p.b_c / n**2) / p.j_m, -p.k_c / (n**2 * p.j_m)],
            [0.0, 1.0, 0.0],
        ]
    )
    b = np.array(
        [
            [1.0 / p.l_h, 0.0, 0.0],
            [0.0, p.k_c / (n * p.j_m), p.b_c / (n * p.j_m)],
            [0.0, 0.0, 0.0],
        ]
    )
    return a, b


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series.

    For the small, well-scaled systems here (norm ≤ 0.5 after scaling) 20 terms are
    exact to double precision; tests compare it with scipy's ``expm``.
    """
    norm = float(np.max(np.sum(np.abs(m), axis=1)))
    squarings = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    scaled = m / (2.0**squarings)
    result = np.eye(m.shape[0])
    term = np.eye(m.shape[0])
    for k in range(1, 21):
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def _zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: exp([[A, B], [0, 0]]·dt) = [[Ad, Bd], [0, I]]."""
    n, m = a.shape[0], b.shape[1]
    augmented = np.zeros((n + m, n + m))
    augmented[:n, :n] = a
    augmented[:n, n:] = b
    discrete = expm(augmented * dt_s)
    return discrete[:n, :n].copy(), discrete[:n, n:].copy()


class ActuatorPhysics:
    """One actuator's plant; holds its state and advances it by exactly ``dt_s`` per step."""

    def __init__(self, params: ActuatorParams, dt_s: float) -> None:
        if not (dt_s > 0 and dt_s <= 1e-3):
            raise ConfigError(f"physics step must be in (0, 1 ms], got {dt_s}")
        self.params = params
        self.dt_s = float(dt_s)
        a, b = continuous_matrices(params)
        ad, bd = _zoh(a, b, self.dt_s)
        # Open circuit: drop the current state and the voltage input.
        ad_open, bd_open = _zoh(a[1:, 1:], b[1:, 1:], self.dt_s)
        self.driven_matrices = (ad, bd)
        self.open_matrices = (ad_open, bd_open)
        (
            (self._a00, self._a01, self._a02),
            (self._a10, self._a11, self._a12),
            (self._a20, self._a21, self._a22),
        ) = ad.tolist()
        (
            (self._b00, self._b01, self._b02),
            (self._b10, self._b11, self._b12),
            (self._b20, self._b21, self._b22),
        ) = bd.tolist()
        ((self._o11, self._o12), (self._o21, self._o22)) = ad_open.tolist()
        ((self._q11, self._q12), (self._q21, self._q22)) = bd_open.tolist()
        # Open circuit has no controller in the loop, so it can take exact ZOH macro-steps
        # of OPEN_MACRO_STEPS·dt (the knee input sampled at the macro-step midpoint).
        self.open_macro_matrices = _zoh(a[1:, 1:], b[1:, 1:], self.dt_s * OPEN_MACRO_STEPS)
        (
            (self._om11, self._om12),
            (self._om21, self._om22),
        ) = self.open_macro_matrices[0].tolist()
        (
            (self._qm11, self._qm12),
            (self._qm21, self._qm22),
        ) = self.open_macro_matrices[1].tolist()
        n = params.gear_ratio
        self._inv_n = 1.0 / n
        self._kc = params.k_c
        self._bc = params.b_c
        self.current_a = 0.0
        self.omega_m = 0.0
        self.theta_m = 0.0

    # ------------------------------------------------------------------ stepping

    def step_driven(self, voltage_v: float, theta_h: float, theta_h_dot: float) -> None:
        """Advance one step with winding voltage ``voltage_v`` held constant."""
        i, w, th = self.current_a, self.omega_m, self.theta_m
        self.current_a = (
            self._a00 * i + self._a01 * w + self._a02 * th
            + self._b00 * voltage_v + self._b01 * theta_h + self._b02 * theta_h_dot
        )  # fmt: skip
        self.omega_m = (
            self._a10 * i + self._a11 * w + self._a12 * th
            + self._b10 * voltage_v + self._b11 * theta_h + self._b12 * theta_h_dot
        )  # fmt: skip
        self.theta_m = (
            self._a20 * i + self._a21 * w + self._a22 * th
            + self._b20 * voltage_v + self._b21 * theta_h + self._b22 * theta_h_dot
        )  # fmt: skip

    def step_open_macro(self, theta_h: float, theta_h_dot: float) -> None:
        """Advance OPEN_MACRO_STEPS steps at once with the winding open (exact ZOH)."""
        w, th = self.omega_m, self.theta_m
        self.current_a = 0.0
        self.omega_m = (
            self._om11 * w + self._om12 * th + self._qm11 * theta_h + self._qm12 * theta_h_dot
        )
        self.theta_m = (
            self._om21 * w + self._om22 * th + self._qm21 * theta_h + self._qm22 * theta_h_dot
        )

    def step_open(self, theta_h: float, theta_h_dot: float) -> None:
        """Advance one step with the winding open (I ≡ 0): pure backdrive by the wearer."""
        w, th = self.omega_m, self.theta_m
        self.current_a = 0.0
        self.omega_m = (
            self._o11 * w + self._o12 * th + self._q11 * theta_h + self._q12 * theta_h_dot
        )
        self.theta_m = (
            self._o21 * w + self._o22 * th + self._q21 * theta_h + self._q22 * theta_h_dot
        )

    def driven_coefficients(self) -> tuple[float, ...]:
        """Ad (row-major 9) then Bd (row-major 9) of the driven model, for fused loops."""
        ad, bd = self.driven_matrices
        return tuple(ad.ravel().tolist()) + tuple(bd.ravel().tolist())

    # ------------------------------------------------------------------ outputs

    @property
    def theta_out(self) -> float:
        """Output (exo) angle θ_2 = θ_m / n."""
        return self.theta_m * self._inv_n

    @property
    def omega_out(self) -> float:
        return self.omega_m * self._inv_n

    def interface_torque(self, theta_h: float, theta_h_dot: float) -> float:
        """τ_a = τ_2 = k_c(θ_2 − θ_h) + b_c(θ̇_2 − θ̇_h): the torque-sensor truth."""
        inv_n = self._inv_n
        return self._kc * (self.theta_m * inv_n - theta_h) + self._bc * (
            self.omega_m * inv_n - theta_h_dot
        )

    def set_state(self, current_a: float, omega_m: float, theta_m: float) -> None:
        self.current_a = float(current_a)
        self.omega_m = float(omega_m)
        self.theta_m = float(theta_m)
