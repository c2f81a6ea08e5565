"""User commands (enable / disable / reset over Zenoh) and the knee-range guard."""

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from exolink.can_codec import MitReply
from exolink.messages import AssistState, GaitState, PhaseEstimate
from services.torque.controller import ControllerParams, LegController, LegInputs
from services.torque.user_control import ControlRequestError, handle, parse_request

S = AssistState


class Leg:
    def __init__(self, **params: float) -> None:
        self.ctl = LegController("right", ControllerParams(fade_time_s=0.02, **params))
        self.ctl.enable(0.0)
        self.t = 0.0

    def tick(self, knee: float = 0.3, walking: bool = True, sensor_nm: float = 0.0):
        self.t += 1e-3
        return self.ctl.step(
            self.t,
            1e-3,
            LegInputs(
                phase=PhaseEstimate(
                    phase_pct=20.0, state=GaitState.WALKING if walking else GaitState.STANDING
                ),
                phase_received_s=self.t,
                sensor_torque_nm=sensor_nm,
                sensor_received_s=self.t,
                reply=MitReply(1, knee, 0.0, 0.0, 30),
                reply_received_s=self.t,
                knee_flexion_rad=knee,
            ),
        )


def test_knee_outside_its_range_faults_and_zeroes():
    leg = Leg()
    for _ in range(10):
        leg.tick()
    assert leg.ctl.state == S.ASSIST
    out = leg.tick(knee=2.4)
    assert leg.ctl.state == S.FAULT and out.command_nm == 0.0
    assert "knee angle 2.40 rad outside" in leg.ctl.safety.events[-1].reason


def test_the_range_check_judges_the_wearers_knee_not_the_coupling_s_deflection():
    # A soft coupling (zhang2023-measured, k_c 24.4): 7.5 N m of extension torque puts the
    # exo 0.31 rad ahead of the knee, so the encoder reads -0.4 rad while the knee is at
    # -0.09, inside the range.
    leg = Leg(coupling_stiffness_nm_per_rad=24.4)
    for _ in range(10):
        leg.tick()
    leg.tick(knee=-0.40, sensor_nm=7.5)
    assert leg.ctl.state == S.ASSIST
    # The same encoder reading with no torque is the knee itself: hyperextended.
    leg.tick(knee=-0.40, sensor_nm=0.0)
    assert leg.ctl.state == S.FAULT
    assert "knee angle -0.40 rad outside" in leg.ctl.safety.events[-1].reason


def test_disable_fades_out_then_enable_recalibrates_without_rezeroing():
    leg = Leg()
    for _ in range(10):
        leg.tick()
    ok, payload = handle("action=disable", {"right": leg.ctl}, leg.t)
    assert ok and json.loads(payload)["sides"]["right"]["result"].startswith("disabling")
    for _ in range(100):
        leg.tick()
    assert leg.ctl.state == S.DISABLED
    ok, payload = handle("action=enable&side=right", {"right": leg.ctl}, leg.t)
    assert ok and json.loads(payload)["sides"]["right"]["state"] == "CALIBRATING"
    actions = [leg.tick().action.name for _ in range(5)]
    assert "SET_ZERO" not in actions  # the knee may be bent now: keep the first zero
    assert leg.ctl.state in (S.STANDBY, S.ASSIST)


def test_a_fault_must_be_reset_before_enable():
    leg = Leg()
    for _ in range(5):
        leg.tick()
    leg.tick(knee=-1.0)
    assert leg.ctl.state == S.FAULT
    ok, payload = handle("action=enable", {"right": leg.ctl}, leg.t)
    assert ok and json.loads(payload)["sides"]["right"]["result"].startswith("refused")
    assert leg.ctl.state == S.FAULT
    ok, _ = handle("action=reset", {"right": leg.ctl}, leg.t)
    assert ok and leg.ctl.state == S.DISABLED
    handle("action=enable", {"right": leg.ctl}, leg.t)
    assert leg.ctl.state == S.CALIBRATING


@pytest.mark.parametrize(
    "parameters", ["action=explode", "side=middle", "action", "x=1", "action=enable&side=left"]
)
def test_bad_requests_are_refused_with_a_reason(parameters):
    leg = Leg()
    with pytest.raises(ControlRequestError):
        parse_request(parameters, ["right"])
    ok, payload = handle(parameters, {"right": leg.ctl}, 0.0)
    assert not ok and json.loads(payload)["error"] == "bad_parameters"
    assert leg.ctl.state == S.CALIBRATING  # untouched


@given(st.text(max_size=40))
def test_no_query_string_crashes_the_parser(parameters):
    try:
        request = parse_request(parameters, ["left", "right"])
    except ControlRequestError:
        return
    assert request.action in ("enable", "disable", "reset", "status")
    assert set(request.sides) <= {"left", "right"}
