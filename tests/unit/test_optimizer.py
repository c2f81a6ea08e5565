"""Actuator-design optimiser: Eq. 2, Table 3 scaling, Eq. 6–9 against python-control
simulations of Eq. 3–5, the constrained optimum, the CLI and the queryable."""

from __future__ import annotations

import io
import json
import math
import threading

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.console import Console

from exolink import keys
from exolink.config import ExoConfig, OptimizerConfig, ZenohConfig
from exolink.errors import ConfigError
from exolink.knee_moment_profile import normalised_knee_moment
from exolink.node import NodeRuntime
from services.optimizer.cli import optimize_command, parse_mass_spec
from services.optimizer.constraints import (
    CONSTRAINTS,
    DesignSettings,
    backdrive_torque,
    evaluate,
    requirements_for_mass,
)
from services.optimizer.energy import assistance_peak, cycle_copper_loss
from services.optimizer.model import (
    NORMATIVE_KNEE_FLEXION,
    TABLE3_MOTOR,
    KneeTrajectory,
    MotorParams,
    backdrive_gain,
    backdrive_harmonics,
    backdrive_peak,
    backdrive_rms,
    dc_output_speed,
    natural_frequency,
    required_torque,
    scale_motor,
    torque_loop_coefficients,
)
from services.optimizer.node import (
    DesignResponder,
    LazyResponder,
    parse_parameters,
    settings_from_config,
)
from services.optimizer.report import ACTUATOR_FILE_KEYS, EMULATOR_K_C_NM_PER_RAD
from services.optimizer.sensitivity import sensitivity
from services.optimizer.solver import evaluate_grid, optimize_mass, sweep
from tests.conftest import free_port, wait_until

DEVICE_KEYS = keys.for_device()

DEFAULT = DesignSettings()
NOMINAL_R, NOMINAL_N = 0.039, 9.0


@pytest.fixture(scope="module")
def sweep_10_100():
    return sweep(np.arange(10.0, 100.5, 5.0))


# --------------------------------------------------------------------------- Eq. 2, Table 3


def test_eq2_required_torque_matches_the_papers_check_values():
    assert required_torque(50.0) == pytest.approx(17.5, abs=0.05)
    assert required_torque(45.0) == pytest.approx(15.7, abs=0.05)  # the paper rounds to 15.6
    assert required_torque([50.0, 45.0]).shape == (2,)


def test_body_mass_outside_eq2_range_is_rejected():
    for bad in (5.0, 0.0, -3.0, 500.0, math.nan):
        with pytest.raises(ConfigError):
            requirements_for_mass(bad, DEFAULT)


def test_table3_scaling_laws():
    same = scale_motor(TABLE3_MOTOR, 0.039)
    for name in ("J_m", "b_m", "k_t", "k_b", "R", "L", "V_max", "I_max", "tau_m_max", "mass_kg"):
        assert float(getattr(same, name)) == pytest.approx(getattr(TABLE3_MOTOR, name))
    double = scale_motor(TABLE3_MOTOR, 0.078)
    ref = TABLE3_MOTOR
    assert double.mass_kg == pytest.approx(2 * ref.mass_kg)
    assert double.k_t == pytest.approx(2 * ref.k_t)
    assert double.I_max == pytest.approx(2 * ref.I_max)
    assert double.J_m == pytest.approx(8 * ref.J_m)
    assert double.k_b == pytest.approx(ref.k_b / 2)
    assert float(double.R) == pytest.approx(ref.R / 2)
    assert float(double.L) == pytest.approx(ref.L / 2)
    assert double.tau_m_max == pytest.approx(4 * ref.tau_m_max)
    assert double.tau_m_nominal == pytest.approx(4 * ref.tau_m_nominal)
    assert double.b_m == ref.b_m and double.V_max == ref.V_max
    # The table is used as printed, not made SI-consistent.
    assert ref.k_b * ref.k_t != pytest.approx(ref.k_t**2)


def test_reference_motor_is_validated_and_replaceable():
    with pytest.raises(ConfigError):
        MotorParams(**{**TABLE3_MOTOR.__dict__, "R": -1.0})
    with pytest.raises(ConfigError):
        MotorParams(**{**TABLE3_MOTOR.__dict__, "tau_m_max": 0.5})
    stronger = MotorParams(**{**TABLE3_MOTOR.__dict__, "tau_m_max": 6.66})
    a = optimize_mass(50.0)
    b = optimize_mass(50.0, DesignSettings(motor=stronger))
    assert b.gap_radius_m < a.gap_radius_m  # a stronger motor family allows a lighter design


# --------------------------------------------------------------------------- closed forms


def _motor(r=NOMINAL_R):
    m = scale_motor(TABLE3_MOTOR, r)
    return m, {k: float(getattr(m, k)) for k in ("J_m", "b_m", "k_t", "k_b", "R", "L")}


def _torque_loop_ss(p, n, gain, k_c, with_inductance):
    """Eq. 3–5 with V = K(τ_r − τ_a), θ_h = 0, b_c = 0; output τ_a = k_c θ_m / n."""
    J, b, kt, kb, R, L = (p[k] for k in ("J_m", "b_m", "k_t", "k_b", "R", "L"))
    if with_inductance:  # x = [I, θ_m, ω_m]
        A = [
            [-R / L, -gain * k_c / (n * L), -kb / L],
            [0, 0, 1],
            [kt / J, -k_c / (n**2 * J), -b / J],
        ]
        return control.ss(A, [[gain / L], [0], [0]], [[0, k_c / n, 0]], [[0]])
    A = [[0, 1], [-(kt * gain * k_c / (R * n) + k_c / n**2) / J, -(kt * kb / R + b) / J]]
    return control.ss(A, [[0], [kt * gain / (R * J)]], [[k_c / n, 0]], [[0]])


@pytest.mark.parametrize("r, n", [(0.039, 9.0), (0.025, 13.0), (0.06, 4.0)])
def test_eq6_and_eq8_match_a_state_space_model_of_eq3_to_5(r, n):
    m, p = _motor(r)
    gain, k_c = DEFAULT.controller_gain, DEFAULT.stiffness
    num, a2, a1, a0 = (float(x) for x in torque_loop_coefficients(m, n, gain, k_c))
    sys0 = _torque_loop_ss(p, n, gain, k_c, with_inductance=False)
    tf0 = control.ss2tf(sys0)
    den = np.asarray(tf0.den[0][0]) * a2  # make monic coefficients comparable
    assert den == pytest.approx([a2, a1, a0], rel=1e-9)
    assert float(control.dcgain(sys0)) == pytest.approx(num / a0, rel=1e-9)
    omega_n = float(natural_frequency(m, n, gain, k_c))
    assert math.sqrt(np.prod(np.abs(sys0.poles()))) == pytest.approx(omega_n, rel=1e-9)
    # With the winding inductance back in (Eq. 6 drops it) the DC gain is unchanged and the
    # step response moves by a few per cent: L/R (0.78 ms at 39 mm) is well below the
    # mechanical time constants, less so for large motors at low n.
    sys1 = _torque_loop_ss(p, n, gain, k_c, with_inductance=True)
    assert float(control.dcgain(sys1)) == pytest.approx(num / a0, rel=1e-9)
    t = np.linspace(0, 0.5, 5001)
    y0 = control.step_response(sys0, t).outputs
    y1 = control.step_response(sys1, t).outputs
    assert np.max(np.abs(y1 - y0)) < 0.05 * num / a0


def test_k_c_calibration_puts_the_nominal_design_at_40_hz():
    m, _ = _motor()
    f = float(natural_frequency(m, NOMINAL_N, DEFAULT.controller_gain, DEFAULT.stiffness))
    assert f / (2 * math.pi) == pytest.approx(40.0, rel=1e-12)
    assert float(evaluate(DEFAULT, NOMINAL_R, NOMINAL_N).omega_n_hz) == pytest.approx(40.0)


def test_eq7_dc_speed_matches_a_free_running_state_space_model():
    for r, n in ((0.039, 9.0), (0.02, 12.0)):
        m, p = _motor(r)
        J, b, kt, kb, R, L = (p[k] for k in ("J_m", "b_m", "k_t", "k_b", "R", "L"))
        sys = control.ss([[-R / L, -kb / L], [kt / J, -b / J]], [[1 / L], [0]], [[0, 1 / n]], [[0]])
        expected = float(dc_output_speed(m, n))
        assert 48.0 * float(control.dcgain(sys)) == pytest.approx(expected, rel=1e-9)
        final = control.step_response(sys * 48.0, np.linspace(0, 3, 3001)).outputs[-1]
        assert final == pytest.approx(expected, rel=1e-3)


def _backdrive_ss(p, n, k_c):
    """Eq. 3–5 unpowered (V = 0), input θ_h, output τ_b = k_c(θ_m/n − θ_h)."""
    J, b, kt, kb, R, L = (p[k] for k in ("J_m", "b_m", "k_t", "k_b", "R", "L"))
    A = [[-R / L, 0, -kb / L], [0, 0, 1], [kt / J, -k_c / (n**2 * J), -b / J]]
    return control.ss(A, [[0], [0], [k_c / (n * J)]], [[0, k_c / n, 0]], [[-k_c]])


@pytest.mark.parametrize("r, n", [(0.039, 9.0), (0.0249, 12.87)])
def test_eq9_backdrive_matches_a_simulated_forced_response(r, n):
    m, p = _motor(r)
    k_c = DEFAULT.stiffness
    sys = _backdrive_ss(p, n, k_c)
    # Frequency response: Eq. 9 drops L; at gait harmonics the difference is < 1 %.
    w = NORMATIVE_KNEE_FLEXION.angular_frequencies
    exact = np.array([complex(sys(1j * wi)) for wi in w])
    assert np.abs(backdrive_gain(m, n, k_c, w) / exact - 1) == pytest.approx(0, abs=0.01)
    # Time domain: simulate the 1 Hz knee trajectory to steady state.
    dt, cycles = 2e-4, 6
    t = np.arange(0, cycles, dt)
    theta = NORMATIVE_KNEE_FLEXION.angle(t)
    x0 = [0.0, n * theta[0], n * float(NORMATIVE_KNEE_FLEXION.velocity(0.0))]
    tau = control.forced_response(sys, t, theta, X0=x0).outputs
    last = tau[t >= cycles - 1]
    harmonics = backdrive_harmonics(m, n, k_c, NORMATIVE_KNEE_FLEXION)
    assert float(backdrive_rms(harmonics)) == pytest.approx(np.sqrt(np.mean(last**2)), rel=0.01)
    assert float(backdrive_peak(harmonics)) == pytest.approx(np.max(np.abs(last)), rel=0.01)


def test_knee_trajectory_fit_round_trips_and_looks_like_normal_gait():
    traj = NORMATIVE_KNEE_FLEXION
    cycle = traj.angle(np.arange(200) / 200.0)
    refit = KneeTrajectory.from_cycle(cycle, frequency_hz=1.0, harmonics=6)
    assert refit.amplitudes_rad == pytest.approx(traj.amplitudes_rad, abs=1e-9)
    assert np.degrees(cycle.min()) == pytest.approx(-1.0, abs=1.5)
    assert np.degrees(cycle.max()) == pytest.approx(62.0, abs=1.5)
    t = np.linspace(0, 1, 20001)
    assert traj.velocity(t[1:-1]) == pytest.approx(np.gradient(traj.angle(t), t)[1:-1], abs=1e-3)
    with pytest.raises(ConfigError):
        KneeTrajectory(frequency_hz=0.0, mean_rad=0.0, amplitudes_rad=(0.1,), phases_rad=(0.0,))


@settings(max_examples=40, deadline=None)
@given(r=st.floats(0.006, 0.11), n=st.floats(1.0, 29.0))
def test_table4_trends_that_the_solver_relies_on(r, n):
    """τ_a,max ∝ n; speed, bandwidth get worse and backdrive grows as n rises (Table 4)."""
    lo, hi = evaluate(DEFAULT, r, n), evaluate(DEFAULT, r, n * 1.05)
    assert float(hi.tau_a_max) == pytest.approx(1.05 * float(lo.tau_a_max))
    assert float(hi.omega_max) == pytest.approx(float(lo.omega_max) / 1.05)
    assert float(hi.omega_n_hz) < float(lo.omega_n_hz)
    assert float(hi.tau_b) > float(lo.tau_b)
    assert float(lo.mass_kg) == pytest.approx(float(hi.mass_kg))  # n does not change mass
    grid = evaluate(DEFAULT, np.array([[r], [r]]), np.array([[n, n * 1.05]]))
    assert grid.tau_b[0, 1] == pytest.approx(float(hi.tau_b))


# --------------------------------------------------------------------------- optimum


def test_50kg_optimum_sits_on_the_torque_and_backdrive_contours():
    design = optimize_mass(50.0)
    assert design.feasible and design.refined
    values = evaluate(DEFAULT, design.gap_radius_m, design.gear_ratio)
    req = requirements_for_mass(50.0, DEFAULT)
    assert float(values.tau_a_max) >= req.tau_a_req * (1 - 1e-9)
    assert float(values.tau_a_max) == pytest.approx(req.tau_a_req, rel=0.05)
    assert float(values.tau_b) <= req.tau_b_req * (1 + 1e-9)
    assert float(values.tau_b) == pytest.approx(req.tau_b_req, rel=0.05)
    assert {"torque", "backdrive"} <= set(design.active)
    margins = values.margins(req)
    assert all(float(margins[name]) > -1e-9 for name in CONSTRAINTS)


def test_optimum_is_the_lightest_feasible_point():
    design = optimize_mass(50.0)
    req = requirements_for_mass(50.0, DEFAULT)
    r = np.linspace(design.gap_radius_m * 0.9, design.gap_radius_m * (1 - 1e-4), 60)[:, None]
    n = np.linspace(1.0, 30.0, 2901)[None, :]
    margins = evaluate(DEFAULT, r, n).margins(req)
    feasible = np.logical_and.reduce([margins[name] >= 0 for name in CONSTRAINTS])
    assert not feasible.any()
    # ...and it refines the coarse grid's answer: lighter, by at most two cells (the feasible
    # band of n is thin near the optimum, so the grid can miss it by one row).
    grid = evaluate_grid(DEFAULT)
    rows = np.flatnonzero(grid.feasible(req).any(axis=1))
    step = grid.gap_radius_m[1] - grid.gap_radius_m[0]
    coarse = grid.gap_radius_m[rows[0]]
    assert coarse - 2 * step <= design.gap_radius_m <= coarse


def test_optimal_gap_radius_rises_monotonically_with_body_mass(sweep_10_100):
    radii = [d.gap_radius_m for d in sweep_10_100]
    assert all(d.feasible for d in sweep_10_100)
    assert np.all(np.diff(radii) > 0)
    masses = [d.mass_kg for d in sweep_10_100]
    assert np.all(np.diff(masses) > 0)


def test_optimal_gear_ratio_rises_then_falls(sweep_10_100):
    masses = np.array([d.body_mass_kg for d in sweep_10_100])
    ratios = np.array([d.gear_ratio for d in sweep_10_100])
    peak = int(np.argmax(ratios))
    assert 15.0 <= masses[peak] <= 45.0
    assert np.all(np.diff(ratios[: peak + 1]) > 0)
    assert np.all(np.diff(ratios[peak:]) < 0)
    assert ratios[0] < ratios[peak] and ratios[-1] < ratios[peak]


def test_nominal_design_is_feasible_for_45kg():
    req = requirements_for_mass(45.0, DEFAULT)
    margins = evaluate(DEFAULT, NOMINAL_R, NOMINAL_N).margins(req)
    assert {name: float(margins[name]) >= 0 for name in CONSTRAINTS} == dict.fromkeys(
        CONSTRAINTS, True
    )
    # The paper's quoted 30 N·m peak (9 × 3.33) is what the default torque model gives.
    assert float(evaluate(DEFAULT, NOMINAL_R, NOMINAL_N).tau_a_max) == pytest.approx(29.97)


def test_peak_backdrive_metric_is_available_and_stricter():
    rms = backdrive_torque(DEFAULT, NOMINAL_R, NOMINAL_N, "rms")
    peak = backdrive_torque(DEFAULT, NOMINAL_R, NOMINAL_N, "peak")
    assert float(peak) > float(rms)
    strict = optimize_mass(50.0, DesignSettings(backdrive_metric="peak"))
    assert strict.feasible and strict.gear_ratio < optimize_mass(50.0).gear_ratio
    assert strict.backdrive_peak_nm == pytest.approx(4.0, rel=1e-6)


def test_infeasible_requirements_name_the_constraint():
    design = optimize_mass(45.0, DesignSettings(omega_n_req_hz=400.0))
    assert not design.feasible
    assert "bandwidth" in design.message and "45 kg" in design.message
    tiny = optimize_mass(100.0, DesignSettings(gap_radius_bounds_m=(0.005, 0.008)))
    assert not tiny.feasible and "torque" in tiny.message


def test_full_sweep_gives_a_refined_feasible_design_per_mass():
    # Speed is measured by `exo bench` (deploy/bench/suite.py times this very sweep), not here.
    masses = np.arange(10.0, 100.5, 1.0)
    designs = sweep(masses)
    assert len(designs) == 91 and all(d.feasible and d.refined for d in designs)
    assert [d.body_mass_kg for d in designs] == pytest.approx(masses.tolist())
    assert all({"torque"} <= set(d.active) for d in designs)


# --------------------------------------------------------------------------- beyond the paper


def test_copper_loss_closed_form_matches_a_direct_integral():
    w, r, n = 45.0, 0.03, 11.0
    motor = scale_motor(TABLE3_MOTOR, r)
    t = np.linspace(0.0, 1.0, 20000, endpoint=False)
    traj = NORMATIVE_KNEE_FLEXION
    vel = traj.velocity(t)
    acc = np.gradient(vel, t[1] - t[0])
    assist = -assistance_peak(w) * normalised_knee_moment(100.0 * t)
    current = (assist / n + n * (motor.b_m * vel + motor.J_m * acc)) / motor.k_t
    direct = float(np.mean(motor.R * current**2))  # one 1 s cycle
    assert cycle_copper_loss(TABLE3_MOTOR, traj, w, r, n) == pytest.approx(direct, rel=2e-3)
    assert assistance_peak(45.0) == pytest.approx(required_torque(45.0) / 2)


def test_energy_objective_trades_mass_for_less_copper_loss():
    lightest = optimize_mass(45.0)
    budget = 1.3 * lightest.mass_kg
    frugal = optimize_mass(45.0, DesignSettings(objective="energy", max_actuator_mass_kg=budget))
    assert frugal.feasible and frugal.objective == "energy"
    # Copper loss per N·m falls with motor size (R/k_t² ∝ 1/r_g³), so the budget binds.
    assert frugal.mass_kg == pytest.approx(budget, rel=1e-3) and "mass_budget" in frugal.active
    assert frugal.gap_radius_m > lightest.gap_radius_m
    assert frugal.copper_loss_j < 0.6 * lightest.copper_loss_j
    # A bigger motor needs less gear for the torque; the drag term n²·b_m keeps n lower.
    assert frugal.gear_ratio < lightest.gear_ratio
    assert all(s.margin >= -1e-9 for s in frugal.constraints.values())
    # The least-loss point is a local minimum: nearby feasible points lose more.
    req = requirements_for_mass(45.0, DEFAULT)
    for dn in (-0.05, 0.05):
        r, n = frugal.gap_radius_m * (1 - 1e-4), frugal.gear_ratio + dn
        margins = evaluate(DEFAULT, r, n).margins(req)
        if all(float(m) >= 0 for m in margins.values()):
            loss = cycle_copper_loss(TABLE3_MOTOR, NORMATIVE_KNEE_FLEXION, 45.0, r, n)
            assert loss >= frugal.copper_loss_j * (1 - 1e-3)
    unbounded = optimize_mass(45.0, DesignSettings(objective="energy"))
    assert "gap_radius_max" in unbounded.active
    assert not optimize_mass(45.0, DesignSettings(max_actuator_mass_kg=0.2)).feasible


def test_sensitivity_varies_each_input_and_reports_the_active_set(tmp_path):
    rows = sensitivity(45.0)
    assert rows[0].parameter == "baseline" and rows[0].mass_change == 0.0
    by = {(row.parameter, row.factor): row for row in rows[1:]}
    assert set(by) == {(p, f) for p in ("k_c", "knee_amplitude", "v_max") for f in (0.8, 1.2)}
    assert by["k_c", 1.2].value == pytest.approx(1.2 * DEFAULT.stiffness)
    # A stiffer cuff or a bigger knee swing makes backdrive harder: heavier, lower n.
    for name in ("k_c", "knee_amplitude"):
        assert by[name, 1.2].design.mass_kg > rows[0].design.mass_kg > by[name, 0.8].design.mass_kg
        assert by[name, 1.2].design.gear_ratio < rows[0].design.gear_ratio
    # Softer: k_c·RMS(θ_h) drops below 4 N·m, backdrive cannot bind and speed takes over.
    assert set(by["k_c", 0.8].design.active) == {"torque", "speed"}
    # Neither the speed nor the voltage cap is active at 45 kg, so V_max does not matter.
    assert by["v_max", 0.8].design.gap_radius_m == pytest.approx(rows[0].design.gap_radius_m)
    out = tmp_path / "s.json"
    buffer = io.StringIO()
    assert (
        optimize_command(
            "45", out, None, sensitivity_table_wanted=True, console=Console(file=buffer, width=160)
        )
        == 0
    )
    table = buffer.getvalue()
    assert "Sensitivity" in table and "knee amp." in table
    payload = json.loads(out.read_text())
    assert len(payload["sensitivity"]) == 7
    assert payload["sensitivity"][1]["design"]["active"] == ["torque", "speed"]
    assert optimize_command("40:50:10", None, None, sensitivity_table_wanted=True) == 2
    assert optimize_command("45", None, None, objective="power") == 2


# --------------------------------------------------------------------------- CLI


@pytest.mark.parametrize(
    "spec, expected",
    [
        ("45", [45.0]),
        ("45:45:1", [45.0]),
        ("10:100:30", [10.0, 40.0, 70.0, 100.0]),
        (" 10 : 12 : 0.5 ", [10.0, 10.5, 11.0, 11.5, 12.0]),
        ("10:100:5", list(range(10, 101, 5))),
    ],
)
def test_mass_spec_parsing(spec, expected):
    assert parse_mass_spec(spec).tolist() == pytest.approx(expected)


@pytest.mark.parametrize(
    "spec",
    ["", "abc", "10:20", "10:20:0", "20:10:1", "10:20:-1", "5", "1e9", "10:100:5:1", "nan", "45kg"],
)
def test_bad_mass_spec_is_rejected(spec, capsys):
    with pytest.raises(ConfigError):
        parse_mass_spec(spec)
    assert optimize_command(spec, None, None) == 2
    assert "--mass" in capsys.readouterr().err


def test_cli_writes_json_plot_and_an_actuator_file_the_emulator_loads(tmp_path):
    out, fig, act = tmp_path / "r.json", tmp_path / "fig.png", tmp_path / "act.json"
    assert optimize_command("40:60:10", out, fig) == 0
    result = json.loads(out.read_text())
    assert [d["body_mass_kg"] for d in result["designs"]] == [40.0, 50.0, 60.0]
    fifty = result["designs"][1]
    assert set(fifty["active"]) >= {"torque", "backdrive"}
    assert fifty["constraints"]["torque"]["bound"] == pytest.approx(17.5, abs=0.05)
    assert result["model"]["k_c_nm_per_rad"] == pytest.approx(DEFAULT.stiffness)
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert optimize_command("45", None, None, act) == 0
    actuator = json.loads(act.read_text())
    assert set(actuator) == {
        "gap_radius_m",
        "gear_ratio",
        "k_c",
        "b_c",
        *ACTUATOR_FILE_KEYS.values(),
    }
    assert optimize_command("40:50:10", None, None, tmp_path / "x.json") == 2
    emulator = pytest.importorskip("services.motor_emul.actuator")
    params = emulator.ActuatorParams.from_json(act)
    design = optimize_mass(45.0)
    assert params.gap_radius_m == pytest.approx(design.gap_radius_m)
    assert params.gear_ratio == pytest.approx(design.gear_ratio)
    # The emulator's current limit delivers the n·τ_m,max the torque constraint assumed,
    # and the file carries the emulator's own cuff unless asked for the optimiser's.
    assert params.torque_limit_nm == pytest.approx(design.constraints["torque"].value)
    assert params.k_c == EMULATOR_K_C_NM_PER_RAD == emulator.DEFAULT_K_C_NM_PER_RAD
    assert optimize_command("45", None, None, act, emit_coupling="optimizer") == 0
    assert emulator.ActuatorParams.from_json(act).k_c == pytest.approx(DEFAULT.stiffness)


# --------------------------------------------------------------------------- node


def test_config_defaults_match_the_cli_defaults():
    assert settings_from_config(OptimizerConfig()) == DEFAULT
    custom = settings_from_config(OptimizerConfig(backdrive_metric="peak", k_c_nm_per_rad=20.0))
    assert custom.backdrive_metric == "peak" and custom.stiffness == 20.0


def test_query_parameters_are_parsed_strictly():
    assert parse_parameters("mass=45") == 45.0
    assert parse_parameters(" mass = 50.5 ") == 50.5
    for bad in ("", "mass", "mass=abc", "mass=inf", "m=45", "mass=45;mass=46", "mass=45;x=1"):
        with pytest.raises(ConfigError):
            parse_parameters(bad)


def test_responder_caches_and_reports_errors_as_json():
    responder = DesignResponder(DEFAULT, cache_size=4)
    ok, payload = responder.respond("mass=45")
    assert ok and json.loads(payload)["body_mass_kg"] == 45.0
    assert responder.respond("mass=45.0") == (True, payload)
    assert responder.design_json.cache_info().hits == 1
    ok, payload = responder.respond("mass=2")
    error = json.loads(payload)
    assert not ok and error["error"] == "bad_parameters" and "2" in error["message"]


def test_queryable_answers_over_loopback_zenoh():
    a_ep, b_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    server_conf = ExoConfig(zenoh=ZenohConfig(listen=[a_ep], connect=[b_ep]))
    client_conf = ExoConfig(zenoh=ZenohConfig(listen=[b_ep], connect=[a_ep]))
    responder = DesignResponder(DEFAULT, cache_size=8)
    with (
        NodeRuntime("optimizer", server_conf, handle_signals=False) as server,
        NodeRuntime("client", client_conf, handle_signals=False) as client,
    ):
        queryable = server.session.declare_queryable(
            DEVICE_KEYS.optimizer_design, responder.on_query
        )
        server.ready()
        assert not client.wait_for_peers(["optimizer"], timeout_s=10)
        replies: dict[str, list] = {}

        def ask(params: str) -> None:
            replies[params] = list(
                client.session.get(f"{DEVICE_KEYS.optimizer_design}?{params}", timeout=5.0)
            )

        threads = [threading.Thread(target=ask, args=(p,)) for p in ("mass=50", "mass=oops")]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(10)
        assert wait_until(lambda: len(replies) == 2, 5)
        good, bad = replies["mass=50"], replies["mass=oops"]
        assert len(good) == 1 and good[0].ok is not None
        design = json.loads(good[0].ok.payload.to_bytes())
        assert design["feasible"] and {"torque", "backdrive"} <= set(design["active"])
        assert len(bad) == 1 and bad[0].err is not None
        assert json.loads(bad[0].err.payload.to_bytes())["error"] == "bad_parameters"
        queryable.undeclare()


def test_the_node_loads_its_solver_only_when_a_design_is_asked_for():
    lazy = LazyResponder(settings_from_config(OptimizerConfig()), cache_size=4)
    assert lazy.metrics()["solver_loaded"] is False
    assert lazy.metrics()["answered"] == 0
    ok, payload = lazy.responder().respond("mass=45")
    assert ok and json.loads(payload)["body_mass_kg"] == 45.0
    assert lazy.responder() is lazy.responder()  # built once
    assert lazy.metrics()["solver_loaded"] is True and lazy.metrics()["answered"] == 1


def test_the_emulator_backdrive_model_drops_only_the_electrical_damping():
    from exolink.actuator_profile import load_profile
    from services.optimizer.model import TABLE3_MOTOR, motor_from_profile, scale_motor

    assert motor_from_profile(load_profile("table3").parameters) == TABLE3_MOTOR
    m = scale_motor(TABLE3_MOTOR, 0.039)
    n, k_c = 9.0, 172.0
    w = 2 * np.pi * np.array([1.0, 3.0, 10.0])
    s = 1j * w
    # Winding open: the rotor's own inertia and damping in series with k_c.
    rotor = n**2 * s * (TABLE3_MOTOR.J_m * s + TABLE3_MOTOR.b_m)
    expected = -k_c * rotor / (rotor + k_c)
    assert np.allclose(backdrive_gain(m, n, k_c, w, "emulator"), expected, rtol=1e-12)
    # Shorted (Eq. 9 as written) is larger by the back-EMF's damping.
    assert np.all(np.abs(backdrive_gain(m, n, k_c, w)) > np.abs(expected))


def test_the_backdrive_model_setting_is_checked():
    with pytest.raises(ConfigError, match="backdrive_model"):
        DesignSettings(backdrive_model="wet")  # type: ignore[arg-type]
