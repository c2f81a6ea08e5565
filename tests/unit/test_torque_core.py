"""The torque core's whole bus conversation, frames in and frames out, against the
emulator's core (the physical model the stack runs, not a stand-in)."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from exolink.can_codec import ENTER_MOTOR_MODE, EXTENDED, SET_ZERO
from exolink.config import ExoConfig
from exolink.firmware_variants import ranges_for_firmware
from exolink.messages import AssistState, GaitState, PhaseEstimate, TorqueInputs, TorqueState
from services.motor_emul.core import MotorEmulatorCore
from services.torque.core import TorqueCore

DT = 0.001


class Bus:
    """One tick's round trip: the core's frames reach the emulator, whose answers are
    read back at the next tick (as on the stack's bus)."""

    def __init__(self) -> None:
        config = ExoConfig()
        self.ranges = ranges_for_firmware(config.can.firmware)
        self.core = TorqueCore.from_config(config.torque, self.ranges)
        self.emulator = MotorEmulatorCore.from_config(config.motor_emul, self.ranges, seed=0)
        self.t = 0.0
        self.answers: list[tuple[int, bytes]] = []
        self.deliver = True
        self.sent_frames: list[list[tuple[int, bytes]]] = []
        self.states: list[TorqueState] = []
        self.phase_seq = 0

    def tick(self, phase_pct: float | None = None, extra: list | None = None) -> None:
        self.t += DT
        self.emulator.advance_to(self.t)
        frames = [(arb, 0, data, self.t) for arb, data in self.answers] + (extra or [])
        self.answers = []
        self.core.receive(self.t, frames)
        phases = {}
        if phase_pct is not None:
            self.phase_seq += 1
            estimate = PhaseEstimate(
                side="right",
                phase_pct=phase_pct,
                confidence=1.0,
                state=GaitState.WALKING,
                seq=self.phase_seq,
                origin_ns=1_000,
            )
            phases = {side: (estimate, self.t) for side in self.core.sides}
        out = self.core.step(self.t, DT, phases)
        self.sent_frames.append(out)
        for motor_id, data in out:
            if self.deliver:
                self.answers.extend(self.emulator.handle_frame(self.t, motor_id, data))
        self.states.extend(leg.state for leg in self.core.sent(5_000))

    def until_standby(self, limit: int = 200) -> None:
        for _ in range(limit):
            self.tick()
            if all(state == AssistState.STANDBY for state in self.core.states):
                return
        raise AssertionError(f"never calibrated: {self.core.states}")


def test_both_legs_calibrate_over_the_bus_and_then_command_torque():
    bus = Bus()
    bus.core.enable(0.0)
    bus.tick()
    # Each motor is first asked into motor mode, both frames in one tick.
    assert sorted(bus.sent_frames[0]) == [(1, ENTER_MOTOR_MODE), (2, ENTER_MOTOR_MODE)]
    bus.until_standby()
    assert any((1, SET_ZERO) in frames for frames in bus.sent_frames)
    assert bus.core.calibrated
    for _ in range(50):
        bus.tick(phase_pct=40.0)
    assert set(bus.core.states) == {AssistState.ASSIST}
    last = bus.states[-2:]
    assert all(s.inputs == TorqueInputs.REPLY | TorqueInputs.SENSOR for s in last)
    assert all(s.ref_nm != 0.0 for s in last)
    metrics = bus.core.metrics()
    assert metrics["can"]["timeouts"] == 0 and metrics["can"]["malformed"] == 0
    assert metrics["can"]["commands_sent"] == metrics["can"]["replies_received"] + 2
    # Every estimate was used once, 5 000 - 1 000 ns after its IMU frame.
    assert metrics["imu_to_can_ms"]["p50"] == 4e-3 and metrics["imu_to_can_ms"]["superseded"] == 0


def test_a_silent_actuator_is_counted_flagged_stale_and_never_commanded_torque():
    bus = Bus()
    bus.core.enable(0.0)
    bus.until_standby()
    for _ in range(20):
        bus.tick(phase_pct=40.0)
    bus.deliver = False
    timeout_ticks = math.ceil(bus.core.params.can_reply_timeout_s / DT)
    for _ in range(timeout_ticks + 5):
        bus.tick(phase_pct=40.0)
    assert bus.core.metrics()["can"]["timeouts"] >= 2  # one per motor
    latest = bus.states[-2:]
    stale = TorqueInputs.REPLY_STALE | TorqueInputs.SENSOR_STALE
    assert all(s.inputs & stale == stale for s in latest)
    assert all(s.command_nm == 0.0 for s in latest)
    # A state with stale bits still encodes and decodes (schema version 2).
    assert TorqueState.decode(latest[0].encode()).inputs == latest[0].inputs


def test_a_foreign_command_faults_only_its_leg_and_is_never_acted_on():
    bus = Bus()
    bus.core.enable(0.0)
    bus.until_standby()
    # Motor 2 is the left leg's: somebody else commanded it.
    bus.tick(extra=[(2, 0, SET_ZERO, bus.t)])
    assert bus.core.controllers["left"].state == AssistState.FAULT
    assert bus.core.controllers["right"].state == AssistState.STANDBY
    assert bus.core.metrics()["can"]["foreign_commands"] == 1
    event = bus.core.controllers["left"].safety.events[-1]
    assert event.reason == "foreign frame for this motor: SET_ZERO to motor 2"


def test_malformed_frames_are_counted_and_dropped():
    bus = Bus()
    bus.core.enable(0.0)
    bus.until_standby()
    before = list(bus.core.states)
    bus.tick(extra=[(0x10, EXTENDED, bytes(8), bus.t), (0x00, 0, bytes(3), bus.t)])
    assert bus.core.malformed == 2 and bus.core.last_malformed
    assert bus.core.states == before


def test_frames_that_never_left_are_not_owed_a_reply():
    bus = Bus()
    bus.core.enable(0.0)
    frames = bus.core.step(0.001, DT, {})
    assert frames
    bus.core.unsent()
    assert bus.core.metrics()["can"]["commands_sent"] == 0
    assert not any(link.awaiting_reply for link in bus.core.links.values())


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 0x7FF),
            st.integers(0, 0x3F),
            st.binary(max_size=8),
        ),
        max_size=12,
    )
)
def test_any_frames_leave_a_standing_leg_at_zero_torque(frames):
    bus = Bus()
    bus.core.enable(0.0)
    bus.until_standby()
    bus.tick(extra=[(arb, flags, data, bus.t) for arb, flags, data in frames])
    # No phase estimate: whatever came over the bus, no leg may assist.
    assert all(state != AssistState.ASSIST for state in bus.core.states)
    assert all(s.command_nm == 0.0 for s in bus.states[-2:])
