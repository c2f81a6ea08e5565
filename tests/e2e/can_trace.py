"""Run ``exo up`` while python-can's own logger records the bus, and decode the trace."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from exolink.can_codec import AK80_9_V1, MitReply, classify_frame, decode_command
from exolink.can_loopback import INTERFACE_NAME as LOOPBACK
from exolink.can_loopback import live_clients
from exolink.dbc import load_dbc
from tests.conftest import unique_can_channel, wait_until

EXO = [sys.executable, "-m", "deploy.cli"]
ENV = dict(os.environ)
REPLY_ID = 0
SPECIAL_PREFIX = b"\xff" * 7  # enter/exit motor mode, set zero
LOGGER_NICE = -15


@dataclass
class CanTrace:
    """Decoded frames, with the bus's own timestamps (wall clock, seconds)."""

    commands: dict[int, list[tuple[float, float]]] = field(default_factory=dict)  # id → (t, τ)
    replies: dict[int, list[tuple[float, MitReply]]] = field(default_factory=dict)
    # id → (t, last byte): 0xFC enter motor mode, 0xFD exit, 0xFE set zero.
    specials: dict[int, list[tuple[float, int]]] = field(default_factory=dict)
    sensor_frames: int = 0
    undecoded: int = 0
    end_s: float = 0.0  # when recording stopped (wall clock)

    def nonzero_commands_after(self, motor_id: int, t_s: float) -> list[tuple[float, float]]:
        lsb = AK80_9_V1.lsb("t")
        return [
            (round(ts - t_s, 4), tau)
            for ts, tau in self.commands.get(motor_id, [])
            if ts > t_s and abs(tau) > lsb
        ]


def read_trace(path: Path) -> CanTrace:
    dbc = load_dbc()
    trace = CanTrace()
    for frame in can.LogReader(str(path)):
        data = bytes(frame.data)
        if not dbc.decode_message(frame.arbitration_id, data):
            trace.undecoded += 1
        if frame.arbitration_id == REPLY_ID:
            reply = classify_frame(REPLY_ID, data, AK80_9_V1)
            assert isinstance(reply, MitReply)
            trace.replies.setdefault(reply.motor_id, []).append((frame.timestamp, reply))
        elif frame.arbitration_id >= 0x100:
            trace.sensor_frames += 1
        elif data[:7] != SPECIAL_PREFIX:
            trace.commands.setdefault(frame.arbitration_id, []).append(
                (frame.timestamp, decode_command(data, AK80_9_V1).t_ff)
            )
        else:
            trace.specials.setdefault(frame.arbitration_id, []).append((frame.timestamp, data[7]))
    return trace


def exo_up_with_trace(
    tmp_path: Path, *args: str, timeout_s: float = 180
) -> tuple[dict, CanTrace, str]:
    """``exo up ARGS`` on a CAN channel of its own, the bus recorded by ``python -m can.logger``."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    channel = unique_can_channel("trace")
    trace_path = tmp_path / "trace.log"
    report_path = tmp_path / "report.json"
    stack = None
    logger = None
    try:
        # python-can's own logger joins the bus before the stack does: the trace holds
        # every frame from the first.
        logger = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "can.logger",
                "-i",
                LOOPBACK,
                "-c",
                channel,
                "-f",
                str(trace_path),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=ENV,
        )
        assert wait_until(lambda: live_clients(channel), 60, 0.02), "CAN logger never joined"
        # The logger is the test's instrument, at normal priority below a real-time stack:
        # ahead of the launcher's monitor (nice -10) it gets the CPU left over. (At the
        # lowest real-time level it pushed the chain into the kernel's real-time limit:
        # torque loop 108 ms late.)
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, logger.pid, LOGGER_NICE)
        stack = subprocess.Popen(
            [
                *EXO,
                "up",
                "--report",
                str(report_path),
                "--run-dir",
                str(tmp_path / "run"),
                "--set",
                f"can.channel={channel}",
                *args,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=ENV,
        )
        output, _ = stack.communicate(timeout=timeout_s)
        stopped_s = time.time()
    finally:
        if logger is not None:
            logger.send_signal(signal.SIGINT)
            logger.wait(timeout=20)
        if stack is not None and stack.poll() is None:
            stack.kill()
    assert report_path.exists(), output
    trace = read_trace(trace_path)
    trace.end_s = stopped_s
    return json.loads(report_path.read_text()), trace, output
