"""``exo can monitor`` on a real python-can-remote bus, and .asc replay into the emulator."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from exolink import can_codec as cc
from exolink.can_bus import remote_channel_url, remote_server_command
from services.motor_emul.core import MotorEmulatorCore
from tests.conftest import connect_remote_bus, free_port

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def remote_bus() -> Iterator[str]:
    port = free_port()
    server = subprocess.Popen(
        remote_server_command(port), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        url = remote_channel_url(port)
        connect_remote_bus(url).shutdown()
        yield url
    finally:
        server.terminate()
        try:
            server.wait(timeout=5)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def _frames() -> list[can.Message]:
    command = cc.encode_command(cc.MitCommand(0.0, 0.0, 0.0, 0.0, 2.5), cc.AK80_9_V1)
    reply = cc.encode_reply(cc.MitReply(1, 0.5, 0.0, 2.5, 30.0, cc.MitError.NONE), cc.AK80_9_V1)
    sensor = cc.encode_torque_sensor(cc.TorqueSensorReading(1, 2.4, False, False, 7))
    return [
        can.Message(arbitration_id=i, data=d, is_extended_id=False)
        for i, d in ((1, command), (2, cc.ENTER_MOTOR_MODE), (0, reply), (0x101, sensor))
    ]


def test_monitor_decodes_frames_by_their_dbc_names(remote_bus: str) -> None:
    monitor = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.can_tools",
            "monitor",
            "--interface",
            "remote",
            "--channel",
            remote_bus,
            "--duration",
            "1.5",
            "--text",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    sender = connect_remote_bus(remote_bus)
    try:
        # Keep sending until the monitor exits, so its connection time does not matter.
        deadline = time.monotonic() + 20.0
        while monitor.poll() is None and time.monotonic() < deadline:
            for msg in _frames():
                sender.send(msg)
            time.sleep(0.01)
        out, err = monitor.communicate(timeout=10)
    finally:
        sender.shutdown()
        if monitor.poll() is None:
            monitor.kill()
            monitor.wait()
    assert monitor.returncode == 0, err
    for name in ("MIT_COMMAND_1", "MIT_COMMAND_2", "MIT_REPLY", "TORQUE_SENSOR_1"):
        assert name in out
    assert "special=ENTER_MOTOR_MODE" in out
    assert "T_FF=2.4" in out or "T_FF=2.5" in out  # 12-bit packing of 2.5 N·m
    assert "TORQUE=2.400" in out
    assert "error frames 0" in out


def test_recorded_asc_replays_into_the_emulator_core(tmp_path: Path) -> None:
    path = tmp_path / "session.asc"
    t0 = 1000.0
    frames = [
        can.Message(timestamp=t0, arbitration_id=1, data=cc.ENTER_MOTOR_MODE, is_extended_id=False)
    ]
    command = cc.encode_command(cc.MitCommand(0.0, 0.0, 0.0, 0.0, 4.0), cc.AK80_9_V1)
    frames += [
        can.Message(timestamp=t0 + k * 1e-3, arbitration_id=1, data=command, is_extended_id=False)
        for k in range(1, 301)
    ]
    with can.Logger(str(path)) as logger:
        for msg in frames:
            logger.on_message_received(msg)
    assert path.read_text().count("Rx") >= len(frames)

    core = MotorEmulatorCore.default()
    core.set_human_knee("right", 0.0, 0.0)
    replies = []
    start = None
    for msg in can.LogReader(str(path)):
        start = msg.timestamp if start is None else start
        out = core.handle_frame(
            msg.timestamp - start,
            msg.arbitration_id,
            bytes(msg.data),
            is_extended_id=msg.is_extended_id,
        )
        replies.extend(cc.classify_frame(i, d, cc.AK80_9_V1) for i, d in out)
    mit = [r for r in replies if isinstance(r, cc.MitReply)]
    sensors = [r for r in replies if isinstance(r, cc.TorqueSensorReading)]
    assert len(mit) == len(sensors) == len(frames)
    assert mit[-1].error == cc.MitError.NONE
    assert mit[-1].torque == pytest.approx(4.0, abs=0.05)
    assert sensors[-1].torque_nm == pytest.approx(4.0, abs=0.2)
