import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.can_codec import MitError, MitReply
from exolink.errors import IllegalTransitionError
from exolink.messages import AssistState, GaitState, PhaseEstimate
from services.torque.controller import BusAction, ControllerParams, LegController, LegInputs
from services.torque.safety import TRANSITIONS, SafetyStateMachine

S = AssistState
DT = 0.001


def reply(error: int | None = 0) -> MitReply:
    return MitReply(1, 0.0, 0.0, 0.0, None if error is None else 30, error)


class Harness:
    """Drives one LegController with fresh inputs on a simulated clock."""

    def __init__(self, **params: float) -> None:
        self.params = ControllerParams(**params)
        self.ctl = LegController("right", self.params)
        self.now = 0.0
        self.ctl.enable(self.now)

    def tick(
        self,
        *,
        phase: float | None = 20.0,
        state: GaitState = GaitState.WALKING,
        phase_age: float = 0.0,
        reply_at: float | None = None,
        error: int | None = 0,
        sensor: float = 0.0,
        confidence: float = 1.0,
        dt: float = DT,
        phase_at: float | None = None,
    ):
        """One control tick ``dt`` after the last; the driver's reply and the sensor
        reading arrive with it unless ``reply_at`` (absolute) says when they last did."""
        self.now += dt
        est = (
            None
            if phase is None
            else PhaseEstimate(phase_pct=phase, state=state, confidence=confidence)
        )
        received = self.now if reply_at is None else reply_at
        return self.ctl.step(
            self.now,
            dt,
            LegInputs(
                phase=est,
                phase_received_s=None
                if est is None
                else (self.now - phase_age if phase_at is None else phase_at),
                sensor_torque_nm=sensor,
                sensor_received_s=received,
                reply=reply(error),
                reply_received_s=received,
            ),
        )

    def to_assist(self) -> None:
        for _ in range(5):
            self.tick()
        assert self.ctl.state == S.ASSIST


def test_calibration_sends_enter_then_zero_then_commands():
    h = Harness()
    h.now += DT
    first = h.ctl.step(h.now, DT, LegInputs())
    assert first.action == BusAction.ENTER_MOTOR_MODE
    actions = [h.tick().action for _ in range(3)]
    assert actions[0] == BusAction.SET_ZERO
    assert actions[1:] == [BusAction.COMMAND, BusAction.COMMAND]


def test_no_reply_to_enter_motor_mode_faults():
    h = Harness(calibration_timeout_s=0.05)
    for _ in range(100):
        h.now += DT
        h.ctl.step(h.now, DT, LegInputs())
    assert h.ctl.state == S.FAULT


def test_assist_produces_reference_torque_and_rate_limit_holds():
    h = Harness(max_rate_nm_per_s=500.0)
    h.to_assist()
    outs = [h.tick(phase=12.0) for _ in range(400)]
    assert max(abs(o.ref_nm) for o in outs) > 1.0
    for a, b in zip(outs, outs[1:], strict=False):
        assert abs(b.command_nm - a.command_nm) <= 500.0 * DT + 1e-9


def test_stale_phase_zeroes_torque_at_once():
    h = Harness(phase_timeout_s=0.015)
    h.to_assist()
    for _ in range(500):
        out = h.tick(phase=12.0)
    assert abs(out.command_nm) > 0.5
    assert h.tick(phase=12.0, phase_age=0.014).command_nm != 0.0
    out = h.tick(phase=12.0, phase_age=0.020)
    assert out.command_nm == 0.0 and h.ctl.state == S.STANDBY


def test_stale_replies_fault_and_leave_motor_mode():
    h = Harness()
    h.to_assist()
    silent_from = h.now
    outs = [h.tick(reply_at=silent_from) for _ in range(300)]
    faulted = next(i for i, o in enumerate(outs) if o.action == BusAction.EXIT_MOTOR_MODE)
    # The first unanswered command went out one tick after the last reply.
    assert faulted * DT == pytest.approx(h.params.can_fault_timeout_s, abs=2 * DT)
    assert h.ctl.state == S.FAULT
    later = [h.tick() for _ in range(50)]
    assert all(o.command_nm == 0.0 and o.action == BusAction.NONE for o in later)


@pytest.mark.parametrize(
    "code", [MitError.OVER_TEMPERATURE, MitError.OVER_CURRENT, MitError.ENCODER]
)
def test_driver_error_codes_fault(code):
    h = Harness()
    h.to_assist()
    h.tick(error=int(code))
    assert h.ctl.state == S.FAULT
    assert h.ctl.safety.events[-1].reason.endswith(code.name)


def test_the_6_byte_mini_cheetah_reply_without_an_error_field_assists():
    # Its error is None: no driver error reported, which must neither crash nor fault.
    h = Harness()
    h.to_assist()
    for _ in range(20):
        out = h.tick(error=None)
    assert h.ctl.state == S.ASSIST and out.command_nm != 0.0


@pytest.mark.parametrize("code", [7, 15, 255])
def test_an_error_code_the_protocol_does_not_define_faults_by_number(code):
    h = Harness()
    h.to_assist()
    out = h.tick(error=code)
    assert h.ctl.state == S.FAULT and out.command_nm == 0.0
    assert h.ctl.safety.events[-1].reason == (
        f"driver error code {code} (not an MIT-mode error code)"
    )


def test_standing_fades_assistance_out():
    h = Harness(fade_time_s=0.1)
    h.to_assist()
    for _ in range(300):
        h.tick(phase=12.0)
    scales = [h.tick(phase=12.0, state=GaitState.STANDING).assist_scale for _ in range(150)]
    assert scales[0] > 0.9 and scales[-1] == 0.0
    assert all(b <= a for a, b in zip(scales, scales[1:], strict=False))


def test_low_confidence_fades_too():
    h = Harness(fade_time_s=0.05)
    h.to_assist()
    outs = [h.tick(phase=12.0, confidence=0.0) for _ in range(100)]
    assert outs[-1].assist_scale == 0.0 and abs(outs[-1].ref_nm) == 0.0


def test_disable_fades_then_exits_motor_mode():
    h = Harness(fade_time_s=0.05)
    h.to_assist()
    for _ in range(100):
        h.tick(phase=12.0)
    h.ctl.request_disable()
    actions = [h.tick(phase=12.0).action for _ in range(100)]
    assert BusAction.EXIT_MOTOR_MODE in actions and h.ctl.finished
    assert h.ctl.state == S.DISABLED


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0, 99.9),
            st.floats(0, 0.05),
            st.floats(-40, 40),
            st.sampled_from(list(GaitState)),
        ),
        min_size=1,
        max_size=60,
    )
)
def test_torque_only_in_assist_and_always_within_limits(ticks):
    h = Harness(max_torque_nm=10.0)
    for phase, age, sensor, state in ticks:
        out = h.tick(phase=phase, phase_age=age, sensor=sensor, state=state)
        assert math.isfinite(out.command_nm)
        assert abs(out.command_nm) <= 10.0
        if out.state != S.ASSIST:
            assert out.command_nm == 0.0


def test_transition_table_is_enforced():
    machine = SafetyStateMachine("left")
    with pytest.raises(IllegalTransitionError):
        machine.transition(0.0, S.ASSIST, "skip calibration")
    assert machine.state == S.DISABLED
    # FAULT is latched: only an explicit disable leaves it.
    assert TRANSITIONS[S.FAULT] == frozenset({S.DISABLED})
    for state, targets in TRANSITIONS.items():
        if state != S.FAULT:
            assert S.FAULT in targets


def test_a_late_reply_zeroes_the_tick_and_only_lasting_silence_faults():
    h = Harness(can_reply_timeout_s=0.010, can_fault_timeout_s=0.050)
    h.to_assist()
    for _ in range(300):
        h.tick(phase=12.0)
    silent_from = h.now
    outs = [h.tick(phase=12.0, reply_at=silent_from) for _ in range(20)]
    assert all(o.command_nm != 0.0 for o in outs[:9])  # within the harness's 10 ms reply timeout
    assert outs[-1].command_nm == 0.0 and h.ctl.state == S.ASSIST
    for _ in range(40):
        h.tick(phase=12.0, reply_at=silent_from)
    assert h.ctl.state == S.FAULT


def test_a_descheduled_loop_does_not_blame_the_driver():
    """The host stalls the control loop for 30 ms: no command went out, so the driver
    owed no reply, and the first tick after the stall still assists."""
    h = Harness(can_reply_timeout_s=0.010, can_fault_timeout_s=0.020)
    h.to_assist()
    for _ in range(300):
        h.tick(phase=12.0)
    answered = h.now + 0.0015  # the reply to the last command, before the stall
    out = h.tick(phase=12.0, dt=0.030, reply_at=answered)
    assert out.command_nm != 0.0 and h.ctl.state == S.ASSIST


def test_enter_motor_mode_is_retried_at_a_bounded_rate():
    h = Harness(enter_retry_s=0.020)
    actions = []
    for _ in range(100):
        h.now += DT
        actions.append(h.ctl.step(h.now, DT, LegInputs()).action)
    assert 4 <= actions.count(BusAction.ENTER_MOTOR_MODE) <= 6


def test_losing_the_phase_service_zeroes_torque_before_the_timeout():
    h = Harness(phase_timeout_s=0.050)
    h.to_assist()
    for _ in range(300):
        h.tick(phase=12.0)
    h.now += DT
    out = h.ctl.step(
        h.now,
        DT,
        LegInputs(
            phase=PhaseEstimate(phase_pct=12.0),
            phase_received_s=h.now,
            sensor_torque_nm=0.0,
            sensor_received_s=h.now,
            reply=reply(),
            reply_received_s=h.now,
            phase_source_alive=False,
        ),
    )
    assert out.command_nm == 0.0 and h.ctl.state == S.STANDBY
    assert h.ctl.safety.events[-1].reason == "phase source gone"


def test_every_torque_setting_reaches_the_controller():
    from exolink.config import load_config

    overrides = {
        "peak_assist_nm": 6.0,
        "max_torque_nm": 11.0,
        "max_rate_nm_per_s": 900.0,
        "phase_timeout_s": 0.02,
        "can_reply_timeout_s": 0.012,
        "can_fault_timeout_s": 0.3,
        "fade_time_s": 0.4,
        "kp": 0.7,
        "ki": 150.0,
        "kd": 0.001,
    }
    params = ControllerParams.from_config(
        load_config(overrides=[f"torque.{k}={v}" for k, v in overrides.items()]).torque
    )
    assert (params.peak_assist_nm, params.max_torque_nm, params.max_rate_nm_per_s) == (6, 11, 900)
    assert (params.phase_timeout_s, params.can_reply_timeout_s) == (0.02, 0.012)
    assert params.can_fault_timeout_s == 0.3 and params.fade_time_s == 0.4
    assert (params.kp, params.ki, params.kd) == (0.7, 150.0, 0.001)


def test_a_frozen_process_reads_the_waiting_phase_before_judging_it_stale():
    """The host froze the whole torque process for 40 ms (longer than the 30 ms phase
    timeout): the estimates sent meanwhile are read one tick after it resumes. The loop
    stays in ASSIST, and still drops to STANDBY if no estimate follows."""
    h = Harness(phase_timeout_s=0.030, can_reply_timeout_s=0.010, can_fault_timeout_s=0.5)
    h.to_assist()
    for _ in range(300):
        h.tick(phase=12.0)
    h.tick(phase=12.0, dt=0.040, phase_age=0.040, reply_at=h.now + 0.001)
    assert h.ctl.state == S.ASSIST
    h.tick(phase=16.0)  # the waiting estimate, read now
    read_at = h.now
    assert h.ctl.state == S.ASSIST
    for _ in range(29):
        h.tick(phase=16.0, phase_at=read_at)  # and then no newer one
    assert h.ctl.state == S.ASSIST
    for _ in range(3):
        h.tick(phase=16.0, phase_at=read_at)
    assert h.ctl.state == S.STANDBY


def test_an_estimate_older_than_two_timeouts_is_stale_even_after_a_freeze():
    h = Harness(phase_timeout_s=0.030, can_fault_timeout_s=0.5)
    h.to_assist()
    for _ in range(300):
        h.tick(phase=12.0)
    out = h.tick(phase=12.0, dt=0.065, phase_age=0.065, reply_at=h.now + 0.001)
    assert out.command_nm == 0.0 and h.ctl.state == S.STANDBY
