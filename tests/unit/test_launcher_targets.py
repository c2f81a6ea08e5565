"""A scenario's kill and pause targets must be processes the run starts (prepare only:
no process is started here)."""

from __future__ import annotations

from pathlib import Path

import pytest

from deploy.launch.stack import LaunchError, Stack, UpOptions


def scenario(tmp_path: Path, target: str) -> str:
    path = tmp_path / f"kill-{target}.yaml"
    path.write_text(f"""\
name: kill-{target}
description: kill {target}
duration_s: 5
gait: {{speed_mps: 1.0}}
events:
  - {{t: 2.0, action: kill, service: {target}}}
""")
    return str(path)


def prepare(tmp_path: Path, target: str, *overrides: str) -> Stack:
    stack = Stack(
        UpOptions(
            scenario=scenario(tmp_path, target), run_dir=tmp_path / "run", overrides=list(overrides)
        )
    )
    stack.prepare()
    return stack


def test_a_misspelled_target_is_an_error_that_names_the_processes(tmp_path) -> None:
    with pytest.raises(
        LaunchError,
        match=r"names 'phse', which this run does not start "
        r"\(it starts .*phase.*; the recorder only with "
        r"--record; can_bus only with a CAN server\)",
    ):
        prepare(tmp_path, "phse")


def test_the_bus_server_is_a_target_only_where_the_run_starts_one(tmp_path) -> None:
    with pytest.raises(LaunchError, match="can_bus only with a CAN server"):
        prepare(tmp_path, "can_bus")
    stack = prepare(tmp_path, "can_bus", "can.interface=remote", "can.channel=ws://127.0.0.1:0/")
    assert stack.starts_can_server
