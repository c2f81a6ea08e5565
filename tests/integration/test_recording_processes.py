"""The recorder, recovery and replay as real processes on loopback (Zenoh + CAN).

Two short live recordings are made here, each by real services (imu_bridge, phase)
and a real ``exo record`` process; one is SIGKILLed mid-run and recovered.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
import zenoh

from deploy.recording.replay_check import offline_phase, phase_signature
from exolink import keys
from exolink.can_bus import remote_channel_url, remote_server_command
from exolink.config import ExoConfig, ZenohConfig, dump_config
from exolink.messages import PhaseEstimate
from exolink.recording.reading import iter_messages
from exolink.zenoh_session import open_session
from tests.conftest import connect_remote_bus, free_port, wait_until

DEVICE_KEYS = keys.for_device()

pytestmark = pytest.mark.integration

EXO = [sys.executable, "-m", "deploy.cli"]
REPO = Path(__file__).resolve().parents[2]
IMU_RATE_HZ = round(ExoConfig().imu_bridge.rate_hz)  # the stream the tests record


class Processes:
    """Real child processes, torn down (SIGKILL at worst) however the test ends."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.running: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        self.logs.mkdir(parents=True, exist_ok=True)
        env = dict(
            os.environ,
            PYTHONUNBUFFERED="1",
            PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        )
        with (self.logs / f"{name}.log").open("wb") as log:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
        self.running[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def stop(self, name: str, timeout_s: float = 20.0) -> int:
        proc = self.running[name]
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise AssertionError(f"{name} ignored SIGTERM:\n{self.log(name)}") from None

    def close(self) -> None:
        for proc in self.running.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def endpoints(*names: str) -> dict[str, str]:
    return {name: f"tcp/127.0.0.1:{free_port()}" for name in names}


def mesh(eps: dict[str, str], me: str) -> ZenohConfig:
    return ZenohConfig(listen=[eps[me]], connect=[ep for n, ep in eps.items() if n != me])


# Bit-exact replay into a live process holds for an estimator that reads one key per leg:
# one that fuses thigh and shank depends on how Zenoh interleaves the two topics, which
# a replay does not reproduce (docs/recording.md). The offline re-run is exact for all.
SINGLE_KEY_ESTIMATOR = "oscillator"


def write_config(tmp: Path, name: str, eps: dict[str, str], **updates: object) -> Path:
    config = ExoConfig(zenoh=mesh(eps, name))
    config.run.stats_dir = str(tmp / "stats")
    for dotted, value in updates.items():
        section, field = dotted.split("__")
        setattr(getattr(config, section), field, value)
    path = tmp / f"config-{name}.json"
    dump_config(config, path)
    return path


def stats(tmp: Path, service: str) -> dict:
    return json.loads((tmp / "stats" / f"{service}.json").read_text())


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Processes]:
    p = Processes(tmp_path / "logs")
    try:
        yield p
    finally:
        p.close()


@pytest.fixture(scope="module")
def live_recording(tmp_path_factory) -> Iterator[tuple[Path, Path]]:
    """A 4 s walk recorded from real imu_bridge and phase processes (no CAN)."""
    tmp = tmp_path_factory.mktemp("live")
    p = Processes(tmp / "logs")
    eps = endpoints("recorder", "phase", "imu_bridge")
    out = tmp / "walk.mcap"
    try:
        p.start(
            "recorder",
            [
                *EXO,
                "record",
                "--config",
                str(write_config(tmp, "recorder", eps)),
                "--out",
                str(out),
                "--no-can",
            ],
        )
        p.start(
            "phase",
            [
                *EXO,
                "run",
                "phase",
                "--config",
                str(write_config(tmp, "phase", eps, phase__estimator=SINGLE_KEY_ESTIMATOR)),
            ],
        )
        bridge = p.start(
            "imu_bridge",
            [
                *EXO,
                "run",
                "imu_bridge",
                "--config",
                str(
                    write_config(
                        tmp,
                        "imu_bridge",
                        eps,
                        imu_bridge__scenario="walk-1.0",
                        imu_bridge__duration_s=4.0,
                        imu_bridge__wait_for=["phase", "recorder"],
                    )
                ),
            ],
        )
        assert bridge.wait(timeout=90) == 0, p.log("imu_bridge")
        assert p.stop("phase") == 0, p.log("phase")
        assert p.stop("recorder") == 0, p.log("recorder")
        yield tmp, out
    finally:
        p.close()


def test_recording_holds_every_published_message_without_gaps(live_recording) -> None:
    tmp, out = live_recording
    result = subprocess.run(
        [*EXO, "check", str(out), "--json"], capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
    check = json.loads(result.stdout)
    assert check["ok"] and check["sequence_gaps"] == 0
    published = {**stats(tmp, "imu_bridge")["published"], **stats(tmp, "phase")["published"]}
    assert len(published) == 5  # the IMU frame, 2 truths, 2 phase estimates
    for key, n in published.items():
        topic = check["topics"][key]
        assert (topic["messages"], topic["first_seq"], topic["last_seq"]) == (n, 1, n), key
    recorder = stats(tmp, "recorder")["metrics"]["recording"]
    assert recorder["sequence_gaps"] == 0 and recorder["bytes"] == out.stat().st_size


def test_offline_rerun_of_the_estimator_reproduces_phase_bit_for_bit(live_recording) -> None:
    _, out = live_recording
    recorded = {(m.side, m.imu_seq): phase_signature(m) for m in _recorded_phase(out)}
    config = ExoConfig()
    config.phase.estimator = SINGLE_KEY_ESTIMATOR
    rerun = offline_phase(out, config)
    assert len(recorded) == 2 * 4 * IMU_RATE_HZ
    assert rerun == recorded


def _recorded_phase(path: Path) -> list[PhaseEstimate]:
    return [
        m.message()
        for m in iter_messages(path)  # type: ignore[misc]
        if m.topic in (DEVICE_KEYS.phase("left"), DEVICE_KEYS.phase("right"))
    ]


def test_replay_through_a_live_phase_service_is_bit_exact(live_recording, procs, tmp_path) -> None:
    """exo replay republishes the recorded IMU payloads unchanged; a fresh phase service
    fed with them publishes the recorded estimates again, bit for bit."""
    _, out = live_recording
    eps = endpoints("phase", "replay", "collector")
    got_imu: list[tuple[str, bytes]] = []
    got_phase: dict[tuple[str, int], bytes] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        with lock:
            if key == DEVICE_KEYS.imu_frame:
                got_imu.append((key, payload))
            else:
                m = PhaseEstimate.decode(payload)
                got_phase[(m.side, m.imu_seq)] = phase_signature(m)

    with open_session(mesh(eps, "collector")) as session:
        subs = [
            session.declare_subscriber(DEVICE_KEYS.imu_frame, on_sample),
            session.declare_subscriber(DEVICE_KEYS.all_phase, on_sample),
        ]
        token = session.liveliness().declare_token(DEVICE_KEYS.alive("collector"))
        procs.start(
            "phase",
            [
                *EXO,
                "run",
                "phase",
                "--config",
                str(write_config(tmp_path, "phase", eps, phase__estimator=SINGLE_KEY_ESTIMATOR)),
            ],
        )
        replay = procs.start(
            "replay",
            [
                *EXO,
                "replay",
                str(out),
                "--fast",
                "--topic",
                DEVICE_KEYS.imu_frame,
                "--no-can",
                "--config",
                str(write_config(tmp_path, "replay", eps)),
                "--wait-for",
                "phase",
                "--wait-for",
                "collector",
            ],
        )
        assert replay.wait(timeout=90) == 0, procs.log("replay")
        recorded_imu = [
            (m.topic, m.payload()) for m in iter_messages(out) if m.topic == DEVICE_KEYS.imu_frame
        ]
        assert wait_until(lambda: len(got_imu) >= len(recorded_imu), 20)
        expected = {(m.side, m.imu_seq): phase_signature(m) for m in _recorded_phase(out)}
        assert wait_until(lambda: len(got_phase) >= len(expected), 20), procs.log("phase")
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    assert procs.stop("phase") == 0
    by_key = sorted(got_imu, key=lambda kp: kp[0])
    assert by_key == sorted(recorded_imu, key=lambda kp: kp[0])  # same bytes, same order per key
    assert got_phase == expected


def test_replay_to_another_device_reaches_that_device_only(live_recording, procs, tmp_path) -> None:
    """--to-device sends a recording's topics as another exoskeleton's: a phase service
    running as exo9 computes the recorded estimates again, and nothing arrives under the
    device the recording was made on."""
    _, out = live_recording
    target = keys.for_device("exo9")
    eps = endpoints("phase", "replay", "collector")
    got_phase: dict[tuple[str, int], bytes] = {}
    on_the_old_device: list[str] = []
    lock = threading.Lock()

    def on_phase(sample: zenoh.Sample) -> None:
        m = PhaseEstimate.decode(sample.payload.to_bytes())
        with lock:
            got_phase[(m.side, m.imu_seq)] = phase_signature(m)

    with open_session(mesh(eps, "collector")) as session:
        subs = [
            session.declare_subscriber(target.all_phase, on_phase),
            session.declare_subscriber(
                DEVICE_KEYS.all_data, lambda s: on_the_old_device.append(str(s.key_expr))
            ),
        ]
        token = session.liveliness().declare_token(target.alive("collector"))
        phase_config = write_config(
            tmp_path,
            "phase",
            eps,
            phase__estimator=SINGLE_KEY_ESTIMATOR,
            run__device=target.device,
        )
        procs.start("phase", [*EXO, "run", "phase", "--config", str(phase_config)])
        replay = procs.start(
            "replay",
            [
                *EXO,
                "replay",
                str(out),
                "--fast",
                "--topic",
                DEVICE_KEYS.imu_frame,
                "--to-device",
                target.device,
                "--no-can",
                "--config",
                str(write_config(tmp_path, "replay", eps)),
                "--wait-for",
                "phase",
                "--wait-for",
                "collector",
            ],
        )
        assert replay.wait(timeout=90) == 0, procs.log("replay")
        expected = {(m.side, m.imu_seq): phase_signature(m) for m in _recorded_phase(out)}
        assert wait_until(lambda: len(got_phase) >= len(expected), 20), procs.log("phase")
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    assert procs.stop("phase") == 0
    assert got_phase == expected
    assert on_the_old_device == []


def test_trace_reports_the_imu_to_phase_hop(live_recording) -> None:
    _, out = live_recording
    result = subprocess.run(
        [*EXO, "trace", str(out), "--json"], capture_output=True, text=True, timeout=60, check=True
    )
    hops = json.loads(result.stdout)["hops_ms"]
    assert hops["imu_to_phase"]["count"] == 2 * 4 * IMU_RATE_HZ
    assert 0 < hops["imu_to_phase"]["p50"] <= hops["imu_to_phase"]["p99"] < 1000
    assert hops["imu_to_can"]["count"] == 0  # no torque service in this recording


def test_convert_to_rrd_verifies_and_csv_has_every_row(live_recording, tmp_path) -> None:
    _, out = live_recording
    rrd = tmp_path / "walk.rrd"
    subprocess.run(
        [*EXO, "convert", str(out), "--to", "rrd", "--out", str(rrd)],
        check=True,
        capture_output=True,
        timeout=120,
    )
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run(
        [str(rerun), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr
    csv_dir = tmp_path / "csv"
    subprocess.run(
        [*EXO, "convert", str(out), "--to", "csv", "--out", str(csv_dir)],
        check=True,
        capture_output=True,
        timeout=120,
    )
    lines = (csv_dir / "exo_exo1_imu.csv").read_text().splitlines()
    assert lines[0].startswith("log_time_ns,")
    assert "right_thigh_gyro_0" in lines[0].split(",")
    assert len(lines) == 1 + 4 * IMU_RATE_HZ


def test_sigkilled_recorder_leaves_a_file_recovery_restores(tmp_path, procs) -> None:
    """SIGKILL mid-run; exo recover restores every message up to shortly before the kill."""
    port = free_port()
    procs.start("can_bus", remote_server_command(port))
    url = remote_channel_url(port)
    # The server is up before the recorder opens its own client.
    bus = connect_remote_bus(url, deadline_s=30.0)
    eps = endpoints("recorder", "imu_bridge")
    out = tmp_path / "killed.mcap"
    can_cfg = {"can__interface": "remote", "can__channel": url}
    recorder = procs.start(
        "recorder",
        [
            *EXO,
            "record",
            "--config",
            str(write_config(tmp_path, "recorder", eps, **can_cfg)),
            "--out",
            str(out),
        ],
    )
    procs.start(
        "imu_bridge",
        [
            *EXO,
            "run",
            "imu_bridge",
            "--config",
            str(
                write_config(
                    tmp_path,
                    "imu_bridge",
                    eps,
                    imu_bridge__scenario="walk-1.0",
                    imu_bridge__duration_s=30.0,
                    imu_bridge__wait_for=["recorder"],
                )
            ),
        ],
    )
    sent: list[int] = []  # stamp (ns) of CAN frame k, sent with k in its data
    try:
        assert wait_until(lambda: out.exists() and out.stat().st_size > 300_000, 60), procs.log(
            "recorder"
        )
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            sent.append(time.time_ns())
            bus.send(
                can.Message(
                    arbitration_id=0x555, is_extended_id=False, data=len(sent).to_bytes(4, "little")
                )
            )
            time.sleep(0.001)
        kill_ns = time.time_ns()
        recorder.send_signal(signal.SIGKILL)
        recorder.wait(timeout=10)
    finally:
        bus.shutdown()
    assert procs.stop("imu_bridge") == 0
    broken = subprocess.run(
        [*EXO, "check", str(out), "--json"], capture_output=True, text=True, timeout=60, check=False
    )
    assert broken.returncode == 1  # no summary, no footer: not a finished file
    fixed = tmp_path / "fixed.mcap"
    subprocess.run(
        [*EXO, "recover", str(out), "--out", str(fixed)],
        check=True,
        capture_output=True,
        timeout=120,
    )
    check = json.loads(
        subprocess.run(
            [*EXO, "check", str(fixed), "--json"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        ).stdout
    )
    assert check["ok"], check["problems"]
    published = stats(tmp_path, "imu_bridge")["published"]
    # Everything published more than the loss bound before the kill is in the file:
    # the recorder flushes every 50 ms; the bound leaves room for its queue on a busy host.
    bound_ns = 1_500_000_000
    last_stamp: dict[str, int] = {}
    frames: list[int] = []
    for msg in iter_messages(fixed):
        if msg.is_can:
            frame = msg.json()
            if frame["arbitration_id"] == 0x555:
                frames.append(int.from_bytes(bytes.fromhex(frame["data_hex"]), "little"))
        elif msg.topic == DEVICE_KEYS.imu_frame or "/truth/" in msg.topic:
            last_stamp[msg.topic] = msg.publish_time_ns
    assert set(last_stamp) == set(published)
    for key in published:
        topic = check["topics"][key]
        assert topic["first_seq"] == 1 and topic["gaps"] == 0, key
        assert last_stamp[key] >= kill_ns - bound_ns, (key, (kill_ns - last_stamp[key]) / 1e9)
    assert frames == list(range(1, len(frames) + 1))
    assert sum(1 for stamp in sent if stamp < kill_ns - bound_ns) <= len(frames)
    lost_s = max((kill_ns - stamp) / 1e9 for stamp in last_stamp.values())
    print(
        f"recovered {check['messages']} messages; newest IMU sample {lost_s:.3f} s before "
        f"the kill; {len(frames)} of {len(sent)} test CAN frames"
    )


def test_replay_puts_recorded_can_frames_back_on_a_bus(tmp_path, procs) -> None:
    from deploy.recording.core import CanFrameIn, RecordingCore
    from deploy.recording.mcap_writer import FastMcapWriter

    path = tmp_path / "can.mcap"
    frames = [(0x001 + k % 2, bytes([k % 256, 7, 0, 0, 0, 0, 0, k // 256])) for k in range(300)]
    with path.open("wb") as stream:
        writer = FastMcapWriter(stream)
        writer.start(profile="exo")
        core = RecordingCore(writer, can_channel="recorded")
        for k, (arbitration_id, data) in enumerate(frames):
            core.on_can(CanFrameIn(1_000_000 + k * 1000, arbitration_id, data))
        core.on_can(CanFrameIn(2_000_000, 0, b"", is_error_frame=True))  # not sent back
        writer.finish()
    port = free_port()
    procs.start("can_bus", remote_server_command(port))
    url = remote_channel_url(port)
    bus = connect_remote_bus(url, deadline_s=30.0)
    got: list[tuple[int, bytes]] = []
    try:
        eps = endpoints("replay")
        replay = procs.start(
            "replay",
            [
                *EXO,
                "replay",
                str(path),
                "--fast",
                "--config",
                str(
                    write_config(tmp_path, "replay", eps, can__interface="remote", can__channel=url)
                ),
            ],
        )
        deadline = time.monotonic() + 60
        while len(got) < len(frames) and time.monotonic() < deadline:
            msg = bus.recv(timeout=0.2)
            if msg is not None:
                got.append((msg.arbitration_id, bytes(msg.data)))
        assert replay.wait(timeout=30) == 0, procs.log("replay")
    finally:
        bus.shutdown()
    assert got == frames


def test_a_recording_with_a_duration_ends_while_the_stack_streams_on(tmp_path, procs) -> None:
    """--duration ends the recording on time: a live stack never goes quiet, so it may
    not wait for a lull (it did, and recorded until the stream ended)."""
    eps = endpoints("recorder", "imu_bridge")
    out = tmp_path / "timed.mcap"
    procs.start(
        "imu_bridge",
        [
            *EXO,
            "run",
            "imu_bridge",
            "--config",
            str(
                write_config(
                    tmp_path,
                    "imu_bridge",
                    eps,
                    imu_bridge__scenario="walk-1.0",
                    imu_bridge__duration_s=60.0,
                    imu_bridge__wait_for=["recorder"],
                )
            ),
        ],
    )
    recorder = procs.start(
        "recorder",
        [
            *EXO,
            "record",
            "--config",
            str(write_config(tmp_path, "recorder", eps)),
            "--out",
            str(out),
            "--no-can",
            "--duration",
            "2",
        ],
    )
    assert recorder.wait(timeout=30) == 0, procs.log("recorder")
    assert procs.running["imu_bridge"].poll() is None, "the stream ended first"
    check = json.loads(
        subprocess.run(
            [*EXO, "check", str(out), "--json"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        ).stdout
    )
    assert check["ok"], check["problems"]
    # 2 s of the stream (it starts once the recorder is up), and not more.
    assert IMU_RATE_HZ <= check["topics"][DEVICE_KEYS.imu_frame]["messages"] <= 2.6 * IMU_RATE_HZ
