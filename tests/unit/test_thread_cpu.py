"""deploy/bench/thread_cpu: which processes of the machine are the stack's, and what they are."""

import os

import pytest

from deploy.bench.thread_cpu import main, process_name, thread_times


def test_services_recorder_and_launcher_are_named_and_strangers_are_not():
    python = "/usr/bin/python3"
    assert process_name([python, "-m", "deploy.cli", "run", "torque", "--config", "c"]) == "torque"
    assert process_name([python, "-m", "deploy.cli", "record", "--out", "r.mcap"]) == "recorder"
    assert process_name([python, "/venv/bin/exo", "up", "--scenario", "walk-1.0"]) == "launcher"
    assert process_name([python, "-m", "http.server"]) is None
    assert process_name([]) is None


def test_a_window_with_no_stack_running_says_so(capsys):
    running = {name for name, _ in thread_times()}
    if running:
        pytest.skip(f"a stack is running on this machine ({', '.join(sorted(running))})")
    assert main(["--seconds", "0.05"]) == 1
    assert "no process of the stack" in capsys.readouterr().out
    assert os.sysconf("SC_CLK_TCK") > 0
