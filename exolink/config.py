"""Configuration: one YAML file for the whole stack, plus ``--set key=value`` overrides.

Every service receives the same :class:`ExoConfig` and reads its own section, so
one file describes a whole deployment and the launcher only has to hand each
process the path. Models reject unknown keys so that a typo fails loudly instead
of silently running with a default.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from exolink import keys
from exolink.access import IDENTITIES
from exolink.actuator_profile import (
    DEFAULT_PROFILE,
    TABLE3_GAINS,
    ActuatorProfile,
    load_profile,
    read_parameter_file,
)
from exolink.can_codec import MAX_MOTOR_ID
from exolink.errors import ConfigError

Side = Literal["left", "right"]


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


class ZenohConfig(StrictModel):
    """Zenoh session settings. Defaults keep all traffic on loopback."""

    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    # Multicast scouting is off by design: our machines must never multicast.
    multicast_scouting: Literal[False] = False
    # Zenoh's own authentication and access control (exolink/access.py). ``identity``
    # is the user this session presents (with ``password``); ``dictionary_file`` holds
    # the credentials its listener accepts; ``access_control`` applies the identity's
    # rules to this session. ``exo up`` sets all four per run; unset, the session is open.
    identity: str | None = None
    password: str | None = Field(default=None, repr=False)
    dictionary_file: str | None = None
    access_control: bool = False
    # The CA certificate (PEM) a session trusts for its ``tls/`` endpoints: the compose
    # bring-up's router (``exo compose secrets``). Without it zenoh would trust the
    # public web's CAs, which never sign a private router's certificate.
    tls_root_ca: str | None = None

    @field_validator("listen", "connect")
    @classmethod
    def _explicit_tcp_endpoints(cls, endpoints: list[str]) -> list[str]:
        for endpoint in endpoints:
            if not endpoint.startswith(("tcp/", "tls/", "udp/", "unixsock-stream/")):
                raise ValueError(
                    f"zenoh endpoint {endpoint!r} must be explicit, e.g. tcp/127.0.0.1:7447"
                )
        return endpoints

    @model_validator(mode="after")
    def _credentials_complete(self) -> ZenohConfig:
        if self.identity is not None and self.identity not in IDENTITIES:
            raise ValueError(
                f"zenoh identity {self.identity!r} is not one of {', '.join(IDENTITIES)}"
            )
        if (self.identity is None) != (self.password is None):
            raise ValueError("zenoh identity and password go together")
        if self.access_control and (self.identity is None or self.dictionary_file is None):
            raise ValueError(
                "zenoh access_control needs an identity, its password and a dictionary_file"
            )
        if any(e.startswith("tls/") for e in self.listen):
            raise ValueError(
                "zenoh listen: the stack's sessions do not listen on TLS; the "
                "compose bring-up's router does (exo compose secrets)"
            )
        tls = [e for e in self.connect if e.startswith("tls/")]
        if tls and self.tls_root_ca is None:
            raise ValueError(
                f"zenoh endpoint {tls[0]!r} is TLS: set zenoh.tls_root_ca to the "
                "CA certificate that signed its router's (exo compose secrets "
                "writes both)"
            )
        return self


def leaves_loopback(interface: str) -> bool:
    """True for python-can backends that broadcast over IP multicast by design."""
    return "multicast" in interface.lower()


class CanConfig(StrictModel):
    """Which python-can bus to open. Only this differs between emulator and real actuator."""

    # exo-loopback (exolink/can_loopback.py): the stack's serverless bus between the
    # processes of this machine, no kernel vcan needed. "remote" with channel
    # ws://127.0.0.1:PORT/ uses a server for python-can's remote interface instead
    # (the launcher starts it); socketcan with vcan0 or can0 is a kernel or real bus.
    interface: str = "exo-loopback"
    channel: str = "exo"
    bitrate: int | None = None
    receive_own_messages: bool = False
    # MIT-mode float ranges differ between driver firmware versions (PAPER-NOTES).
    firmware: Literal["ak80-9-v1", "ak80-9-v2"] = "ak80-9-v1"

    @field_validator("interface")
    @classmethod
    def _stays_on_loopback(cls, interface: str) -> str:
        if leaves_loopback(interface):
            raise ValueError(
                f"CAN interface {interface!r} is forbidden: it multicasts on the network"
            )
        return interface


class RunConfig(StrictModel):
    """Per-run bookkeeping the launcher fills in."""

    stats_dir: str | None = None
    status_period_s: float = Field(default=0.5, gt=0)
    seed: int = 0
    gil_switch_interval_s: float = Field(default=0.0002, gt=0, le=0.005)
    # exo up: per-run Zenoh credentials and access rules for every process it starts
    # (exolink/access.py); false leaves the run's sessions open to any local process.
    access_control: bool = True
    # The exoskeleton this stack drives: every Zenoh key is exo/{device}/... (exolink/keys),
    # so exoskeletons on one network (a clinic's, through a router) share no topic.
    device: str = keys.DEFAULT_DEVICE
    # Whether the run's own operator (exo torque --run-dir on this host) may enable,
    # disable or reset the exo. A clinic's exo (exo fleet up) sets false: only its
    # station's operator, through the uplink, commands it (docs/fleet.md).
    local_operator: bool = True

    @field_validator("device")
    @classmethod
    def _device_is_one_key_chunk(cls, value: str) -> str:
        return keys.check_device(value)


class ImuBridgeConfig(StrictModel):
    """The IMU stream (services/imu_bridge; docs/gait.md describes the sources)."""

    # Which ImuSource feeds the stream: the synthetic gait model, a CSV recording replayed
    # through the same IMU synthesis, a live IMU through services/imu_bridge/live_driver,
    # or the IMU topics of an MCAP recording made by `exo record` (mcap_replay.py).
    source: Literal["synthetic", "csv", "live", "mcap"] = "synthetic"
    # 200 Hz: the learned estimators step at 100 Hz whatever the IMU rate, and every frame
    # costs the bridge, the phase service and each reader a wake-up (docs/performance.md,
    # change 28); the gait-real recordings are 200 Hz too. Learned estimators need a
    # whole multiple of their 100 Hz.
    rate_hz: float = Field(default=200.0, gt=0, le=2000)
    # Pacing: 1.0 streams in real time, 2.0 twice as fast. as_fast_as_possible skips pacing
    # altogether (offline replays only: subscribers must keep up). A live source is paced
    # by its hardware and ignores both.
    replay_speed: float = Field(default=1.0, gt=0, le=1000)
    as_fast_as_possible: bool = False
    # source "csv": the recording, its column map (a YAML file or an inline mapping; None is
    # the gait-real format) and whether to start over at the end (time keeps increasing).
    csv_path: str | None = None
    csv_columns: str | dict[str, Any] | None = None
    # What times the replayed hip motion: the thighs' crossings (from the angles alone),
    # the heel-contact column, or nothing (csv_replay.py, step 2).
    csv_hip_clock: Literal["thighs", "contacts", "still"] = "thighs"
    loop: bool = False
    # source "mcap": the recording (IMU and truth topics are replayed; loop applies too).
    mcap_path: str | None = None
    # Whose IMU stream to replay from a recording of several exoskeletons (run.device).
    mcap_device: str | None = None
    # source "live": a serial device or a file/FIFO with the ASCII line format.
    live_port: str | None = None
    live_baudrate: int = Field(default=115200, gt=0)
    live_timeout_s: float = Field(default=1.0, gt=0)
    speed_mps: float = Field(default=1.0, ge=0.0, le=2.5)
    height_m: float = Field(default=1.55, gt=0.5, lt=2.5)
    mass_kg: float = Field(default=45.0, gt=5, lt=200)
    scenario: str | None = None
    duration_s: float | None = Field(default=None, gt=0)
    seed: int | None = None
    # The stream starts only once these services are alive, so nothing is missed.
    wait_for: list[str] = Field(default_factory=list)
    wait_timeout_s: float = Field(default=30.0, gt=0)
    # Simulation truths leave in batches of this much stream time (one batch per leg; 0
    # sends each sample at once): no control decision waits on them, and the emulator
    # plays the knee back a jitter delay late (motor_emul.knee_playback_delay_s), which
    # must cover the batch.
    truth_batch_s: float = Field(default=0.02, ge=0, le=0.2)

    @property
    def truth_batch_samples(self) -> int:
        return max(1, round(self.truth_batch_s * self.rate_hz))


class PhaseConfig(StrictModel):
    # services/phase/estimators.py REGISTRY; docs/phase.md compares them. The LSTM, the
    # paper's method, by default; the oscillator is the paper's baseline, kept to compare.
    estimator: Literal["oscillator", "stride_timer", "lstm", "cnn", "lstm_thigh", "cnn_thigh"] = (
        "lstm"
    )
    # While a leg's shank IMU is lost (absent, NaN, stuck or out of range), a thigh-only
    # network estimates that leg (services/phase/sensor_fallback.py). auto: cnn_thigh for
    # the lstm and the cnn (estimators.AUTO_FALLBACK), none for those that need no shank.
    fallback: Literal["auto", "none", "lstm_thigh", "cnn_thigh", "oscillator"] = "auto"
    # Heel strikes of the restarted primary, with the shank usable all along, before it
    # takes over again from the fallback.
    fallback_return_strides: int = Field(default=3, ge=1, le=50)
    # Identical readings in a row that make an IMU "stuck" (6 frames: 30 ms at 200 Hz).
    sensor_stuck_frames: int = Field(default=6, ge=2, le=1000)
    sides: list[Side] = Field(default_factory=lambda: ["left", "right"])
    # lstm/cnn: a trained bundle (.npz with its .json model card); None = the committed
    # weights in services/phase/weights/. Input set, window and rates come from its card.
    model_path: str | None = None
    # An ensemble bundle (several networks averaged): run only its first N members (best
    # validation loss first; 1 = the single best network, cheapest). None = all of them.
    model_members: int | None = Field(default=None, ge=1)
    # IMU frames waiting for the estimation thread (services/phase/node.py); when it is
    # full the oldest gives way. 4096 is 20 s at 200 Hz: a hiccup or a fast replay loses
    # nothing. 1 keeps only the newest frame (docs/phase.md says what that costs).
    frame_queue: int = Field(default=4096, ge=1, le=65536)


def _check_motor_ids(section: str, motor_ids: dict[str, int]) -> None:
    for side, motor_id in motor_ids.items():
        if not 1 <= motor_id <= MAX_MOTOR_ID:
            raise ValueError(
                f"{section}.motor_ids.{side} is {motor_id}: an MIT-mode motor id "
                f"is 1-{MAX_MOTOR_ID}"
            )
    if len(set(motor_ids.values())) != len(motor_ids):
        raise ValueError(
            f"{section}.motor_ids {motor_ids}: each leg needs its own motor id "
            "(two legs on one id would both obey either leg's commands)"
        )


class TorqueConfig(StrictModel):
    # The exo is bilateral: both legs unless a config says otherwise.
    sides: list[Side] = Field(default_factory=lambda: ["left", "right"])
    motor_ids: dict[Side, int] = Field(default_factory=lambda: {"right": 1, "left": 2})
    rate_hz: float = Field(default=1000.0, gt=0, le=5000)
    # The TorqueStates of this many ticks leave together (every tick is kept,
    # each stamped at its own CAN send): one Zenoh wake-up per batch, not per tick.
    # Nothing in the control chain reads them; 1 publishes every tick at once.
    telemetry_batch_ticks: int = Field(default=10, ge=1, le=100)
    peak_assist_nm: float = Field(default=7.5, ge=0, le=30)
    max_torque_nm: float = Field(default=12.0, gt=0, le=30)
    # Bounds of the safety-relevant numbers (docs/safety.md, "Config bounds"): past them
    # a setting no longer protects anything. A torque rate over 20 000 N·m/s reaches the
    # 30 N·m ceiling in 1.5 ms, i.e. no rate limit at 1 kHz.
    max_rate_nm_per_s: float = Field(default=2500.0, gt=0, le=20000)
    # Stale-phase deadline. A killed phase service is caught sooner, through its
    # liveliness token; this bound covers a live but silent or stalled one: 16 ms (3
    # estimates at 200 Hz, 8 at 500), so a frozen estimator's last estimate stops driving the
    # motor within 20 ms (docs/safety.md, the kill matrix; it was 30 ms). At most
    # 200 ms: a fifth of a stride at 1 Hz cadence, an estimate that old is a different
    # moment of the gait.
    phase_timeout_s: float = Field(default=0.016, gt=0, le=0.2)
    # Move the loop's ticks until each phase estimate is sent this long before one, so an
    # estimate does not wait up to a whole period for the tick that takes it in
    # (services/torque/tick_alignment.py); the margin then adapts to the transport.
    align_ticks_to_phase: bool = True
    tick_alignment_margin_s: float = Field(default=0.0003, gt=0, le=0.0005)
    # How long an aligned tick may wait for an estimate that is due but late (0: never),
    # instead of leaving it to the next tick (services/torque/tick_alignment.py).
    phase_wait_s: float = Field(default=0.0005, ge=0, le=0.0005)
    # A command unanswered this long zeroes the torque. 30 ms, like the phase deadline:
    # the round trip through the emulated bus of a starved host passes 10 ms now and
    # then, and each needless hard zero cost more tracking than the late reply itself
    # (lock-step, 0.3 % of replies 8-25 ms late: 11.3 % of peak at 10 ms, 2.9 % at 30 ms).
    can_reply_timeout_s: float = Field(default=0.030, gt=0, le=0.1)
    # Only silence this long latches FAULT, so one scheduling hiccup of a non-real-time
    # host does not end a session; at most 1 s of an unanswered actuator.
    can_fault_timeout_s: float = Field(default=0.250, gt=0, le=1.0)
    fade_time_s: float = Field(default=0.3, gt=0, le=5.0)
    # Tuned in the lock-step simulator (offline/lockstep.py) against the emulator for
    # robustness to 1-5 ms of reply jitter, not for the best case (docs/torque.md).
    # Non-negative: a negative gain turns the torque loop into positive feedback.
    # None takes the gains tuned for the actuator (its profile's "controller" section;
    # table3: kp 0.5, ki 200, kd 0; zhang2023-measured: 0.03, 100, 0.002, docs/can.md).
    kp: float | None = Field(default=None, ge=0, le=10)
    ki: float | None = Field(default=None, ge=0, le=5000)
    kd: float | None = Field(default=None, ge=0, le=1)
    # Feed-forward of the actuator's own drag n²·b_m and inertia n²·J_m, driven by the
    # wearer's knee velocity θ̇_2 − τ̇_a/k_c (services/torque/feed_forward.py). None takes
    # each from the actuator (motor_emul.actuator_profile, or its actuator_file and k_c
    # override): n²·b_m, n²·J_m and k_c (table3: 0.81, 6.52e-4, 172). A number replaces
    # it; 0 turns that term off (docs/torque.md).
    velocity_ff_nms_per_rad: float | None = Field(default=None, ge=0, le=10)
    inertia_ff_kgm2: float | None = Field(default=None, ge=0, le=0.1)
    velocity_ff_cutoff_hz: float = Field(default=20.0, gt=0, le=500)
    # Feed-forward of the reference's own dynamics through the coupling,
    # (n²J_m·τ̈_ref + n²b_m·τ̇_ref)/k_c, from the same three settings (feed_forward.py).
    reference_ff: bool = True
    reference_ff_cutoff_hz: float = Field(default=40.0, gt=0, le=500)
    coupling_stiffness_nm_per_rad: float | None = Field(default=None, ge=0, le=10000)
    # Advance each phase estimate by its age at the wearer's cadence (≤ phase_timeout_s).
    phase_extrapolation: bool = True
    # Knee range of motion from the encoder (flexion positive, 0 = zeroed extended):
    # outside it the leg FAULTs (mis-mounted exo, or a joint forced out of its range).
    knee_min_rad: float = Field(default=-0.35, ge=-1.0, le=0.0)
    knee_max_rad: float = Field(default=2.1, gt=0.5, le=2.6)
    # Actuator frame = mounting_sign × assistance frame (Eq. 13 profile: extension
    # positive; the emulator and an AK80-9 on a right knee: flexion positive).
    mounting_sign: Literal[1, -1] = -1

    @model_validator(mode="after")
    def _consistent(self) -> TorqueConfig:
        _check_motor_ids("torque", self.motor_ids)
        missing = [side for side in self.sides if side not in self.motor_ids]
        if missing:
            raise ValueError(
                f"torque.sides {self.sides} but torque.motor_ids has no id for {', '.join(missing)}"
            )
        if len(set(self.sides)) != len(self.sides):
            raise ValueError(f"torque.sides {self.sides} names a leg twice")
        if self.peak_assist_nm > self.max_torque_nm:
            raise ValueError(
                f"torque.peak_assist_nm {self.peak_assist_nm} is above "
                f"torque.max_torque_nm {self.max_torque_nm}"
            )
        if self.can_reply_timeout_s > self.can_fault_timeout_s:
            raise ValueError(
                f"torque.can_reply_timeout_s {self.can_reply_timeout_s} is above "
                f"torque.can_fault_timeout_s {self.can_fault_timeout_s}: a late "
                "reply must zero the torque before silence latches FAULT"
            )
        if self.knee_min_rad >= self.knee_max_rad:
            raise ValueError("torque.knee_min_rad must be below torque.knee_max_rad")
        return self


CanFaultKind = Literal[
    "drop", "delay", "silence", "encoder_stuck", "current_bias", "over_temperature"
]
CAN_FAULT_KINDS: tuple[str, ...] = (
    "drop",
    "delay",
    "silence",
    "encoder_stuck",
    "current_bias",
    "over_temperature",
)


def check_can_fault(kind: str, value: float | None, duration_s: float | None) -> None:
    """The value rules of one emulator fault (docs/can.md, "Fault injection"); raises ValueError.

    drop: probability in (0, 1]; delay: ms > 0; current_bias: amperes (non-zero);
    over_temperature: optional heating ramp °C/s > 0; silence and encoder_stuck take no value.
    """
    if kind not in CAN_FAULT_KINDS:
        raise ValueError(f"unknown CAN fault kind {kind!r}; known: {CAN_FAULT_KINDS}")
    if duration_s is not None and not duration_s > 0:
        raise ValueError(f"CAN fault {kind}: duration_s must be > 0, got {duration_s}")
    if kind == "drop" and (value is None or not 0.0 < value <= 1.0):
        raise ValueError("a drop fault needs value = drop probability in (0, 1]")
    if kind == "delay" and (value is None or not 0.0 < value <= 1000.0):
        raise ValueError("a delay fault needs value = delay in ms, in (0, 1000]")
    if kind == "current_bias" and (value is None or value == 0.0 or abs(value) > 100.0):
        raise ValueError("a current_bias fault needs value = bias in A, non-zero, |value| <= 100")
    if kind == "over_temperature" and value is not None and not 0.0 < value <= 1000.0:
        raise ValueError("an over_temperature fault's value is a heating ramp in °C/s, > 0")
    if kind in ("silence", "encoder_stuck") and value is not None:
        raise ValueError(f"a {kind} fault takes no value")


class CanFaultConfig(StrictModel):
    """One injected emulator fault, on the emulator's clock (seconds since the node started)."""

    kind: CanFaultKind
    start_s: float = Field(default=0.0, ge=0)
    # None: until the end of the run.
    duration_s: float | None = Field(default=None, gt=0)
    value: float | None = None
    # None: every emulated motor.
    side: Side | None = None

    @model_validator(mode="after")
    def _value_for_kind(self) -> CanFaultConfig:
        check_can_fault(self.kind, self.value, self.duration_s)
        return self


class MotorEmulConfig(StrictModel):
    """The emulated actuators (services/motor_emul); the default actuator is the measured
    twin of the paper's (zhang2023-measured: Table 3 with b_m and k_c fitted)."""

    motor_ids: dict[Side, int] = Field(default_factory=lambda: {"right": 1, "left": 2})
    # The driver zeroes its current when commands stop this long (the AK80-9 firmware's
    # CAN timeout); at most 0.5 s.
    watchdog_s: float = Field(default=0.050, gt=0, le=0.5)
    # The actuator emulated: a shipped profile by name (exolink/actuator_profiles: table3,
    # zhang2023-measured) or a profile file that `exo emulator calibrate` wrote.
    actuator_profile: str = DEFAULT_PROFILE
    # A bare parameter file written by ActuatorParams.to_json; it replaces the profile's
    # parameters (the profile's firmware settings stay).
    actuator_file: str | None = None
    # Human-exo coupling (Eq. 5) overrides; None keeps the actuator's (table3: k_c 172, b_c 0).
    k_c_nm_per_rad: float | None = Field(default=None, ge=0)
    b_c_nms_per_rad: float | None = Field(default=None, ge=0)
    physics_dt_s: float = Field(default=50e-6, gt=0, le=1e-3)
    # The driver's PI current loop; None takes the profile's (1 kHz in both shipped ones).
    current_loop_bandwidth_hz: float | None = Field(default=None, gt=0)
    over_temperature_c: float = Field(default=100.0, gt=25)
    torque_noise_std_nm: float = Field(default=0.02, ge=0)
    # How long the emulator waits for a frame before it advances on its own. The physics
    # is integrated up to each frame's bus time whatever this is, and a delayed reply
    # shortens the wait to its due time; so this only bounds how late the knee truth and
    # a scenario's fault release are looked at while the bus is silent. With traffic at
    # 1 kHz, 1 ms here woke the emulator twice per command (docs/performance.md).
    recv_timeout_s: float = Field(default=0.005, gt=0, le=0.02)
    # Jitter buffer between the truth stream and the emulated wearer's knee.
    knee_playback_delay_s: float = Field(default=0.040, ge=0, le=0.5)
    # Injected faults (services/motor_emul/faults.py); scenario files add can_fault events.
    faults: list[CanFaultConfig] = Field(default_factory=list)
    # A stuck encoder is reported as ENCODER this long after it freezes (docs/can.md).
    encoder_fault_detect_s: float = Field(default=0.005, ge=0, le=1.0)

    @model_validator(mode="after")
    def _unique_motor_ids(self) -> MotorEmulConfig:
        _check_motor_ids("motor_emul", self.motor_ids)
        return self

    @field_validator("actuator_profile")
    @classmethod
    def _known_profile(cls, value: str) -> str:
        load_profile(value)  # a clear error at load time, not when the emulator starts
        return value

    def profile(self) -> ActuatorProfile:
        return load_profile(self.actuator_profile)

    def actuator_parameters(self) -> dict[str, float]:
        """The emulated actuator's parameters (ActuatorParams fields): the profile's, or
        the bare parameter file's in their place, with the coupling overrides."""
        if self.actuator_file is not None:
            parameters = read_parameter_file(self.actuator_file)
        else:
            parameters = dict(self.profile().parameters)
        if self.k_c_nm_per_rad is not None:
            parameters["k_c"] = float(self.k_c_nm_per_rad)
        if self.b_c_nms_per_rad is not None:
            parameters["b_c"] = float(self.b_c_nms_per_rad)
        return parameters

    def firmware_current_loop_hz(self) -> float:
        if self.current_loop_bandwidth_hz is not None:
            return self.current_loop_bandwidth_hz
        return self.profile().firmware.get("current_loop_bandwidth_hz", 1000.0)


class OptimizerConfig(StrictModel):
    """Actuator-design queryable; docs/optimizer.md explains every modelling choice."""

    cache_size: int = Field(default=256, ge=1)
    # K in V = K·(τ_r − τ_a): Eq. 6/8's k_p·k_i read as K·k_t (the paper's "k_p = 1").
    controller_gain_v_per_nm: float = Field(default=1.0, ge=0)
    # Wearable stiffness k_c; None calibrates Eq. 8 to calibration_hz at (0.039 m, 9:1).
    k_c_nm_per_rad: float | None = Field(default=None, gt=0)
    calibration_hz: float = Field(default=40.0, gt=0)
    backdrive_metric: Literal["rms", "peak"] = "rms"
    torque_limit: Literal["tau_m_max", "current"] = "tau_m_max"
    knee_frequency_hz: float = Field(default=1.0, gt=0)


class ExoConfig(StrictModel):
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    can: CanConfig = Field(default_factory=CanConfig)
    run: RunConfig = Field(default_factory=RunConfig)
    imu_bridge: ImuBridgeConfig = Field(default_factory=ImuBridgeConfig)
    phase: PhaseConfig = Field(default_factory=PhaseConfig)
    torque: TorqueConfig = Field(default_factory=TorqueConfig)
    motor_emul: MotorEmulConfig = Field(default_factory=MotorEmulConfig)
    optimizer: OptimizerConfig = Field(default_factory=OptimizerConfig)

    @model_validator(mode="after")
    def _torque_tuning_from_the_actuator(self) -> ExoConfig:
        torque = self.torque
        if None in (torque.kp, torque.ki, torque.kd):
            # A bare actuator file carries no tuning of its own: table3's gains apply.
            tuned = {} if self.motor_emul.actuator_file else self.motor_emul.profile().controller
            gains = {**TABLE3_GAINS, **tuned}
            for name in ("kp", "ki", "kd"):
                if getattr(torque, name) is None:
                    setattr(torque, name, float(gains[name]))
        if None in (
            torque.velocity_ff_nms_per_rad,
            torque.inertia_ff_kgm2,
            torque.coupling_stiffness_nm_per_rad,
        ):
            p = self.motor_emul.actuator_parameters()
            n2 = p["gear_ratio"] ** 2
            if torque.velocity_ff_nms_per_rad is None:
                torque.velocity_ff_nms_per_rad = n2 * p["b_m"]
            if torque.inertia_ff_kgm2 is None:
                torque.inertia_ff_kgm2 = n2 * p["j_m"]
            if torque.coupling_stiffness_nm_per_rad is None:
                torque.coupling_stiffness_nm_per_rad = p["k_c"]
        return self

    @model_validator(mode="after")
    def _torque_and_emulator_agree(self) -> ExoConfig:
        for side in self.torque.sides:
            emulated = self.motor_emul.motor_ids.get(side)
            if emulated is not None and emulated != self.torque.motor_ids[side]:
                raise ValueError(
                    f"the {side} leg is motor {self.torque.motor_ids[side]} for torque but "
                    f"{emulated} for motor_emul: torque.motor_ids and motor_emul.motor_ids "
                    "must agree"
                )
        return self

    @model_validator(mode="after")
    def _truth_batch_within_playback_delay(self) -> ExoConfig:
        bridge = self.imu_bridge
        batch_s = bridge.truth_batch_samples / (bridge.rate_hz * bridge.replay_speed)
        if bridge.truth_batch_samples > 1 and batch_s >= self.motor_emul.knee_playback_delay_s:
            # The emulator would run out of knee samples at the end of every batch.
            raise ValueError(
                f"imu_bridge.truth_batch_s spans {batch_s * 1e3:.0f} ms of wall time, not "
                f"less than motor_emul.knee_playback_delay_s "
                f"({self.motor_emul.knee_playback_delay_s * 1e3:.0f} ms): lower the batch or "
                "raise the delay"
            )
        return self


def _set_path(tree: dict[str, Any], dotted_key: str, value: Any) -> None:
    parts = dotted_key.split(".")
    node = tree
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {dotted_key!r}: {part!r} is not a section")
        node = child
    node[parts[-1]] = value


def parse_override(override: str) -> tuple[str, Any]:
    """Split ``key.path=value``; the value is parsed as YAML so numbers and lists work."""
    key, sep, raw = override.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {override!r} must look like section.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {override!r}: value is not valid YAML: {exc}") from exc
    return key.strip(), value


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> ExoConfig:
    """Build the config from an optional YAML/JSON file and ``key=value`` overrides."""
    tree: dict[str, Any] = {}
    if path is not None:
        file = Path(path)
        try:
            text = file.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read config file {file}: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"config file {file} is not UTF-8 text: {exc}") from exc
        try:
            loaded = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {file} is not valid YAML: {exc}") from exc
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {file} must hold a mapping at the top level")
        tree = loaded
    for override in overrides:
        key, value = parse_override(override)
        _set_path(tree, key, value)
    try:
        return ExoConfig.model_validate(tree)
    except ValidationError as exc:
        raise ConfigError(f"invalid configuration: {exc}") from exc


def dump_config(config: ExoConfig, path: str | Path) -> None:
    """Write a config the services can load back (JSON is valid YAML)."""
    Path(path).write_text(json.dumps(config.model_dump(mode="json"), indent=2))
