"""The torque service's core: the whole CAN conversation of both legs, frames in and
frames out, as the emulator's core has it (services/motor_emul/core.py).

The node hands in the frames the bus held and the latest phase estimates, each with
the monotonic time it took them in, and puts on the bus the frames :meth:`step`
returns; once they have left, :meth:`sent` gives the tick's telemetry. In between lie
the decisions of the per-leg controllers (services/torque/controller.py) and the
bookkeeping of the conversation: which frames are ours, which are malformed or
foreign, which command is still unanswered and for how long, and how long an IMU
frame took to become a command. Pure: no sockets, no sleeps, no clock of its own.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from exolink.can_codec import (
    ENTER_MOTOR_MODE,
    ERROR,
    EXIT_MOTOR_MODE,
    EXTENDED,
    REMOTE,
    SET_ZERO,
    MitRanges,
    MitReply,
    RawFrame,
    TorqueSensorReading,
    classify_frame,
)
from exolink.config import TorqueConfig
from exolink.errors import CanProtocolError
from exolink.messages import AssistState, PhaseEstimate, TorqueInputs, TorqueState
from services.torque import user_control
from services.torque.controller import (
    BusAction,
    ControllerParams,
    LegController,
    LegInputs,
    LegOutput,
    frame_for,
)

# (estimate, monotonic time the node took it in)
ReceivedPhase = tuple[PhaseEstimate, float]


@dataclass
class MotorLink:
    """The conversation with one motor and its torque sensor."""

    motor_id: int
    reply: tuple[MitReply, float] | None = None
    sensor: tuple[TorqueSensorReading, float] | None = None
    awaiting_reply: bool = False
    # When the oldest command still without a reply was sent (None: all answered).
    unanswered_since_s: float | None = None
    commands_sent: int = 0
    replies_received: int = 0
    sensor_frames: int = 0
    timeouts: int = 0
    replies_after_next_command: int = 0
    latencies_ns: list[int] = field(default_factory=list)
    last_phase_seq: int = -1
    phase_superseded: int = 0


@dataclass(slots=True)
class _Decided:
    """One leg's decision of this tick, kept until its frame has left."""

    side: str
    link: MotorLink
    out: LegOutput
    phase: PhaseEstimate | None
    measured_nm: float | None
    inputs: int


@dataclass(frozen=True, slots=True)
class Telemetry:
    """One leg's state of a tick that reached the bus, with the stamps it leaves with."""

    state: TorqueState
    origin_ns: int | None


def describe_command(data: bytes) -> str:
    """What a frame sent to a motor asks of it, for the safety event."""
    special = {
        ENTER_MOTOR_MODE: "ENTER_MOTOR_MODE",
        EXIT_MOTOR_MODE: "EXIT_MOTOR_MODE",
        SET_ZERO: "SET_ZERO",
    }.get(data)
    if special is not None:
        return special
    return "a command" if len(data) == 8 else f"a {len(data)}-byte frame"


class TorqueCore:
    """Both legs' conversation with their motors and torque sensors.

    ``motor_ids`` maps each driven side to its motor id, in the order the legs step;
    ``mounting_sign`` turns the controllers' assistance frame (extension positive) into
    the actuator's."""

    def __init__(
        self,
        params: ControllerParams,
        motor_ids: Mapping[str, int],
        mounting_sign: int,
        ranges: MitRanges,
    ) -> None:
        self.params = params
        self.sides = list(motor_ids)
        self.controllers = {side: LegController(side, params) for side in self.sides}
        self.links = {side: MotorLink(motor_ids[side]) for side in self.sides}
        self._side_of_motor = {motor_ids[side]: side for side in self.sides}
        self._sign = mounting_sign
        self._ranges = ranges
        self._decided: list[_Decided] = []
        self._now_s = 0.0  # when the last step decided
        self.malformed = 0
        self.foreign = 0
        # Why the last malformed frame was dropped (the node logs it, rate-limited).
        self.last_malformed: str | None = None

    @classmethod
    def from_config(cls, torque: TorqueConfig, ranges: MitRanges) -> TorqueCore:
        return cls(
            ControllerParams.from_config(torque),
            {side: torque.motor_ids[side] for side in torque.sides},
            torque.mounting_sign,
            ranges,
        )

    # --- frames in ------------------------------------------------------------
    def receive(self, now_s: float, frames: Iterable[RawFrame]) -> None:
        """Take in the frames the bus held, read at ``now_s``."""
        for arbitration_id, flags, data, _ in frames:
            if flags & (EXTENDED | ERROR | REMOTE):
                self._drop(f"unexpected frame, id {arbitration_id:#x} flags {flags:#x}")
                continue
            side = self._side_of_motor.get(arbitration_id)
            if side is not None:
                # A frame on our motor's id that we did not send: another node commanding
                # our motor (we never read our own frames back). Never acted on: the leg
                # FAULTs, since its actuator may now do what nobody here decided.
                self.foreign += 1
                self.controllers[side].external_fault(
                    now_s,
                    f"foreign frame for this motor: {describe_command(data)} "
                    f"to motor {arbitration_id}",
                )
                continue
            try:
                decoded = classify_frame(arbitration_id, data, self._ranges)
            except CanProtocolError as exc:
                self._drop(str(exc))
                continue
            if isinstance(decoded, MitReply):
                link = self._link_of(decoded.motor_id)
                if link is not None:
                    link.reply = (decoded, now_s)
                    link.replies_received += 1
                    link.awaiting_reply = False
                    link.unanswered_since_s = None
            elif isinstance(decoded, TorqueSensorReading):
                link = self._link_of(decoded.sensor_id)
                if link is not None:
                    link.sensor = (decoded, now_s)
                    link.sensor_frames += 1

    def _drop(self, why: str) -> None:
        self.malformed += 1
        self.last_malformed = why

    def _link_of(self, motor_id: int) -> MotorLink | None:
        side = self._side_of_motor.get(motor_id)
        return None if side is None else self.links[side]

    # --- the tick -------------------------------------------------------------
    def step(
        self,
        now_s: float,
        dt_s: float,
        phases: Mapping[str, ReceivedPhase | None],
        phase_source_alive: bool = True,
    ) -> list[tuple[int, bytes]]:
        """Each leg decides; the frames (motor id, data) to put on the bus, together."""
        self._decided.clear()
        frames = []
        sign = self._sign
        for side in self.sides:
            link = self.links[side]
            since = link.unanswered_since_s
            if since is not None and now_s - since > self.params.can_reply_timeout_s:
                # A command unanswered for the reply timeout, however many followed it:
                # one timeout, and the next command starts a new wait.
                link.timeouts += 1
                link.unanswered_since_s = None
            phase = phases.get(side)
            reply, sensor = link.reply, link.sensor
            # The controller works in the assistance frame (extension positive).
            measured_nm = sign * sensor[0].torque_nm if sensor else None
            out = self.controllers[side].step(
                now_s,
                dt_s,
                LegInputs(
                    phase=phase[0] if phase else None,
                    phase_received_s=phase[1] if phase else None,
                    sensor_torque_nm=measured_nm,
                    sensor_received_s=sensor[1] if sensor else None,
                    reply=reply[0] if reply else None,
                    reply_received_s=reply[1] if reply else None,
                    output_velocity_rad_s=sign * reply[0].velocity if reply else None,
                    knee_flexion_rad=-sign * reply[0].position if reply else None,
                    phase_source_alive=phase_source_alive,
                ),
            )
            data = frame_for(out.action, sign * out.command_nm, self._ranges)
            if data is None:
                continue
            frames.append((link.motor_id, data))
            self._decided.append(
                _Decided(
                    side,
                    link,
                    out,
                    phase[0] if phase else None,
                    measured_nm,
                    self._inputs(now_s, reply, sensor),
                )
            )
        self._now_s = now_s
        return frames

    def _inputs(
        self,
        now_s: float,
        reply: tuple[MitReply, float] | None,
        sensor: tuple[TorqueSensorReading, float] | None,
    ) -> int:
        """TorqueInputs bits: which measurements the tick had, and which were stale
        (older than the reply timeout: the controller no longer acts on them)."""
        limit = self.params.can_reply_timeout_s
        bits = 0
        if reply is not None:
            bits |= TorqueInputs.REPLY
            if now_s - reply[1] > limit:
                bits |= TorqueInputs.REPLY_STALE
        if sensor is not None:
            bits |= TorqueInputs.SENSOR
            if now_s - sensor[1] > limit:
                bits |= TorqueInputs.SENSOR_STALE
        return bits

    def sent(self, send_ns: int) -> list[Telemetry]:
        """The frames of the last step left the bus at ``send_ns`` (wall clock): the
        conversation moves on, and each leg's state of the tick is returned."""
        states = []
        for d in self._decided:
            link = d.link
            if link.awaiting_reply:
                # The previous reply has not arrived yet (it may still come).
                link.replies_after_next_command += 1
            link.awaiting_reply = True
            # Only torque commands are owed a reply within the timeout: the motor-mode
            # handshake has its own retries and deadline (LegController._calibrate).
            if link.unanswered_since_s is None and d.out.action == BusAction.COMMAND:
                link.unanswered_since_s = self._now_s
            link.commands_sent += 1
            phase = d.phase
            if d.out.action == BusAction.COMMAND and phase is not None:
                self._measure_latency(link, phase, send_ns)
            states.append(Telemetry(self._state(d), phase.origin_ns if phase else None))
        self._decided.clear()
        return states

    def unsent(self) -> None:
        """The frames of the last step never reached the bus: nothing is owed for them."""
        self._decided.clear()

    @staticmethod
    def _measure_latency(link: MotorLink, phase: PhaseEstimate, send_ns: int) -> None:
        if phase.seq == link.last_phase_seq:
            return
        if link.last_phase_seq >= 0 and phase.seq > link.last_phase_seq + 1:
            # Estimates replaced by a newer one before any command used them have no
            # IMU→CAN latency of their own.
            link.phase_superseded += phase.seq - link.last_phase_seq - 1
        link.last_phase_seq = phase.seq
        link.latencies_ns.append(send_ns - phase.origin_ns)

    def _state(self, d: _Decided) -> TorqueState:
        out, reply = d.out, d.link.reply
        motor = reply[0] if reply else None
        return TorqueState(
            side=d.side,
            motor_id=d.link.motor_id,
            assist_state=out.state,
            # The 6-byte mini-cheetah reply has no error or temperature.
            error_code=int(motor.error or 0) if motor else 0,
            inputs=d.inputs,
            sim_time_s=d.phase.sim_time_s if d.phase is not None else 0.0,
            ref_nm=out.ref_nm,
            assist_scale=out.assist_scale,
            phase_pct=0.0 if math.isnan(out.phase_pct) else out.phase_pct,
            command_nm=out.command_nm,
            measured_nm=d.measured_nm if d.measured_nm is not None else 0.0,
            motor_position_rad=motor.position if motor else 0.0,
            motor_velocity_rad_s=motor.velocity if motor else 0.0,
            motor_torque_nm=motor.torque if motor else 0.0,
            temperature_c=float(motor.temperature_c)
            if motor and motor.temperature_c is not None
            else math.nan,
        )

    # --- commands -------------------------------------------------------------
    def enable(self, now_s: float) -> None:
        for controller in self.controllers.values():
            controller.enable(now_s)

    def control(self, parameters: str, now_s: float) -> tuple[bool, bytes]:
        """A user's request (``exo/{device}/torque/control``): (accepted, the reply's payload)."""
        return user_control.handle(parameters, self.controllers, now_s)

    def shut_down(self, now_s: float, *, supervisor_gone: bool) -> None:
        """Fade out and leave motor mode; at once when nobody is left to see a fade."""
        for controller in self.controllers.values():
            if supervisor_gone:
                controller.stop_now(now_s, "supervisor gone")
            else:
                controller.request_disable()

    def fault(self, now_s: float, reason: str) -> None:
        """FAULT every leg for what the node saw outside the conversation (the
        emulated actuator's process gone)."""
        for controller in self.controllers.values():
            controller.external_fault(now_s, reason)

    # --- what it says of itself -----------------------------------------------
    @property
    def states(self) -> list[AssistState]:
        return [c.state for c in self.controllers.values()]

    @property
    def calibrated(self) -> bool:
        return all(state != AssistState.CALIBRATING for state in self.states)

    @property
    def finished(self) -> bool:
        return all(c.finished for c in self.controllers.values())

    def metrics(self) -> dict[str, object]:
        """The conversation's counters (``can``) and IMU→CAN latencies in ms."""
        links = self.links.values()
        latencies_ms = np.array([ns for link in links for ns in link.latencies_ns], float) / 1e6
        return {
            "can": {
                "commands_sent": sum(link.commands_sent for link in links),
                "replies_received": sum(link.replies_received for link in links),
                "sensor_frames": sum(link.sensor_frames for link in links),
                "timeouts": sum(link.timeouts for link in links),
                "replies_after_next_command": sum(
                    link.replies_after_next_command for link in links
                ),
                "malformed": self.malformed,
                "foreign_commands": self.foreign,
            },
            "imu_to_can_ms": {
                "count": int(latencies_ms.size),
                "superseded": sum(link.phase_superseded for link in links),
                "p50": float(np.percentile(latencies_ms, 50)) if latencies_ms.size else None,
                "p99": float(np.percentile(latencies_ms, 99)) if latencies_ms.size else None,
                "max": float(latencies_ms.max()) if latencies_ms.size else None,
            },
        }
