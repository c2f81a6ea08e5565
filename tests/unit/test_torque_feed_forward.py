"""The drag/inertia feed-forward and the calibration hand-shake of the torque core."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.can_codec import MitReply
from exolink.config import load_config
from exolink.messages import AssistState, GaitState, PhaseEstimate
from offline.lockstep import simulate, simulate_legs
from services.torque.controller import ControllerParams, LegController, LegInputs
from services.torque.feed_forward import FeedForwardParams, KneeMotionFeedForward

K_C = 172.0


def test_steady_knee_motion_is_fed_forward_as_drag():
    ff = KneeMotionFeedForward(FeedForwardParams(0.81, 0.0, K_C, 20.0))
    for i in range(500):
        ff.observe_torque(i * 1e-3, 2.0)
        ff.observe_velocity(i * 1e-3, 3.0)
    assert ff.torque_nm() == pytest.approx(0.81 * 3.0, rel=1e-6)


@settings(max_examples=30, deadline=None)
@given(amplitude=st.floats(0.5, 15.0), freq=st.floats(5.0, 80.0))
def test_coupling_deflection_is_not_mistaken_for_knee_motion(amplitude, freq):
    """The wearer holds still; the output moves only because the coupling deflects under
    an oscillating torque (θ̇_2 = τ̇_a/k_c). Feeding θ̇_2 forward would push that mode;
    the estimate of the wearer's velocity must stay near zero."""
    ff = KneeMotionFeedForward(FeedForwardParams(0.81, 0.0, K_C, 20.0))
    worst_raw, worst = 0.0, 0.0
    for i in range(1, 400):
        t = i * 1e-3
        torque = amplitude * math.sin(2 * math.pi * freq * t)
        deflection_rate = amplitude * 2 * math.pi * freq * math.cos(2 * math.pi * freq * t) / K_C
        ff.observe_torque(t, torque)
        ff.observe_velocity(t, deflection_rate)
        if i > 100:
            worst_raw = max(worst_raw, abs(deflection_rate))
            worst = max(worst, abs(ff.human_velocity_rad_s))
    assert worst < 0.25 * worst_raw + 1e-3


def _run(params: ControllerParams, states: list[GaitState]) -> list[float]:
    """Commands of one controller walked through ``states``, the knee moving at 4 rad/s."""
    ctl = LegController("right", params)
    ctl.enable(0.0)
    reply = MitReply(1, 0.0, 4.0, 0.0, 30)
    commands, t = [], 0.0
    for state in [GaitState.WALKING] * 10 + states:
        t += 1e-3
        out = ctl.step(
            t,
            1e-3,
            LegInputs(
                phase=PhaseEstimate(phase_pct=12.0, state=state),
                phase_received_s=t,
                sensor_torque_nm=0.0,
                sensor_received_s=t,
                reply=reply,
                reply_received_s=t,
                output_velocity_rad_s=4.0,
            ),
        )
        commands.append(out.command_nm)
    return commands


def test_feed_forward_scales_with_the_fade():
    states = [GaitState.WALKING] * 400 + [GaitState.STANDING] * 200
    # No feedback, so the two differ by the knee-motion feed-forward alone (the
    # reference's own feed-forward, which the drag setting also scales, is off in both).
    plain = ControllerParams(
        fade_time_s=0.1,
        velocity_ff_nms_per_rad=0.0,
        kp=0.0,
        ki=0.0,
        max_rate_nm_per_s=1e6,
        reference_ff=False,
    )
    fed = ControllerParams(
        reference_ff=False,
        fade_time_s=0.1,
        velocity_ff_nms_per_rad=0.81,
        kp=0.0,
        ki=0.0,
        coupling_stiffness_nm_per_rad=K_C,
        max_rate_nm_per_s=1e6,
    )
    a, b = _run(plain, states), _run(fed, states)
    assert b[400] - a[400] == pytest.approx(0.81 * 4.0, rel=1e-3)  # fully assisting
    assert b[-1] == a[-1]  # faded out: the feed-forward adds nothing


def test_calibration_waits_for_the_torque_sensor():
    """The driver answers before the (separate) torque-sensor node is heard: leaving
    CALIBRATING then would fault on a stale sensor at the first STANDBY tick."""
    ctl = LegController("right", ControllerParams(calibration_timeout_s=0.5))
    ctl.enable(0.0)
    reply = MitReply(1, 0.0, 0.0, 0.0, 30)
    t = 0.0
    ctl.step(t, 1e-3, LegInputs())
    for _ in range(50):
        t += 1e-3
        ctl.step(t, 1e-3, LegInputs(reply=reply, reply_received_s=t))
    assert ctl.state == AssistState.CALIBRATING
    t += 1e-3
    ctl.step(
        t,
        1e-3,
        LegInputs(reply=reply, reply_received_s=t, sensor_torque_nm=0.0, sensor_received_s=t),
    )
    assert ctl.state == AssistState.STANDBY
    for _ in range(5):
        t += 1e-3
        ctl.step(
            t,
            1e-3,
            LegInputs(reply=reply, reply_received_s=t, sensor_torque_nm=0.0, sensor_received_s=t),
        )
    assert ctl.state == AssistState.STANDBY


def test_a_missing_torque_sensor_faults_calibration():
    ctl = LegController("right", ControllerParams(calibration_timeout_s=0.1))
    ctl.enable(0.0)
    reply = MitReply(1, 0.0, 0.0, 0.0, 30)
    t = 0.0
    for _ in range(200):
        t += 1e-3
        ctl.step(t, 1e-3, LegInputs(reply=reply, reply_received_s=t))
    assert ctl.state == AssistState.FAULT
    assert ctl.safety.events[-1].reason == "no torque-sensor reading"


def test_on_table3_the_knee_motion_feed_forward_lowers_tracking_error_with_bus_jitter():
    """Lock-step chain at 2 m/s with the true phase (the torque loop alone), 2-5 ms of
    reply delay: the feed-forward must help, not destabilise. It is Table 3's large drag
    (n²b_m 0.81) that it cancels; the measured profile's is ten times smaller."""

    def error(*overrides: str) -> float:
        config = load_config(overrides=["motor_emul.actuator_profile=table3", *overrides])
        return simulate(
            config, "walk-2.0", duration_s=5, reply_delay_ticks=(2, 5), oracle_phase=True
        ).tracking_error_pct()

    without = error("torque.velocity_ff_nms_per_rad=0", "torque.inertia_ff_kgm2=0")
    with_ff = error()
    assert with_ff < 0.75 * without, (with_ff, without)
    assert with_ff < 4.0


def test_the_reference_dynamics_feed_forward_is_the_rotor_moved_through_the_coupling():
    from services.torque.feed_forward import ReferenceDynamicsFeedForward

    inertia, drag, k_c = 6.52e-4, 0.082, 24.4
    ff = ReferenceDynamicsFeedForward(inertia, drag, k_c, cutoff_hz=200.0)
    dt, f, amplitude = 1e-3, 2.0, 5.0
    w = 2 * math.pi * f
    out = []
    for i in range(3000):
        t = i * dt
        out.append((t, ff.update(dt, amplitude * math.sin(w * t))))
    # After the filters settle, the term is (J·τ̈ + b·τ̇)/k_c of the sine, lagging by the
    # filters' phase (≈ 2·atan(f/fc) = 1.1° at 2 Hz): compare the amplitudes.
    late = [v for t, v in out if t > 1.0]
    expected = amplitude * math.hypot(drag * w, inertia * w * w) / k_c
    assert max(late) == pytest.approx(expected, rel=0.02)
    # Reset: the next reference starts from no history, so no step in the derivative.
    ff.reset()
    assert ff.update(dt, 100.0) == 0.0
    # No coupling stiffness, or the term turned off: nothing fed forward.
    assert not ReferenceDynamicsFeedForward(inertia, drag, 0.0, 40.0).enabled
    assert not ReferenceDynamicsFeedForward(0.0, 0.0, k_c, 40.0).enabled


def test_the_reference_dynamics_feed_forward_lowers_tracking_error_on_the_soft_coupling():
    measured = ["motor_emul.actuator_profile=zhang2023-measured"]

    def error(*overrides: str) -> float:
        legs = simulate_legs(
            load_config(overrides=[*measured, *overrides]),
            "walk-2.0",
            duration_s=10.0,
            reply_delay_ticks=(1, 1),
        )
        return max(leg.tracking_error_pct() for leg in legs.values())

    with_it, without = error(), error("torque.reference_ff=false")
    assert with_it < 0.8 * without, (with_it, without)
