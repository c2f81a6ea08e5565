"""The lock-step simulator drives both legs through one emulator and one bus, as the
stack does (offline.lockstep.simulate_legs)."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from exolink.config import load_config
from offline.lockstep import simulate, simulate_legs


def test_both_legs_walk_assisted_and_one_leg_alone_is_the_same_leg():
    config = load_config()
    legs = simulate_legs(
        config, "walk-1.0", duration_s=4, reply_delay_ticks=(1, 2), oracle_phase=True, seed=2
    )
    assert set(legs) == {"left", "right"}
    for side, result in legs.items():
        assert "ASSIST" in result.states, side
        assert "FAULT" not in result.states, side
        assert result.tracking_error_pct() < 2.0, (side, result.tracking_error_pct())
    # The legs' gaits are half a stride apart, so their references differ.
    assert not np.allclose(legs["left"].ref_nm, legs["right"].ref_nm)
    # The bus delays are drawn once per tick for the commands that leave together, so a
    # leg's run does not depend on whether the other leg runs beside it.
    alone = simulate(
        config,
        "walk-1.0",
        side="right",
        duration_s=4,
        reply_delay_ticks=(1, 2),
        oracle_phase=True,
        seed=2,
    )
    np.testing.assert_array_equal(alone.command_nm, legs["right"].command_nm)
    assert alone.states == legs["right"].states


def test_the_simulator_runs_without_zenoh_python_can_or_rerun():
    # A module set to None in sys.modules makes every import of it fail.
    code = """
import sys
for name in ("zenoh", "can", "can_remote", "rerun"):
    sys.modules[name] = None
from exolink.config import load_config
from offline.lockstep import simulate_legs
legs = simulate_legs(load_config(None), "walk-1.0", duration_s=0.5)
print(sorted((side, len(result.t_s)) for side, result in legs.items()))
"""
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[('left', 500), ('right', 500)]"
