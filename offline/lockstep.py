"""In-process lock-step simulation of the whole chain, on a simulated clock.

The very same cores the processes run — gait source, phase estimator, torque
controller, MIT codec, motor emulator — are stepped in one loop at 1 kHz, with the
CAN round trip modelled as a reply that is available one control tick later (as
in the distributed stack). No sockets, no sleeps: a 20 s walk takes a few seconds,
so it serves tuning, training-data generation and fast tests. It imports cores only:
it runs where neither zenoh nor python-can is installed
(tests/unit/test_lockstep_legs.py).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from exolink.can_codec import MitReply, TorqueSensorReading, classify_frame
from exolink.config import ExoConfig
from exolink.firmware_variants import ranges_for_firmware
from exolink.messages import GaitState, PhaseEstimate, PhaseSource
from exolink.scenario import Scenario, load_scenario
from services.imu_bridge.sources import open_source
from services.motor_emul.core import MotorEmulatorCore
from services.phase.estimators import configured_estimator, source_of
from services.torque.controller import ControllerParams, LegController, LegInputs, frame_for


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
    # exolink.messages.PhaseSource of the estimate each tick used (0 before the first).
    phase_source: np.ndarray = field(default_factory=lambda: np.array([], dtype=np.int8))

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


@dataclass
class _Leg:
    """One leg's controller and what its torque process has received and read."""

    side: str
    controller: LegController
    estimator: object
    motor_id: int
    phase: PhaseEstimate | None = None
    phase_t: float | None = None
    reply: tuple[MitReply, float] | None = None
    sensor: tuple[TorqueSensorReading, float] | None = None
    # What the controller has read: (value, when it was read).
    seen_phase: tuple[PhaseEstimate | None, float | None] = (None, None)
    seen_reply: tuple[MitReply, float] | None = None
    seen_sensor: tuple[TorqueSensorReading, float] | None = None
    rows: list[tuple[float, ...]] = field(default_factory=list)
    states: list[str] = field(default_factory=list)
    sources: list[int] = field(default_factory=list)
    fixed_source: PhaseSource = PhaseSource.UNKNOWN

    def result(self) -> LockstepResult:
        arr = np.array(self.rows)
        return LockstepResult(
            arr[:, 0],
            arr[:, 1],
            arr[:, 2],
            arr[:, 3],
            arr[:, 4] > 0.5,
            arr[:, 5],
            arr[:, 6],
            self.states,
            np.array(self.sources, dtype=np.int8),
        )


def simulate(
    config: ExoConfig, scenario: Scenario | str, *, side: str = "right", **options: object
) -> LockstepResult:
    """One leg of :func:`simulate_legs` (the chain as the single-leg stack ran it)."""
    return simulate_legs(config, scenario, sides=(side,), **options)[side]  # type: ignore[arg-type]


def simulate_legs(
    config: ExoConfig,
    scenario: Scenario | str,
    *,
    sides: tuple[str, ...] = ("left", "right"),
    duration_s: float | None = None,
    reply_delay_ticks: tuple[int, int] = (1, 1),
    seed: int = 0,
    oracle_phase: bool = False,
    stall_probability: float = 0.0,
    stall_ticks: tuple[int, int] = (5, 20),
    late_reply_probability: float = 0.0,
    late_reply_ticks: tuple[int, int] = (10, 40),
) -> dict[str, LockstepResult]:
    """Run the chain for ``sides`` (both legs by default, one emulator and one bus for
    them, as the stack runs); each reply becomes visible after a delay drawn uniformly
    from ``reply_delay_ticks`` (inclusive), modelling the jitter of a distributed loop.
    ``oracle_phase`` replaces the configured estimator with the true phase.

    ``stall_probability`` models a host that deschedules the controller: at each tick
    the loop may freeze for a number of ticks drawn from ``stall_ticks`` (inclusive).
    The physics, the wearer and the phase estimator go on meanwhile, the motors holding
    their last commands. The whole torque process is frozen: phase estimates and CAN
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
    source = open_source(config, scenario)
    params = ControllerParams.from_config(config.torque)
    legs = [
        _Leg(
            side,
            LegController(side, params),
            TruthPhase() if oracle_phase else configured_estimator(config.phase, source.rate_hz),
            config.torque.motor_ids[side],
        )
        for side in sides
    ]
    for leg in legs:
        leg.fixed_source = source_of(getattr(leg.estimator, "required_segments", ()))
    by_motor = {leg.motor_id: leg for leg in legs}
    by_sensor = {leg.motor_id: leg for leg in legs}
    emulator = MotorEmulatorCore.from_config(config.motor_emul, ranges, seed=config.run.seed)
    sign = config.torque.mounting_sign
    control_dt = 1.0 / config.torque.rate_hz
    imu_dt = 1.0 / source.rate_hz

    pending: list[tuple[int, int, bytes]] = []  # (due tick, id, data): one bus, in order
    rng = np.random.default_rng(seed)
    tick = 0
    samples = _samples(source)
    sample = next(samples)
    for leg in legs:
        leg.controller.enable(0.0)
    t = 0.0
    stalled_until = 0
    last_step_t = 0.0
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
            if isinstance(frame, MitReply) and frame.motor_id in by_motor:
                by_motor[frame.motor_id].reply = (frame, t)
            elif isinstance(frame, TorqueSensorReading) and frame.sensor_id in by_sensor:
                by_sensor[frame.sensor_id].sensor = (frame, t)
        while sample.t_s + imu_dt <= t:
            sample = next(samples)
            for leg in legs:
                _take_sample(leg, sample, emulator, t)
            for leg in legs:  # as the phase service: once both legs' estimates are out
                catch_up = getattr(leg.estimator, "catch_up", None)
                if catch_up is not None:
                    catch_up()
        emulator.advance_to(t)
        if tick <= stalled_until:
            continue
        resumed = t - last_step_t > 1.5 * control_dt
        commands: list[tuple[int, bytes]] = []
        for leg in legs:
            if tick > stalled_until + 1:  # the receive threads ran since the last tick
                leg.seen_phase = _read(
                    leg.seen_phase,
                    (leg.phase, leg.phase_t),
                    t,  # type: ignore[assignment]
                    resumed,
                )
                leg.seen_reply = _read(leg.seen_reply, leg.reply, t, resumed)
                leg.seen_sensor = _read(leg.seen_sensor, leg.sensor, t, resumed)
            phase_view, phase_seen_t = leg.seen_phase
            reply_view, sensor_view = leg.seen_reply, leg.seen_sensor
            inputs = LegInputs(
                phase=phase_view,
                phase_received_s=phase_seen_t,
                sensor_torque_nm=sign * sensor_view[0].torque_nm if sensor_view else None,
                sensor_received_s=sensor_view[1] if sensor_view else None,
                reply=reply_view[0] if reply_view else None,
                reply_received_s=reply_view[1] if reply_view else None,
                output_velocity_rad_s=sign * reply_view[0].velocity if reply_view else None,
                knee_flexion_rad=-sign * reply_view[0].position if reply_view else None,
            )
            out = leg.controller.step(t, t - last_step_t, inputs)
            data = frame_for(out.action, sign * out.command_nm, ranges)
            if data is not None:
                commands.append((leg.motor_id, data))
            truth = sample.truth[leg.side]
            leg.states.append(out.state.name)
            leg.sources.append(int(leg.phase.source) if leg.phase else 0)
            measured = sign * leg.sensor[0].torque_nm if leg.sensor else 0.0
            leg.rows.append(
                (
                    t,
                    out.ref_nm,
                    measured,
                    out.command_nm,
                    float(truth.walking),
                    truth.phase_pct,
                    leg.phase.phase_pct if leg.phase else np.nan,
                )
            )
        last_step_t = t
        if commands:
            # The legs' commands leave together; their replies share one delay.
            due = tick + int(rng.integers(reply_delay_ticks[0], reply_delay_ticks[1] + 1))
            if late_reply_probability > 0 and rng.random() < late_reply_probability:
                due += int(rng.integers(late_reply_ticks[0], late_reply_ticks[1] + 1))
            if pending:
                due = max(due, max(p[0] for p in pending))  # one bus: frames stay in order
            for motor_id, data in commands:
                pending.extend(
                    (due, arb_id, frame_data)
                    for arb_id, frame_data in emulator.handle_frame(t, motor_id, data)
                )
    return {leg.side: leg.result() for leg in legs}


SAMPLE_BLOCK = 100


def _samples(source: object) -> Iterator[Any]:
    """The source's samples; in blocks where it can make them at once (the synthetic
    gait's ``step_block``: the same samples at a quarter of the cost)."""
    block = getattr(source, "step_block", None)
    while True:
        if block is not None:
            yield from block(SAMPLE_BLOCK)
        else:
            yield source.step()  # type: ignore[attr-defined]


def _take_sample(leg: _Leg, sample: object, emulator: MotorEmulatorCore, t: float) -> None:
    """One IMU sample for one leg: the wearer's knee to the emulator, the estimator."""
    truth = sample.truth[leg.side]  # type: ignore[attr-defined]
    emulator.set_human_knee(leg.side, truth.knee_angle_rad, truth.knee_velocity_rad_s)
    estimator = leg.estimator
    if isinstance(estimator, TruthPhase):
        walking = truth.walking and truth.phase_pct == truth.phase_pct
        leg.phase = PhaseEstimate(
            side=leg.side,
            phase_pct=truth.phase_pct if walking else 0.0,
            confidence=1.0,
            state=GaitState.WALKING if walking else GaitState.STANDING,
            sim_time_s=sample.t_s,
        )  # type: ignore[attr-defined]
        leg.phase_t = t
    imus = sample.imu  # type: ignore[attr-defined]
    readings = {
        segment: (imu.gyro, imu.accel)
        for segment in estimator.required_segments  # type: ignore[attr-defined]
        if (imu := imus.get((leg.side, segment))) is not None
    }
    if len(readings) < len(estimator.required_segments) and not getattr(  # type: ignore[attr-defined]
        estimator, "accepts_partial_frames", False
    ):
        return  # a dropout: as in the phase service, this instant gives no estimate
    whole = getattr(estimator, "update_frame", None)
    if whole is not None and readings:
        outputs = [whole(sample.t_s, readings)]  # type: ignore[attr-defined]
    else:
        outputs = [
            estimator.update(sample.t_s, segment, *reading)  # type: ignore[attr-defined]
            for segment, reading in readings.items()
        ]
    for out in outputs:
        if out is not None:
            leg.phase = PhaseEstimate(
                side=leg.side,
                phase_pct=out.phase_pct,
                confidence=out.confidence,
                state=GaitState.STANDING if out.standing else GaitState.WALKING,
                sim_time_s=sample.t_s,  # type: ignore[attr-defined]
                source=getattr(estimator, "current_source", leg.fixed_source),
            )
            leg.phase_t = t
