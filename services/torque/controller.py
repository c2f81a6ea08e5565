"""The per-leg torque controller core: Eq. 13 reference, PID on the torque sensor, safety.

Pure and clock-injected: the node hands in the latest phase estimate, torque-sensor
reading and driver reply together with their arrival times, and gets back what to
put on the bus. Every torque that leaves this module has passed
:class:`CommandLimiter`, and it is non-zero only in ASSIST.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from exolink.can_codec import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    SET_ZERO,
    MitCommand,
    MitError,
    MitRanges,
    MitReply,
    encode_command,
)
from exolink.config import ExoConfig, TorqueConfig
from exolink.errors import ConfigError
from exolink.knee_moment_profile import reference_torque
from exolink.messages import AssistState, GaitState, PhaseEstimate
from services.torque.command_limits import CommandLimiter
from services.torque.feed_forward import (
    FeedForwardParams,
    KneeMotionFeedForward,
    ReferenceDynamicsFeedForward,
)
from services.torque.phase_extrapolation import PhaseExtrapolator
from services.torque.pid import PidController
from services.torque.safety import SafetyStateMachine

S = AssistState


class BusAction(Enum):
    """What the node must put on the CAN bus this tick."""

    NONE = "none"
    ENTER_MOTOR_MODE = "enter"
    SET_ZERO = "zero"
    COMMAND = "command"
    EXIT_MOTOR_MODE = "exit"


def frame_for(action: BusAction, torque_nm: float, ranges: MitRanges) -> bytes | None:
    """The data of the frame ``action`` sends (a torque-only MIT command for COMMAND),
    or None for NONE."""
    if action == BusAction.COMMAND:
        return encode_command(MitCommand(0.0, 0.0, 0.0, 0.0, torque_nm), ranges)
    if action == BusAction.ENTER_MOTOR_MODE:
        return ENTER_MOTOR_MODE
    if action == BusAction.SET_ZERO:
        return SET_ZERO
    if action == BusAction.EXIT_MOTOR_MODE:
        return EXIT_MOTOR_MODE
    return None


# The defaults of every setting the torque config also has are that config's own
# (exolink.config.TorqueConfig, with its feed-forward taken from the default actuator
# profile): one source, so a controller built without a config behaves as the service does.
_CONFIG = ExoConfig().torque


@dataclass(frozen=True, slots=True)
class ControllerParams:
    peak_assist_nm: float = _CONFIG.peak_assist_nm
    max_torque_nm: float = _CONFIG.max_torque_nm
    max_rate_nm_per_s: float = _CONFIG.max_rate_nm_per_s
    phase_timeout_s: float = _CONFIG.phase_timeout_s
    can_reply_timeout_s: float = _CONFIG.can_reply_timeout_s
    can_fault_timeout_s: float = _CONFIG.can_fault_timeout_s
    fade_time_s: float = _CONFIG.fade_time_s
    # The knee's range of motion from the encoder (flexion positive, 0 where the leg was
    # zeroed, extended): outside it the exo is mis-mounted or the wearer is hurt — FAULT.
    knee_min_rad: float = _CONFIG.knee_min_rad
    knee_max_rad: float = _CONFIG.knee_max_rad
    kp: float = _CONFIG.kp
    ki: float = _CONFIG.ki
    kd: float = _CONFIG.kd
    # Drag the actuator adds at its output, n²·b_m (N·m per rad/s of knee velocity), fed
    # forward from the wearer's knee velocity; 0 turns it off (services/torque/feed_forward).
    velocity_ff_nms_per_rad: float = _CONFIG.velocity_ff_nms_per_rad
    # Reflected rotor inertia n²·J_m (kg·m²), fed forward from the difference of that
    # knee velocity; small next to the drag.
    inertia_ff_kgm2: float = _CONFIG.inertia_ff_kgm2
    velocity_ff_cutoff_hz: float = _CONFIG.velocity_ff_cutoff_hz
    # k_c, to take the coupling's deflection rate out of the encoder velocity.
    coupling_stiffness_nm_per_rad: float = _CONFIG.coupling_stiffness_nm_per_rad
    # The reference's own dynamics through the coupling, fed forward (feed_forward.py).
    reference_ff: bool = _CONFIG.reference_ff
    reference_ff_cutoff_hz: float = _CONFIG.reference_ff_cutoff_hz
    # Advance the phase estimate by its age at the wearer's cadence before Eq. 13
    # (services/torque/phase_extrapolation); never by more than phase_timeout_s.
    phase_extrapolation: bool = _CONFIG.phase_extrapolation
    # The controller's own constants, no setting of the service.
    min_confidence: float = 0.3
    calibration_timeout_s: float = 10.0
    max_feedback_dt_s: float = 0.005
    enter_retry_s: float = 0.020

    @classmethod
    def from_config(cls, t: TorqueConfig) -> ControllerParams:
        """The controller's share of the torque service's config: the fields of the same
        name."""
        return cls(**{name: getattr(t, name) for name in _CONFIGURED})

    def __post_init__(self) -> None:
        if not 0 <= self.peak_assist_nm <= self.max_torque_nm:
            raise ConfigError("peak assistance must lie in [0, max_torque_nm]")
        for name in (
            "phase_timeout_s",
            "can_reply_timeout_s",
            "fade_time_s",
            "max_rate_nm_per_s",
            "enter_retry_s",
        ):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive")
        if self.velocity_ff_nms_per_rad < 0 or self.inertia_ff_kgm2 < 0:
            raise ConfigError("feed-forward gains must be >= 0")
        if not self.knee_min_rad < self.knee_max_rad:
            raise ConfigError("knee_min_rad must be below knee_max_rad")
        if self.can_fault_timeout_s < self.can_reply_timeout_s:
            raise ConfigError("can_fault_timeout_s must be at least can_reply_timeout_s")


_CONFIGURED = tuple(
    name for name in ControllerParams.__dataclass_fields__ if name in TorqueConfig.model_fields
)


# Per-tick values: slots without frozen (a frozen init is twice as slow, built 2000
# times a second); nothing keeps or shares them past the tick.
@dataclass(slots=True)
class LegInputs:
    """Latest data with monotonic arrival times (None if never received)."""

    phase: PhaseEstimate | None = None
    phase_received_s: float | None = None
    sensor_torque_nm: float | None = None
    sensor_received_s: float | None = None
    reply: MitReply | None = None
    reply_received_s: float | None = None
    # The encoder's output velocity (rad/s) in the assistance frame, from the same reply.
    output_velocity_rad_s: float | None = None
    # The encoder's output angle as knee flexion (rad), from the same reply.
    knee_flexion_rad: float | None = None
    # False as soon as the phase service's liveliness token disappears: a dead
    # estimator is detected in milliseconds, long before its data times out.
    phase_source_alive: bool = True


@dataclass(slots=True)
class LegOutput:
    action: BusAction
    command_nm: float
    ref_nm: float
    assist_scale: float
    state: AssistState
    phase_pct: float


# The hard bound on an estimate's age (see the phase watchdog): it is also how late the
# backstop for a live but silent phase service may come when the host keeps freezing
# the loop (a killed one is caught through its liveliness token). Two phase timeouts,
# and at least 60 ms: a freeze of the loop itself up to that long is forgiven, as it
# was when the timeout was 30 ms (tests/unit/test_torque_host_freezes.py).
STALE_PHASE_LIMIT = 2.0
STALE_PHASE_FLOOR_S = 0.060


def _age(now_s: float, received_s: float | None) -> float:
    return math.inf if received_s is None else now_s - received_s


class LegController:
    def __init__(self, side: str, params: ControllerParams) -> None:
        self.side = side
        self.params = params
        self.safety = SafetyStateMachine(side)
        self.limiter = CommandLimiter(params.max_torque_nm, params.max_rate_nm_per_s)
        # The PID corrects only the residual: the Eq. 13 reference is fed forward.
        self.pid = PidController(
            params.kp, params.ki, params.kd, -params.max_torque_nm, params.max_torque_nm
        )
        self.assist_scale = 0.0
        self._calibration_started_s: float | None = None
        self._last_feedback_s: float | None = None
        self._correction = 0.0
        self._last_enter_s = -math.inf
        self._zero_sent = False
        self._disable_requested = False
        self._exit_sent = False
        # When the oldest command still waiting for its reply and sensor reading was
        # issued (None: all answered). The driver is judged late only against commands
        # it was sent: a loop the host descheduled for 20 ms sent none, and its last
        # reply being 20 ms old then says nothing about the driver.
        self._unanswered_since_s: float | None = None
        self.phase_extrapolator = PhaseExtrapolator(params.phase_timeout_s)
        # The phase watchdog counts only time this loop was running to see estimates:
        # after the host froze the whole process, the estimates that arrived meanwhile
        # are still in the socket, read one tick later by the subscriber thread.
        self._last_step_s: float | None = None
        self._observing_since_s = -math.inf
        self.feed_forward = KneeMotionFeedForward(
            FeedForwardParams(
                params.velocity_ff_nms_per_rad,
                params.inertia_ff_kgm2,
                params.coupling_stiffness_nm_per_rad,
                params.velocity_ff_cutoff_hz,
            )
        )
        self.reference_ff = ReferenceDynamicsFeedForward(
            params.inertia_ff_kgm2 if params.reference_ff else 0.0,
            params.velocity_ff_nms_per_rad if params.reference_ff else 0.0,
            params.coupling_stiffness_nm_per_rad,
            params.reference_ff_cutoff_hz,
        )

    @property
    def state(self) -> AssistState:
        return self.safety.state

    # --- commands from the node -------------------------------------------
    def enable(self, now_s: float, *, set_zero: bool = True) -> None:
        """Enter motor mode; ``set_zero`` makes the current angle the encoder's zero (at
        start-up, leg extended). A re-enable keeps the first zero: the wearer's knee may
        be bent now, and the range limit is measured from that zero."""
        self.safety.transition(now_s, S.CALIBRATING, "enable requested")
        self._calibration_started_s = now_s
        self._unanswered_since_s = None  # commands before a re-enable are not owed
        self._zero_sent = not set_zero
        self._disable_requested = False
        self._exit_sent = False

    def external_fault(self, now_s: float, reason: str) -> None:
        """FAULT for what the node saw outside this controller's inputs: another node
        addressing this leg's motor (the actuator may now do what nobody here decided),
        or the emulated actuator's process gone (caught through its liveliness token,
        sooner than the reply timeout that finds a real actuator's death). The torque
        is zeroed at once; a user's reset is needed, because a person must look."""
        if self.state != S.DISABLED:
            self.limiter.force_zero()
            self.safety.fault(now_s, reason)

    def stop_now(self, now_s: float, reason: str) -> None:
        """A hard stop: zero at once and leave motor mode at the next step, no fade
        (the run's supervisor died; nobody is there to see a fade finish)."""
        self._disable_requested = True
        self.assist_scale = 0.0
        self.limiter.force_zero()
        self._reset_feedback()
        if self.state in (S.CALIBRATING, S.STANDBY, S.ASSIST):
            self.safety.transition(now_s, S.DISABLED, reason)

    def request_disable(self) -> None:
        """Fade assistance out, then leave motor mode (shutdown, or a user's disable)."""
        self._disable_requested = True

    def request_enable(self, now_s: float) -> str:
        """A user's enable: from DISABLED only (re-calibrates); a FAULT must be reset
        first, so that nobody re-enables a fault without seeing it."""
        if self.state == S.DISABLED:
            self.enable(now_s, set_zero=False)
            return "enabling"
        if self.state == S.FAULT:
            return "refused: in FAULT (reset it first)"
        self._disable_requested = False
        return f"already {self.state.name}"

    def reset_fault(self, now_s: float, reason: str = "fault reset by user") -> str:
        if self.state != S.FAULT:
            return f"not in FAULT ({self.state.name})"
        self.safety.transition(now_s, S.DISABLED, reason)
        self._exit_sent = True
        return "reset to DISABLED"

    @property
    def finished(self) -> bool:
        return self._exit_sent

    # --- the tick -----------------------------------------------------------
    def step(self, now_s: float, dt_s: float, inputs: LegInputs) -> LegOutput:
        return self._issued(now_s, self._step(now_s, dt_s, inputs))

    def _issued(self, now_s: float, out: LegOutput) -> LegOutput:
        if out.action == BusAction.COMMAND and self._unanswered_since_s is None:
            self._unanswered_since_s = now_s
        return out

    def _step(self, now_s: float, dt_s: float, inputs: LegInputs) -> LegOutput:
        state = self.safety.state
        if state == S.DISABLED or state == S.FAULT:
            return self._leave_motor_mode(now_s)
        if state == S.CALIBRATING:
            return self._calibrate(now_s, inputs)
        driver_fresh = self._check_driver(now_s, inputs)
        if self.safety.state == S.FAULT:
            return self._leave_motor_mode(now_s)

        phase = inputs.phase
        timeout = self.params.phase_timeout_s
        # Only a freeze close to the timeout can make waiting estimates look stale.
        if self._last_step_s is not None and now_s - self._last_step_s > timeout / 2:
            self._observing_since_s = now_s
        self._last_step_s = now_s
        phase_age = _age(now_s, inputs.phase_received_s)
        phase_fresh = (
            phase is not None
            and inputs.phase_source_alive
            and min(phase_age, now_s - self._observing_since_s) <= timeout
            # However the loop was starved, an estimate this old is never used.
            and phase_age <= max(STALE_PHASE_LIMIT * timeout, STALE_PHASE_FLOOR_S)
        )
        if self.safety.state == S.ASSIST and not phase_fresh:
            # Stale phase is an immediate hard zero, not a fade: we no longer know
            # where in the gait cycle the wearer is.
            self.limiter.force_zero()
            self._reset_feedback()
            self.assist_scale = 0.0
            reason = "phase stale" if inputs.phase_source_alive else "phase source gone"
            self.safety.transition(now_s, S.STANDBY, reason)
        elif (
            self.safety.state == S.STANDBY
            and phase_fresh
            and not self._disable_requested
            and phase is not None
            and phase.state == GaitState.WALKING
        ):
            self.safety.transition(now_s, S.ASSIST, "fresh walking phase")

        if self.safety.state != S.ASSIST or phase is None or not driver_fresh:
            # A late reply means we do not know the actuator's state this tick:
            # command zero, and FAULT if the silence lasts (see _check_driver).
            self.limiter.force_zero()
            self._reset_feedback()
            if self._disable_requested:
                self.safety.transition(now_s, S.DISABLED, "disable requested")
                return self._leave_motor_mode(now_s)
            return LegOutput(BusAction.COMMAND, 0.0, 0.0, 0.0, self.safety.state, math.nan)

        self._update_fade(dt_s, phase)
        phase_pct = phase.phase_pct
        if self.params.phase_extrapolation:
            self.phase_extrapolator.observe(phase)
            phase_pct = self.phase_extrapolator.phase_at(
                phase, _age(now_s, inputs.phase_received_s)
            )
        ref = reference_torque(phase_pct, self.params.peak_assist_nm) * self.assist_scale
        limited_nm = self._track(dt_s, ref, inputs, self.assist_scale)
        if self._disable_requested and self.assist_scale <= 0.0:
            self.safety.transition(now_s, S.DISABLED, "disable requested")
        return LegOutput(
            BusAction.COMMAND,
            limited_nm,
            ref,
            self.assist_scale,
            self.safety.state,
            phase_pct,
        )

    def track_reference(
        self, now_s: float, dt_s: float, ref_nm: float, inputs: LegInputs
    ) -> LegOutput:
        """Bench mode: follow ``ref_nm`` directly instead of Eq. 13 — the same feedback,
        feed-forward and limits, and the same driver supervision, but no phase (used to
        measure the closed-loop bandwidth with the output locked)."""
        return self._issued(now_s, self._track_reference(now_s, dt_s, ref_nm, inputs))

    def _track_reference(
        self, now_s: float, dt_s: float, ref_nm: float, inputs: LegInputs
    ) -> LegOutput:
        state = self.safety.state
        if state in (S.DISABLED, S.FAULT):
            return self._leave_motor_mode(now_s)
        if state == S.CALIBRATING:
            return self._calibrate(now_s, inputs)
        if not self._check_driver(now_s, inputs):
            return LegOutput(BusAction.COMMAND, 0.0, 0.0, 0.0, self.safety.state, math.nan)
        return LegOutput(
            BusAction.COMMAND,
            self._track(dt_s, ref_nm, inputs, 1.0),
            ref_nm,
            1.0,
            self.safety.state,
            math.nan,
        )

    def _track(self, dt_s: float, ref: float, inputs: LegInputs, scale: float) -> float:
        """Reference + PID on the torque sensor + feed-forward, through the limiter."""
        measured = inputs.sensor_torque_nm if inputs.sensor_torque_nm is not None else 0.0
        if inputs.sensor_received_s != self._last_feedback_s:
            # The PID runs once per new torque-sensor reading, over the time since the
            # previous one. Re-using a stale reading would integrate the same error
            # again and again while the bus is late, and wind the loop into a limit cycle.
            feedback_dt = (
                dt_s
                if self._last_feedback_s is None or inputs.sensor_received_s is None
                else min(
                    inputs.sensor_received_s - self._last_feedback_s, self.params.max_feedback_dt_s
                )
            )
            self._last_feedback_s = inputs.sensor_received_s
            self._correction = (
                self.pid.update(max(feedback_dt, 1e-6), ref, measured)
                if feedback_dt > 0
                else self._correction
            )
        requested = ref + self._correction + self._feed_forward(inputs) * scale
        if self.reference_ff.enabled:
            # ref is already faded: its dynamics need no second scaling.
            requested += self.reference_ff.update(dt_s, ref)
        return self.limiter.apply(dt_s, requested).torque_nm

    # --- helpers ------------------------------------------------------------
    def _reset_feedback(self) -> None:
        self.pid.reset()
        self._correction = 0.0
        self.reference_ff.reset()

    def _feed_forward(self, inputs: LegInputs) -> float:
        """Scaled by the fade by the caller, so a faded leg gets no feed-forward."""
        if not self.feed_forward.params.enabled:
            return 0.0
        if inputs.sensor_received_s is not None and inputs.sensor_torque_nm is not None:
            self.feed_forward.observe_torque(inputs.sensor_received_s, inputs.sensor_torque_nm)
        velocity = inputs.output_velocity_rad_s
        if inputs.reply_received_s is not None and velocity is not None and math.isfinite(velocity):
            self.feed_forward.observe_velocity(inputs.reply_received_s, velocity)
        return self.feed_forward.torque_nm()

    def _update_fade(self, dt_s: float, phase: PhaseEstimate) -> None:
        assisting = (
            phase.state == GaitState.WALKING
            and not self._disable_requested
            and phase.confidence >= self.params.min_confidence
        )
        step = dt_s / self.params.fade_time_s
        target = 1.0 if assisting else 0.0
        if self.assist_scale < target:
            self.assist_scale = min(target, self.assist_scale + step)
        else:
            self.assist_scale = max(target, self.assist_scale - step)

    def _check_driver(self, now_s: float, inputs: LegInputs) -> bool:
        """FAULT on driver errors or lasting silence; return whether the data is fresh.

        Silence is the age of the oldest command not yet followed by both a reply and
        a torque-sensor reading: the driver answers commands, so only commands it was
        sent can be overdue.
        """
        pending = self._unanswered_since_s
        reply_s = -math.inf if inputs.reply_received_s is None else inputs.reply_received_s
        sensor_s = -math.inf if inputs.sensor_received_s is None else inputs.sensor_received_s
        if pending is not None and min(reply_s, sensor_s) >= pending:
            pending = self._unanswered_since_s = None
        silence = 0.0 if pending is None else now_s - pending
        knee = self._wearer_knee_rad(inputs)
        # error None: the 6-byte reply of the mini-cheetah firmware reports no errors.
        error = None if inputs.reply is None else inputs.reply.error
        if error is not None and error != MitError.NONE:
            self.safety.fault(now_s, f"driver error {_error_name(error)}")
        elif knee is not None and not self.params.knee_min_rad <= knee <= self.params.knee_max_rad:
            self.safety.fault(
                now_s,
                f"knee angle {knee:.2f} rad outside "
                f"[{self.params.knee_min_rad}, {self.params.knee_max_rad}]",
            )
        elif silence > self.params.can_fault_timeout_s:
            late_reply = pending is not None and reply_s < pending
            self.safety.fault(now_s, "CAN replies stale" if late_reply else "torque sensor stale")
        fresh = (
            inputs.reply is not None
            and inputs.sensor_torque_nm is not None
            and silence <= self.params.can_reply_timeout_s
        )
        if not fresh or self.safety.state == S.FAULT:
            self.limiter.force_zero()
        return fresh and self.safety.state != S.FAULT

    def _wearer_knee_rad(self, inputs: LegInputs) -> float | None:
        """The wearer's knee flexion: the encoder's output angle less the coupling's
        deflection, θ_h = θ_2 − τ_a/k_c (Eq. 5). The range check is about the wearer's
        joint; on a soft coupling (zhang2023-measured, k_c 24.4) the exo leads the knee
        by 0.3 rad at 7.5 N m, and the encoder alone would read a hyperextension."""
        knee = inputs.knee_flexion_rad
        k_c = self.params.coupling_stiffness_nm_per_rad
        if knee is None or inputs.sensor_torque_nm is None or k_c <= 0:
            return knee
        # The sensor reads in the assistance frame, extension positive: flexion is −τ.
        return knee + inputs.sensor_torque_nm / k_c

    def _calibrate(self, now_s: float, inputs: LegInputs) -> LegOutput:
        started = self._calibration_started_s if self._calibration_started_s is not None else now_s
        answered = inputs.reply_received_s is not None and inputs.reply_received_s >= started
        # The torque sensor is a separate node whose first frame may trail the driver's
        # reply: leaving calibration before it is heard would fault on "sensor stale".
        sensed = inputs.sensor_received_s is not None and inputs.sensor_received_s >= started
        if not (answered and (sensed or not self._zero_sent)):
            if now_s - started > self.params.calibration_timeout_s:
                self.safety.fault(
                    now_s,
                    "no reply to enter-motor-mode" if not answered else "no torque-sensor reading",
                )
                return self._leave_motor_mode(now_s)
            if answered:
                return LegOutput(BusAction.NONE, 0.0, 0.0, 0.0, S.CALIBRATING, math.nan)
            if now_s - self._last_enter_s < self.params.enter_retry_s:
                return LegOutput(BusAction.NONE, 0.0, 0.0, 0.0, S.CALIBRATING, math.nan)
            self._last_enter_s = now_s
            return LegOutput(BusAction.ENTER_MOTOR_MODE, 0.0, 0.0, 0.0, S.CALIBRATING, math.nan)
        if not self._zero_sent:
            self._zero_sent = True
            return LegOutput(BusAction.SET_ZERO, 0.0, 0.0, 0.0, S.CALIBRATING, math.nan)
        self.safety.transition(now_s, S.STANDBY, "motor mode entered and zeroed")
        return LegOutput(BusAction.COMMAND, 0.0, 0.0, 0.0, S.STANDBY, math.nan)

    def _leave_motor_mode(self, now_s: float) -> LegOutput:
        self.limiter.force_zero()
        self.assist_scale = 0.0
        if not self._exit_sent and self._calibration_started_s is not None:
            self._exit_sent = True
            return LegOutput(BusAction.EXIT_MOTOR_MODE, 0.0, 0.0, 0.0, self.safety.state, math.nan)
        self._exit_sent = True
        return LegOutput(BusAction.NONE, 0.0, 0.0, 0.0, self.safety.state, math.nan)


def _error_name(code: int) -> str:
    """A driver error code's name; a code the protocol does not define is still a fault."""
    try:
        return MitError(code).name
    except ValueError:
        return f"code {code} (not an MIT-mode error code)"
