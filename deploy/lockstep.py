"""In-process lock-step simulation of the whole chain, on a simulated clock.

The very same cores the processes run — gait source, phase estimator, torque
controller, MIT codec, motor emulator — are stepped in one loop at 1 kHz, with the
CAN round trip modelled as a reply that is available one control tick later (as
in the distributed stack). No sockets, no sleeps: a 20 s walk takes a few seconds,
so it serves tuning, training-data generation and fast tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from exolink.can_codec import MitReply, TorqueSensorReading, classify_frame
from exolink.config import ExoConfig
from exolink.firmware import ranges_for_firmware
from exolink.messages import GaitState, PhaseEstimate
from exolink.scenario import Scenario, load_scenario
from services.imu_bridge.node import build_source
from services.motor_emul.core import MotorEmulatorCore
from services.phase.estimators import create_estimator
from services.torque.controller import LegController, LegInputs
from services.torque.node import controller_params, frame_for


@dataclass
class LockstepResult:
    t_s: np.ndarray
    ref_nm: np.ndarray
    measured_nm: np.ndarray
    command_nm: np.ndarray
    walking: np.ndarray
    true_phase: np.ndarray
    est_phase: np.ndarray
    states: list[str] = field(default_factory=list)

    def tracking_error_pct(self) -> float:
        """Eq. 14 over the assisted walking part, as in the exo up report."""
        mask = self.walking.astype(bool) & (np.array(self.states) == "ASSIST")
        peak = float(np.max(np.abs(self.ref_nm[mask])))
        rms = float(np.sqrt(np.mean((self.measured_nm[mask] - self.ref_nm[mask]) ** 2)))
        return 100.0 * rms / peak


def _read(seen: tuple | None, latest: tuple | None, t: float, after_stall: bool) -> tuple | None:
    """The controller's copy of a (value, arrival time) pair: something that arrived
    while the process was frozen is read, and so stamped, only now."""
    if latest is None or latest[0] is None:
        return latest
    if seen is not None and latest[0] is seen[0]:
        return seen
    return (latest[0], t) if after_stall else latest


class TruthPhase:
    """An oracle "estimator" that reads the ground truth: it isolates the torque loop
    from phase errors when tuning (never a service option: truth exists only here)."""

    required_segments: tuple[str, ...] = ()


def simulate(config: ExoConfig, scenario: Scenario | str, *, side: str = "right",
             duration_s: float | None = None, reply_delay_ticks: tuple[int, int] = (1, 1),
             seed: int = 0, oracle_phase: bool = False,
             stall_probability: float = 0.0, stall_ticks: tuple[int, int] = (5, 20),
             late_reply_probability: float = 0.0, late_reply_ticks: tuple[int, int] = (10, 40),
             ) -> LockstepResult:
    """Run the chain; each reply becomes visible after a delay drawn uniformly from
    ``reply_delay_ticks`` (inclusive), modelling the jitter of a distributed loop.
    ``oracle_phase`` replaces the configured estimator with the true phase.

    ``stall_probability`` models a host that deschedules the controller: at each tick
    the loop may freeze for a number of ticks drawn from ``stall_ticks`` (inclusive).
    The physics, the wearer and the phase estimator go on meanwhile, the motor holding
    its last command. The whole torque process is frozen: phase estimates and CAN
    frames that arrive meanwhile are read (and stamped) one tick after the loop
    resumes, and the loop resumes with the whole gap as its time step (as
    ``PacedLoop`` does).

    ``late_reply_probability`` models the bus side of a starved host (the CAN server or
    the emulator descheduled): a command's reply and sensor frame then come
    ``late_reply_ticks`` late, and replies to later commands queue behind them.
    """
    scenario = load_scenario(scenario) if isinstance(scenario, str) else scenario
    duration = duration_s or scenario.duration_s
    ranges = ranges_for_firmware(config.can.firmware)
    source = build_source(config, scenario)
    estimator = TruthPhase() if oracle_phase else create_estimator(
        config.phase.estimator, config.phase.model_path, config.phase.model_members)
    controller = LegController(side, controller_params(config))
    emulator = MotorEmulatorCore.from_config(config.motor_emul, ranges, seed=config.run.seed)
    motor_id = config.torque.motor_ids[side]
    sign = config.torque.mounting_sign
    control_dt = 1.0 / config.torque.rate_hz
    imu_dt = 1.0 / source.rate_hz

    phase: PhaseEstimate | None = None
    phase_t: float | None = None
    reply: tuple[MitReply, float] | None = None
    sensor: tuple[TorqueSensorReading, float] | None = None
    pending: list[tuple[int, int, bytes]] = []  # (due tick, id, data)
    rng = np.random.default_rng(seed)
    tick = 0
    rows: list[tuple[float, ...]] = []
    states: list[str] = []
    sample = source.step()
    truth = sample.truth[side]
    controller.enable(0.0)
    t = 0.0
    stalled_until = 0
    last_step_t = 0.0
    # What the controller has read: (value, when it was read).
    seen_phase: tuple[PhaseEstimate | None, float | None] = (None, None)
    seen_reply: tuple[MitReply, float] | None = None
    seen_sensor: tuple[TorqueSensorReading, float] | None = None
    while t < duration:
        t += control_dt
        tick += 1
        if stall_probability > 0 and tick > stalled_until and rng.random() < stall_probability:
            stalled_until = tick + int(rng.integers(stall_ticks[0], stall_ticks[1] + 1))
        # Frames the emulator sent earlier arrive once their delay has passed.
        arrived = [p for p in pending if p[0] <= tick]
        pending = [p for p in pending if p[0] > tick]
        for _, arb_id, data in arrived:
            frame = classify_frame(arb_id, data, ranges)
            if isinstance(frame, MitReply):
                reply = (frame, t)
            elif isinstance(frame, TorqueSensorReading):
                sensor = (frame, t)
        while sample.t_s + imu_dt <= t:
            sample = source.step()
            truth = sample.truth[side]
            emulator.set_human_knee(side, truth.knee_angle_rad, truth.knee_velocity_rad_s)
            if isinstance(estimator, TruthPhase):
                walking = truth.walking and truth.phase_pct == truth.phase_pct
                phase = PhaseEstimate(
                    side=side, phase_pct=truth.phase_pct if walking else 0.0, confidence=1.0,
                    state=GaitState.WALKING if walking else GaitState.STANDING,
                    sim_time_s=sample.t_s)
                phase_t = t
            for segment in estimator.required_segments:
                imu = sample.imu[(side, segment)]
                out = estimator.update(sample.t_s, segment, imu.gyro, imu.accel)
                if out is not None:
                    phase = PhaseEstimate(
                        side=side, phase_pct=out.phase_pct, confidence=out.confidence,
                        state=GaitState.STANDING if out.standing else GaitState.WALKING,
                        sim_time_s=sample.t_s)
                    phase_t = t
        emulator.advance_to(t)
        if tick <= stalled_until:
            continue
        if tick > stalled_until + 1:  # the receive threads ran since the last tick
            resumed = t - last_step_t > 1.5 * control_dt
            seen_phase = _read(seen_phase, (phase, phase_t), t, resumed)  # type: ignore[arg-type]
            seen_reply = _read(seen_reply, reply, t, resumed)
            seen_sensor = _read(seen_sensor, sensor, t, resumed)
        phase_view, phase_seen_t = seen_phase
        reply_view, sensor_view = seen_reply, seen_sensor
        inputs = LegInputs(
            phase=phase_view, phase_received_s=phase_seen_t,
            sensor_torque_nm=sign * sensor_view[0].torque_nm if sensor_view else None,
            sensor_received_s=sensor_view[1] if sensor_view else None,
            reply=reply_view[0] if reply_view else None,
            reply_received_s=reply_view[1] if reply_view else None,
            output_velocity_rad_s=sign * reply_view[0].velocity if reply_view else None,
            knee_flexion_rad=-sign * reply_view[0].position if reply_view else None)
        out = controller.step(t, t - last_step_t, inputs)
        last_step_t = t
        data = frame_for(out.action, sign * out.command_nm, ranges)
        if data is not None:
            due = tick + int(rng.integers(reply_delay_ticks[0], reply_delay_ticks[1] + 1))
            if late_reply_probability > 0 and rng.random() < late_reply_probability:
                due += int(rng.integers(late_reply_ticks[0], late_reply_ticks[1] + 1))
            if pending:
                due = max(due, max(p[0] for p in pending))  # one bus: frames stay in order
            pending.extend((due, arb_id, frame_data)
                           for arb_id, frame_data in emulator.handle_frame(t, motor_id, data))
        states.append(out.state.name)
        measured = sign * sensor[0].torque_nm if sensor else 0.0
        rows.append((t, out.ref_nm, measured, out.command_nm, float(truth.walking),
                     truth.phase_pct, phase.phase_pct if phase else np.nan))
    arr = np.array(rows)
    return LockstepResult(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4] > 0.5,
                          arr[:, 5], arr[:, 6], states)
