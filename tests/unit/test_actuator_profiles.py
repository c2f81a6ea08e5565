"""Actuator profiles: shipped as data, chosen in config, fitted by `exo emulator calibrate`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from exolink.actuator_profile import (
    PROFILE_DIR,
    load_profile,
    profile_from_dict,
    shipped_profiles,
)
from exolink.config import load_config
from exolink.errors import ConfigError
from exolink.firmware_variants import ranges_for_firmware
from offline.motor_emul.calibrate import (
    Target,
    Targets,
    UnreachableTargets,
    calibrate,
    emulator_figure,
    load_targets,
)
from offline.motor_emul.cli import emulator_app
from services.motor_emul.actuator import ActuatorParams, actuator_from_config
from services.motor_emul.core import MotorEmulatorCore
from services.motor_emul.firmware import FirmwareConfig

MEASURED_TARGETS = PROFILE_DIR / "zhang2023-measured.targets.json"


def test_both_profiles_ship_and_table3_is_the_table_as_printed():
    assert {"table3", "zhang2023-measured"} <= set(shipped_profiles())
    printed = {
        "gap_radius_m": 0.039,
        "gear_ratio": 9.0,
        "j_m": 8.05e-6,
        "b_m": 0.01,
        "k_t": 0.232,
        "k_b": 0.04,
        "r_ohm": 0.94,
        "l_h": 7.3e-4,
        "v_max": 48.0,
        "i_max_a": 7.0,
        "tau_m_nominal_nm": 1.22,
        "tau_m_max_nm": 3.33,
        "motor_mass_kg": 0.566,
        "k_c": 172.0,
        "b_c": 0.0,
    }
    assert load_profile("table3").parameters == printed
    assert dataclasses.asdict(ActuatorParams.from_table3()) == printed


@settings(max_examples=40, deadline=None)
@given(
    gap_radius=st.floats(min_value=0.01, max_value=0.1),
    gear_ratio=st.floats(min_value=2.0, max_value=20.0),
)
def test_a_profile_scales_with_table3s_laws(gap_radius, gear_ratio):
    scaled = ActuatorParams.from_profile(load_profile("table3"), gap_radius, gear_ratio)
    s = gap_radius / 0.039
    # Table 3: ∝ r_g (mass, k_t, I_max), r_g³ (J_m), 1/r_g (k_b, R, L), r_g² (τ_m);
    # b_m, V_max and the coupling do not scale; the gear ratio is the one asked for.
    assert scaled.gear_ratio == gear_ratio
    assert scaled.j_m == pytest.approx(8.05e-6 * s**3, rel=1e-12)
    assert scaled.k_t == pytest.approx(0.232 * s, rel=1e-12)
    assert scaled.i_max_a == pytest.approx(7.0 * s, rel=1e-12)
    assert scaled.motor_mass_kg == pytest.approx(0.566 * s, rel=1e-12)
    assert scaled.r_ohm == pytest.approx(0.94 / s, rel=1e-12)
    assert scaled.k_b == pytest.approx(0.04 / s, rel=1e-12)
    assert scaled.l_h == pytest.approx(7.3e-4 / s, rel=1e-12)
    assert scaled.tau_m_max_nm == pytest.approx(3.33 * s**2, rel=1e-12)
    assert (scaled.b_m, scaled.v_max, scaled.k_c, scaled.b_c) == (0.01, 48.0, 172.0, 0.0)


def test_the_configured_profile_is_what_the_emulator_runs():
    config = load_config(overrides=["motor_emul.actuator_profile=zhang2023-measured"])
    params = actuator_from_config(config.motor_emul)
    measured = load_profile("zhang2023-measured").parameters
    assert params.b_m == measured["b_m"] and params.k_c == measured["k_c"]
    core = MotorEmulatorCore.from_config(config.motor_emul, ranges_for_firmware("ak80-9-v1"))
    assert core.motor("right").params == params
    # The coupling overrides still apply on top of a profile.
    stiff = load_config(
        overrides=["motor_emul.actuator_profile=zhang2023-measured", "motor_emul.k_c_nm_per_rad=90"]
    )
    assert actuator_from_config(stiff.motor_emul).k_c == 90.0


def test_an_unknown_profile_fails_when_the_config_loads():
    with pytest.raises(ConfigError, match="unknown actuator profile 'tabel3'.*table3"):
        load_config(overrides=["motor_emul.actuator_profile=tabel3"])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda raw: raw["parameters"].pop("b_m"), "missing \\['b_m'\\]"),
        (lambda raw: raw["parameters"].update(b_m=-1.0), "b_m must be >= 0"),
        (lambda raw: raw["parameters"].update(j_m=0.0), "j_m must be > 0"),
        (lambda raw: raw["parameters"].update(k_t="0.2"), "k_t must be a finite number"),
        (lambda raw: raw["parameters"].update(spring=1.0), "unknown keys \\['spring'\\]"),
        (lambda raw: raw.update(colour="red"), "unknown keys \\['colour'\\]"),
        (lambda raw: raw["firmware"].update(current_loop_bandwidth_hz=0), "must be a number > 0"),
    ],
)
def test_a_bad_profile_file_is_refused_with_the_reason(change, message):
    raw = json.loads((PROFILE_DIR / "table3.json").read_text())
    change(raw)
    with pytest.raises(ConfigError, match=message):
        profile_from_dict(raw, "mine.json")


def test_a_profile_file_round_trips(tmp_path: Path):
    profile = load_profile("zhang2023-measured")
    profile.write(tmp_path / "copy.json")
    again = load_profile(str(tmp_path / "copy.json"))
    assert again.parameters == profile.parameters and again.firmware == profile.firmware


def test_the_shipped_measured_profile_meets_its_targets_on_the_emulator():
    profile = load_profile("zhang2023-measured")
    params = ActuatorParams.from_profile(profile)
    firmware = FirmwareConfig(
        current_loop_bandwidth_hz=profile.firmware["current_loop_bandwidth_hz"]
    )
    spec = load_targets(MEASURED_TARGETS)
    for target in spec.targets:
        figure = emulator_figure(target, params, firmware)
        assert figure == pytest.approx(target.value, rel=spec.tolerance), target.label
    # Table 3's parameters that the measurements do not contradict are kept.
    table3 = load_profile("table3").parameters
    changed = {k for k in table3 if table3[k] != profile.parameters[k]}
    assert changed == set(spec.free) == {"b_m", "k_c"}


def test_the_shipped_measured_profile_is_what_calibrate_makes_of_its_targets_file():
    result = calibrate(load_targets(MEASURED_TARGETS))
    shipped = load_profile("zhang2023-measured").parameters
    for name in result.targets.free:
        assert result.profile.parameters[name] == pytest.approx(shipped[name], rel=5e-3), name
    sensitivity = {p.name: p.sensitivity for p in result.parameters}
    # Backdrive is b_m's figure (RMS ∝ b_m once the reflected damping dominates), the
    # bandwidth mostly k_c's: the two figures separate the two parameters.
    assert sensitivity["b_m"]["backdrive_rms_nm at 1 m/s"] == pytest.approx(1.0, abs=0.1)
    assert abs(sensitivity["k_c"]["backdrive_rms_nm at 1 m/s"]) < 0.05
    assert sensitivity["k_c"]["bandwidth_hz at 16 N·m"] > 0.3


def _analytic_targets(params: ActuatorParams, free: list[str]) -> Targets:
    firmware = FirmwareConfig()
    targets = [
        Target(kind="free_speed_rad_s", value=1.0, voltage_v=48.0),
        Target(kind="stall_current_a", value=1.0, voltage_v=24.0),
    ]
    measured = [
        t.model_copy(update={"value": emulator_figure(t, params, firmware)}) for t in targets
    ]
    return Targets(name="bench", free=free, targets=measured)


@settings(max_examples=10, deadline=None)
@given(
    b_m=st.floats(min_value=1e-4, max_value=0.05),
    r_ohm=st.floats(min_value=0.3, max_value=3.0),
)
def test_calibrate_recovers_the_parameters_that_made_the_figures(b_m, r_ohm):
    truth = dataclasses.replace(ActuatorParams.from_table3(), b_m=b_m, r_ohm=r_ohm)
    result = calibrate(_analytic_targets(truth, ["b_m", "r_ohm"]))
    assert result.profile.parameters["b_m"] == pytest.approx(b_m, rel=1e-3)
    assert result.profile.parameters["r_ohm"] == pytest.approx(r_ohm, rel=1e-4)
    assert all(abs(r.relative) < 1e-4 for r in result.residuals)


def test_calibrate_refuses_a_figure_no_parameter_reaches():
    # With b_m → 0 the free speed tends to V/(n·k_b) = 133 rad/s: 500 is out of reach.
    spec = Targets(
        name="fast",
        free=["b_m"],
        targets=[Target(kind="free_speed_rad_s", value=500.0, voltage_v=48.0)],
    )
    with pytest.raises(UnreachableTargets, match=r"free_speed_rad_s at 48 V 500 wanted, 13\d"):
        calibrate(spec)


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (
            {
                "free": ["b_m", "k_c"],
                "targets": [{"kind": "stall_current_a", "value": 5, "voltage_v": 4}],
            },
            "cannot fix 2 free parameters",
        ),
        (
            {"free": ["b_m"], "targets": [{"kind": "stall_current_a", "value": 5, "voltage_v": 4}]},
            "no free parameter moves stall_current_a",
        ),
        (
            {
                "free": ["mass"],
                "targets": [{"kind": "stall_current_a", "value": 5, "voltage_v": 4}],
            },
            "cannot fit \\['mass'\\]",
        ),
        (
            {
                "free": ["b_m"],
                "targets": [{"kind": "backdrive_rms_nm", "value": 0.3, "voltage_v": 4}],
            },
            "takes speed_mps",
        ),
        (
            {
                "free": ["b_m"],
                "targets": [{"kind": "backdrive_rms_nm", "value": -1, "speed_mps": 1}],
            },
            "greater than 0",
        ),
    ],
)
def test_a_bad_targets_file_is_refused_with_the_reason(tmp_path: Path, raw, message):
    path = tmp_path / "targets.json"
    path.write_text(json.dumps({"name": "x", **raw}))
    with pytest.raises(ConfigError, match=message):
        load_targets(path)


def test_the_cli_fits_prints_and_writes_a_loadable_profile(tmp_path: Path):
    truth = dataclasses.replace(ActuatorParams.from_table3(), b_m=2e-3, r_ohm=1.2)
    spec = _analytic_targets(truth, ["b_m", "r_ohm"])
    targets = tmp_path / "bench.targets.json"
    targets.write_text(spec.model_dump_json())
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(
        emulator_app, ["calibrate", "--targets", str(targets), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "∂ln y/∂ln p" in result.output and "residual" in result.output
    profile = load_profile(str(out))
    assert profile.parameters["b_m"] == pytest.approx(2e-3, rel=1e-3)
    assert profile.provenance["kind"] == "fitted"
    config = load_config(overrides=[f"motor_emul.actuator_profile={out}"])
    assert actuator_from_config(config.motor_emul).r_ohm == pytest.approx(1.2, rel=1e-4)


def test_the_cli_says_why_a_targets_file_is_bad(tmp_path: Path):
    targets = tmp_path / "t.json"
    targets.write_text("{not json")
    result = CliRunner().invoke(
        emulator_app, ["calibrate", "--targets", str(targets), "--out", str(tmp_path / "o.json")]
    )
    assert result.exit_code == 2
    assert "cannot read targets file" in result.output
    assert not (tmp_path / "o.json").exists()


def test_the_torque_loop_takes_its_gains_and_feed_forward_from_the_profile(tmp_path: Path):
    table3 = load_config(overrides=["motor_emul.actuator_profile=table3"]).torque
    assert (table3.kp, table3.ki, table3.kd) == (0.5, 200.0, 0.0)
    assert table3.velocity_ff_nms_per_rad == pytest.approx(81 * 0.01)
    assert table3.coupling_stiffness_nm_per_rad == 172.0
    config = load_config(overrides=["motor_emul.actuator_profile=zhang2023-measured"])
    profile = load_profile("zhang2023-measured")
    p = profile.parameters
    assert {k: getattr(config.torque, k) for k in ("kp", "ki", "kd")} == profile.controller
    assert config.torque.velocity_ff_nms_per_rad == pytest.approx(81 * p["b_m"])
    assert config.torque.inertia_ff_kgm2 == pytest.approx(81 * p["j_m"])
    assert config.torque.coupling_stiffness_nm_per_rad == p["k_c"]
    # A setting given explicitly wins, including 0 (the term off).
    mine = load_config(
        overrides=[
            "motor_emul.actuator_profile=zhang2023-measured",
            "torque.ki=42",
            "torque.velocity_ff_nms_per_rad=0",
        ]
    ).torque
    assert mine.ki == 42.0 and mine.kp == profile.controller["kp"]
    assert mine.velocity_ff_nms_per_rad == 0.0
    assert load_config().motor_emul.actuator_profile == "zhang2023-measured"  # the default
    # A bare parameter file brings its own feed-forward but no tuning: table3's gains.
    bare = tmp_path / "bare.json"
    ActuatorParams.from_profile(profile).to_json(bare)
    from_file = load_config(overrides=[f"motor_emul.actuator_file={bare}"]).torque
    assert (from_file.kp, from_file.ki) == (0.5, 200.0)
    assert from_file.coupling_stiffness_nm_per_rad == p["k_c"]


def test_a_profile_with_unknown_controller_gains_is_refused():
    raw = json.loads((PROFILE_DIR / "table3.json").read_text())
    raw["controller"]["kq"] = 1.0
    with pytest.raises(ConfigError, match="unknown controller keys \\['kq'\\]"):
        profile_from_dict(raw, "mine.json")


def _worst_tracking(overrides: list[str], scenario: str = "walk-1.0") -> tuple[float, bool]:
    from offline.lockstep import simulate_legs

    legs = simulate_legs(load_config(overrides=overrides), scenario, duration_s=10.0)
    assert set(legs) == {"left", "right"}
    faulted = any("FAULT" in leg.states for leg in legs.values())
    return max(leg.tracking_error_pct() for leg in legs.values()), faulted


@pytest.mark.parametrize("scenario", ["walk-1.0", "walk-2.0"])
def test_lockstep_on_the_measured_profile_tracks_with_the_profiles_own_gains(scenario):
    # At 2.0 m/s the soft coupling puts the exo 0.3 rad ahead of the knee: the range
    # check must judge the wearer's knee, or the legs FAULT (tracking then covers only
    # the time before the fault, so a FAULT fails this test whatever the figure).
    error, faulted = _worst_tracking(["motor_emul.actuator_profile=zhang2023-measured"], scenario)
    assert not faulted
    assert error < 2.0


def test_lockstep_on_the_measured_profile_oscillates_with_table3s_gains():
    # Why a profile carries its gains: table3's are unstable on the lightly damped plant.
    table3_gains = ["torque.kp=0.5", "torque.ki=200", "torque.kd=0"]
    error, _ = _worst_tracking(["motor_emul.actuator_profile=zhang2023-measured", *table3_gains])
    assert error > 50


def test_a_missing_actuator_file_fails_when_the_config_loads(tmp_path: Path):
    # The torque loop's feed-forward is read off the file, so nothing starts without it.
    with pytest.raises(ConfigError, match="cannot read actuator file"):
        load_config(overrides=[f"motor_emul.actuator_file={tmp_path / 'missing.json'}"])
