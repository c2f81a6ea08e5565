"""topology.yaml's CPU layout: parsed strictly, applied whole or not at all."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from deploy.launch.realtime import pin_threads
from deploy.launch.topology import TOPOLOGY_PATH, Topology
from exolink.errors import ConfigError


def _topology_with(tmp_path: Path, **changes: object) -> Path:
    tree = yaml.safe_load(TOPOLOGY_PATH.read_text())
    for name, cpus in changes.items():
        entry = next(e for e in tree["services"] if e["name"] == name)
        entry["cpus"] = cpus
    path = tmp_path / "topology.yaml"
    path.write_text(yaml.safe_dump(tree))
    return path


def test_a_layout_is_read_per_service_and_applied_whole_or_not_at_all(tmp_path: Path):
    topology = Topology.load(_topology_with(tmp_path, torque=[1], motor_emul=[1, 1], phase=[0]))
    assert topology.cpus == {"torque": (1,), "motor_emul": (1,), "phase": (0,)}
    assert topology.cpu_layout({0, 1}) == topology.cpus
    assert topology.cpu_layout({0, 1, 2, 3}) == topology.cpus
    # A layout cut to fit a smaller host would crowd the chain onto one CPU.
    assert topology.cpu_layout({0}) == {}


def test_the_shipped_topology_pins_nothing():
    # docs/performance.md: every layout measured on a 2-vCPU host hurt real time.
    assert Topology.load().cpus == {}


@pytest.mark.parametrize("bad", [[], "1", [-1], [True], [1.5]])
def test_a_malformed_cpu_list_is_a_config_error(tmp_path: Path, bad: object):
    with pytest.raises(ConfigError, match="torque.cpus"):
        Topology.load(_topology_with(tmp_path, torque=bad))


def test_pinning_reaches_every_thread_of_a_running_process():
    available = sorted(os.sched_getaffinity(0))
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import threading, time\n"
                "threading.Thread(target=time.sleep, args=(30,), daemon=True).start()\n"
                "print('up', flush=True); time.sleep(30)"
            ),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "up"
        target = (available[-1],)
        assert pin_threads(child.pid, target)
        tids = [int(t) for t in os.listdir(f"/proc/{child.pid}/task")]
        assert len(tids) >= 2
        assert all(os.sched_getaffinity(tid) == set(target) for tid in tids)
    finally:
        child.kill()
        child.wait(timeout=10)
