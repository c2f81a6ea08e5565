"""Bench characterisation of the emulator against the paper's analytic model and figures.

Voltage-step stall current, L/R and the Eq. 7 no-load speed are tested on the plant in
test_motor_physics.py; here: the Eq. 6 torque loop, the chirp bandwidth, the backdrive RMS.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from offline.motor_emul.characterise import (
    backdrive_rms,
    eq6_closed_loop,
    eq6_transfer_function,
    torque_chirp_bandwidth,
)
from services.motor_emul.actuator import ActuatorParams

NOMINAL = ActuatorParams.from_table3()


def test_eq6_transfer_function_is_the_documented_interpretation() -> None:
    # DC gain n·k_t·K/(R + K·k_t·n): the loop's steady-state torque ratio, independent of k_c.
    p = NOMINAL
    for gain in (0.5, 1.0, 3.0):
        tf = eq6_transfer_function(p, gain)
        n_kt_k = p.gear_ratio * p.k_t * gain
        assert float(np.real(tf.dcgain())) == pytest.approx(n_kt_k / (p.r_ohm + n_kt_k))


@pytest.mark.parametrize("gain", [0.5, 1.0, 2.0])
def test_voltage_torque_loop_on_emulator_physics_matches_eq6(gain: float) -> None:
    # Eq. 6 neglects L. With L → 0 the emulator's plant under V = K(τ_r − τ_a) matches it
    # to 0.5 % of the final value, and with Table 3's L it matches the third-order
    # transfer function that keeps L to 1 %. Against the paper's L = 0 form with the real
    # L the transient differs by up to 20 % (L/R = 0.78 ms is not small against the
    # loop's 2.4 ms slow pole) while the final value still matches to 0.1 %.
    tiny_l = dataclasses.replace(NOMINAL, l_h=1e-7)
    ideal = eq6_closed_loop(tiny_l, gain, model="eq6", dt_s=1e-6, duration_s=0.01)
    assert ideal.relative_error < 0.005
    full = eq6_closed_loop(NOMINAL, gain, model="full")
    assert full.relative_error < 0.01
    paper = eq6_closed_loop(NOMINAL, gain, model="eq6")
    assert paper.relative_error < 0.20
    assert paper.simulated_nm[-1] == pytest.approx(paper.predicted_nm[-1], rel=1e-3)


def test_torque_chirp_bandwidth_at_16_nm_is_reported_near_the_papers_40_hz() -> None:
    result = torque_chirp_bandwidth(amplitude_nm=16.0)
    # Figure for docs/can.md (paper: 40.2 Hz at 16 N·m).
    print(
        f"chirp bandwidth at 16 N·m: {result.bandwidth_hz:.1f} Hz, "
        f"low-frequency gain {result.low_frequency_gain:.3f}"
    )
    assert 36.0 < result.bandwidth_hz < 46.0
    # Table 3's I_max = 7 A clips 16 N·m at k_t·n·I_max = 14.6 N·m: the gain drops a few %.
    assert result.peak_command_nm == pytest.approx(NOMINAL.torque_limit_nm, rel=1e-3)
    assert 0.9 < result.low_frequency_gain < 0.99
    # Clipping spreads harmonics across bands: a few % of ripple, no roll-off below 10 Hz.
    assert np.all(result.gain[result.frequencies_hz < 10.0] > 0.9)


def test_chirp_bandwidth_agrees_with_the_linear_model_when_not_clipped() -> None:
    from services.motor_emul.actuator import torque_mode_bandwidth_hz

    result = torque_chirp_bandwidth(
        dataclasses.replace(NOMINAL, i_max_a=14.4), amplitude_nm=16.0, duration_s=4.0
    )
    assert result.low_frequency_gain == pytest.approx(1.0, abs=0.01)
    assert result.bandwidth_hz == pytest.approx(torque_mode_bandwidth_hz(NOMINAL), rel=0.05)


def test_backdrive_rms_over_ten_unpowered_strides_at_1_mps() -> None:
    result = backdrive_rms(speed_mps=1.0, strides=10)
    print(
        f"backdrive RMS {result.rms_nm:.2f} N·m (peak {result.peak_nm:.2f}) over "
        f"{result.strides} strides, knee velocity RMS {result.knee_velocity_rms_rad_s:.2f}"
    )
    assert result.strides == 10 and 8.0 < result.duration_s < 13.0
    # Table 3's b_m dominates: τ_a ≈ −n²·b_m·θ̇_h at gait frequencies (inertia adds little).
    viscous = NOMINAL.output_damping * result.knee_velocity_rms_rad_s
    assert result.rms_nm == pytest.approx(viscous, rel=0.1)
    assert result.rms_nm > 0.30  # the paper's measured 0.30 N·m: our Table 3 b_m is ~10× more
    # Without b_m only the reflected inertia remains and the figure falls far below.
    light = backdrive_rms(dataclasses.replace(NOMINAL, b_m=0.0), speed_mps=1.0, strides=10)
    assert light.rms_nm < 0.2 * result.rms_nm
    assert math.isfinite(light.rms_nm)
