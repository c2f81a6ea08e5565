"""Actuator parameters (Table 3) and the exact-ZOH plant of Eq. 3–5."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from exolink.errors import ConfigError
from services.motor_emul.actuator import (
    DEFAULT_K_C_NM_PER_RAD,
    ActuatorParams,
    structural_damping_ratio,
    structural_natural_frequency_hz,
    torque_mode_bandwidth_hz,
    torque_mode_gain,
)
from services.motor_emul.physics import OPEN_MACRO_STEPS, ActuatorPhysics, continuous_matrices

NOMINAL = ActuatorParams.from_table3()


# ----------------------------------------------------------------------------- parameters


def test_table3_values_at_the_papers_gap_radius() -> None:
    p = NOMINAL
    assert (p.gap_radius_m, p.gear_ratio) == (0.039, 9.0)
    assert p.j_m == pytest.approx(8.05e-6)
    assert p.b_m == 0.01
    assert p.k_t == pytest.approx(0.232)
    assert p.k_b == pytest.approx(0.04)
    assert p.r_ohm == pytest.approx(0.94)
    assert p.l_h == pytest.approx(7.3e-4)
    assert p.v_max == 48.0
    assert p.i_max_a == pytest.approx(7.0)
    assert p.tau_m_nominal_nm == pytest.approx(1.22)
    assert p.tau_m_max_nm == pytest.approx(3.33)
    assert p.motor_mass_kg == pytest.approx(0.566)
    assert p.electrical_time_constant_s == pytest.approx(7.766e-4, rel=1e-3)
    assert p.torque_limit_nm == pytest.approx(14.616)


@given(st.floats(0.01, 0.1))
def test_table3_scaling_laws(gap_radius_m: float) -> None:
    p = ActuatorParams.from_table3(gap_radius_m=gap_radius_m, gear_ratio=6.0)
    s = gap_radius_m / 0.039
    assert p.motor_mass_kg / NOMINAL.motor_mass_kg == pytest.approx(s)
    assert p.k_t / NOMINAL.k_t == pytest.approx(s)
    assert p.i_max_a / NOMINAL.i_max_a == pytest.approx(s)
    assert p.j_m / NOMINAL.j_m == pytest.approx(s**3)
    assert p.k_b / NOMINAL.k_b == pytest.approx(1 / s)
    assert p.r_ohm / NOMINAL.r_ohm == pytest.approx(1 / s)
    assert p.l_h / NOMINAL.l_h == pytest.approx(1 / s)
    assert p.tau_m_max_nm / NOMINAL.tau_m_max_nm == pytest.approx(s**2)
    assert p.tau_m_nominal_nm / NOMINAL.tau_m_nominal_nm == pytest.approx(s**2)
    assert (p.b_m, p.v_max, p.gear_ratio) == (NOMINAL.b_m, NOMINAL.v_max, 6.0)


@pytest.mark.parametrize(
    "change",
    [
        {"j_m": 0.0},
        {"r_ohm": -1.0},
        {"l_h": math.nan},
        {"k_t": math.inf},
        {"gear_ratio": True},
        {"b_c": -0.1},
        {"k_c": -1.0},
        {"tau_m_max_nm": 1.0},
        {"v_max": "48"},
    ],
)
def test_params_reject_impossible_values(change: dict) -> None:
    values = {**NOMINAL.__dict__, **change}
    with pytest.raises(ConfigError):
        ActuatorParams(**values)


def test_params_json_round_trip_and_strictness(tmp_path) -> None:  # noqa: ANN001
    path = tmp_path / "actuator.json"
    custom = NOMINAL.with_coupling(k_c=300.0, b_c=0.2)
    custom.to_json(path)
    assert ActuatorParams.from_json(path) == custom
    raw = json.loads(path.read_text())
    raw["typo"] = 1.0
    path.write_text(json.dumps(raw))
    with pytest.raises(ConfigError, match="unknown keys"):
        ActuatorParams.from_json(path)
    del raw["typo"], raw["k_c"]
    path.write_text(json.dumps(raw))
    with pytest.raises(ConfigError, match="missing"):
        ActuatorParams.from_json(path)
    path.write_text("not json")
    with pytest.raises(ConfigError):
        ActuatorParams.from_json(path)
    with pytest.raises(ConfigError):
        ActuatorParams.from_json(tmp_path / "absent.json")


def test_coupling_choice_gives_the_measured_bandwidth() -> None:
    assert NOMINAL.k_c == DEFAULT_K_C_NM_PER_RAD == 172.0
    assert NOMINAL.b_c == 0.0
    bandwidth = torque_mode_bandwidth_hz(NOMINAL)
    assert 40.0 <= bandwidth <= 41.0  # paper: 40.3 Hz (40.2 Hz measured at 16 N·m)
    assert torque_mode_gain(NOMINAL, bandwidth) == pytest.approx(1 / math.sqrt(2), rel=1e-9)
    assert torque_mode_gain(NOMINAL, 0.01) == pytest.approx(1.0, abs=1e-6)
    assert structural_natural_frequency_hz(NOMINAL) == pytest.approx(81.7, abs=0.1)
    assert structural_damping_ratio(NOMINAL) == pytest.approx(1.21, abs=0.01)
    # Stiffer coupling, faster torque; and the bandwidth needs some stiffness at all.
    assert torque_mode_bandwidth_hz(NOMINAL.with_coupling(k_c=400.0)) > bandwidth
    with pytest.raises(ConfigError):
        torque_mode_bandwidth_hz(NOMINAL.with_coupling(k_c=0.0))


# ----------------------------------------------------------------------------- model


def _derivative_from_equations(p: ActuatorParams, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    # Eq. 3–5 written out term by term, independently of continuous_matrices.
    current, omega_m, theta_m = x
    voltage, theta_h, theta_h_dot = u
    n = p.gear_ratio
    theta_2, theta_2_dot = theta_m / n, omega_m / n
    tau_2 = p.k_c * (theta_2 - theta_h) + p.b_c * (theta_2_dot - theta_h_dot)
    tau_1 = tau_2 / n
    di = (voltage - p.r_ohm * current - p.k_b * omega_m) / p.l_h
    dw = (p.k_t * current - p.b_m * omega_m - tau_1) / p.j_m
    return np.array([di, dw, omega_m])


@given(
    st.lists(st.floats(-10, 10), min_size=6, max_size=6),
    st.floats(0, 500),
    st.floats(0, 2),
)
def test_state_space_is_eq3_to_5(values: list[float], k_c: float, b_c: float) -> None:
    p = NOMINAL.with_coupling(k_c=k_c, b_c=b_c)
    a, b = continuous_matrices(p)
    x, u = np.array(values[:3]), np.array(values[3:])
    expected = _derivative_from_equations(p, x, u)
    assert np.allclose(a @ x + b @ u, expected, rtol=1e-9, atol=1e-6)


def _human(t: float) -> tuple[float, float]:
    # A gait-like knee trajectory: 1 Hz fundamental plus a harmonic.
    w = 2 * math.pi
    return (
        0.5 + 0.4 * math.sin(w * t) + 0.1 * math.sin(2 * w * t),
        0.4 * w * math.cos(w * t) + 0.2 * w * math.cos(2 * w * t),
    )


def _simulate_zoh(p: ActuatorParams, dt: float, duration: float, voltage: float) -> np.ndarray:
    plant = ActuatorPhysics(p, dt)
    steps = round(duration / dt)
    for k in range(steps):
        theta_h, theta_h_dot = _human((k + 0.5) * dt)
        plant.step_driven(voltage, theta_h, theta_h_dot)
    return np.array([plant.current_a, plant.omega_m, plant.theta_m])


def test_zoh_stepping_converges_to_a_fine_reference() -> None:
    p = NOMINAL.with_coupling(b_c=0.05)
    a, b = continuous_matrices(p)
    duration, voltage = 0.05, 3.0

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        return a @ x + b @ np.array([voltage, *_human(t)])

    reference = solve_ivp(
        rhs, (0.0, duration), np.zeros(3), method="Radau", rtol=1e-10, atol=1e-12
    ).y[:, -1]
    scale = np.abs(reference) + np.array([1e-2, 1e-1, 1e-3])
    errors = {
        dt: float(np.max(np.abs(_simulate_zoh(p, dt, duration, voltage) - reference) / scale))
        for dt in (200e-6, 100e-6, 50e-6)
    }
    assert errors[50e-6] < 1e-4
    # Second order in dt (midpoint sampling of the knee input): halving dt quarters the error.
    assert errors[200e-6] > 3.0 * errors[100e-6] > 9.0 * errors[50e-6]


def test_locked_shaft_voltage_step_gives_stall_current_and_l_over_r() -> None:
    # A very stiff coupling to a still knee locks the rotor: I(t) = V/R (1 − e^(−tR/L)).
    p = NOMINAL.with_coupling(k_c=1e5)
    dt, voltage = 5e-6, 2.0
    plant = ActuatorPhysics(p, dt)
    stall = voltage / p.r_ohm
    tau = p.l_h / p.r_ohm
    times, currents = [], []
    for k in range(1, round(10 * tau / dt) + 1):
        plant.step_driven(voltage, 0.0, 0.0)
        times.append(k * dt)
        currents.append(plant.current_a)
    assert currents[-1] == pytest.approx(stall, rel=1e-3)
    t63 = next(t for t, i in zip(times, currents, strict=True) if i >= stall * (1 - math.exp(-1)))
    assert t63 == pytest.approx(tau, rel=0.03)
    # Locked: the interface carries the full motor torque, τ_a = n·k_t·I.
    assert plant.interface_torque(0.0, 0.0) == pytest.approx(
        p.gear_ratio * p.k_t * plant.current_a, rel=1e-3
    )


def test_free_output_reaches_eq7_no_load_speed() -> None:
    p = NOMINAL.with_coupling(k_c=0.0, b_c=0.0)
    plant = ActuatorPhysics(p, 50e-6)
    voltage = 12.0
    for _ in range(round(0.05 / 50e-6)):
        plant.step_driven(voltage, 0.3, 0.0)
    denominator = p.r_ohm * p.b_m + p.k_b * p.k_t
    expected_out_speed = voltage * p.k_t / (p.gear_ratio * denominator)  # Eq. 7 at s = 0
    assert plant.omega_out == pytest.approx(expected_out_speed, rel=1e-4)
    assert plant.current_a == pytest.approx(p.b_m * plant.omega_m / p.k_t, rel=1e-4)
    assert plant.interface_torque(0.3, 0.0) == 0.0


def test_open_circuit_backdrive_matches_its_transfer_function() -> None:
    p = NOMINAL
    dt = 50e-6
    plant = ActuatorPhysics(p, dt)
    f_hz, amplitude = 2.0, 0.5
    w = 2 * math.pi * f_hz
    steps_per_macro = OPEN_MACRO_STEPS
    torques, times = [], []
    macro_dt = steps_per_macro * dt
    for k in range(round(2.0 / macro_dt)):
        t_mid = (k + 0.5) * macro_dt
        plant.step_open_macro(amplitude * math.sin(w * t_mid), amplitude * w * math.cos(w * t_mid))
        t_end = (k + 1) * macro_dt
        knee = (amplitude * math.sin(w * t_end), amplitude * w * math.cos(w * t_end))
        torques.append(plant.interface_torque(*knee))
        times.append(t_end)
    assert plant.current_a == 0.0
    # τ_b/θ_h with I ≡ 0: −k_c·s(n²J_m s + n²b_m) / (n²J_m s² + n²b_m s + k_c)  (b_c = 0).
    s = 1j * w
    m, c = p.output_inertia, p.output_damping
    h = -p.k_c * s * (m * s + c) / (m * s * s + c * s + p.k_c)
    t = np.array(times[len(times) // 2 :])
    tau = np.array(torques[len(torques) // 2 :])
    expected = amplitude * np.abs(h) * np.sin(w * t + np.angle(h))
    assert np.max(np.abs(tau - expected)) < 0.01 * amplitude * abs(h)
    # The paper's point: with the winding open the wearer feels only the reflected rotor.
    assert abs(h) * amplitude == pytest.approx(c * amplitude * w, rel=0.1)


@settings(max_examples=30)
@given(st.lists(st.floats(-5, 5), min_size=4, max_size=4))
def test_open_macro_step_equals_single_steps(values: list[float]) -> None:
    one = ActuatorPhysics(NOMINAL, 50e-6)
    many = ActuatorPhysics(NOMINAL, 50e-6)
    for plant in (one, many):
        plant.set_state(0.0, values[0] * 10, values[1])
    one.step_open_macro(values[2], values[3])
    for _ in range(OPEN_MACRO_STEPS):
        many.step_open(values[2], values[3])
    assert one.omega_m == pytest.approx(many.omega_m, rel=1e-9, abs=1e-9)
    assert one.theta_m == pytest.approx(many.theta_m, rel=1e-9, abs=1e-12)


def test_physics_step_is_validated() -> None:
    with pytest.raises(ConfigError):
        ActuatorPhysics(NOMINAL, 0.0)
    with pytest.raises(ConfigError):
        ActuatorPhysics(NOMINAL, 0.01)


def test_driven_coefficients_match_matrices() -> None:
    plant = ActuatorPhysics(NOMINAL, 50e-6)
    ad, bd = plant.driven_matrices
    assert plant.driven_coefficients() == tuple(ad.ravel()) + tuple(bd.ravel())


def test_the_numpy_zero_order_hold_matches_scipy() -> None:
    from scipy.signal import cont2discrete

    from services.motor_emul.physics import _zoh, continuous_matrices

    a, b = continuous_matrices(NOMINAL)
    for dt in (5e-5, 1e-3, 5e-4 * 10):
        ours = _zoh(a, b, dt)
        ref = cont2discrete((a, b, np.zeros((1, 3)), np.zeros((1, 3))), dt, method="zoh")
        np.testing.assert_allclose(ours[0], ref[0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ours[1], ref[1], rtol=1e-9, atol=1e-12)
