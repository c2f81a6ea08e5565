"""The distributed loop on a host that freezes the torque process now and then
(offline.lockstep's stall model): assistance must survive the freezes."""

from exolink.config import load_config
from offline.lockstep import simulate


def test_freezes_longer_than_the_phase_timeout_do_not_drop_assistance():
    """20–50 ms freezes (past the 16 ms phase timeout) while walking: the loop stays in
    ASSIST, and tracking stays within a few % of peak (1.5 % without freezes)."""
    result = simulate(
        load_config(),
        "walk-1.0",
        duration_s=6,
        reply_delay_ticks=(2, 5),
        oracle_phase=True,
        stall_probability=0.002,
        stall_ticks=(20, 50),
        seed=3,
    )
    states = result.states
    started = states.index("ASSIST")
    exits = sum(
        1
        for a, b in zip(states[started:], states[started + 1 :], strict=False)
        if a == "ASSIST" and b != "ASSIST"
    )
    assert exits == 0
    assert result.tracking_error_pct() < 12.0


def test_short_freezes_cost_little_tracking():
    frozen = simulate(
        load_config(),
        "walk-1.0",
        duration_s=6,
        reply_delay_ticks=(2, 5),
        oracle_phase=True,
        stall_probability=0.005,
        stall_ticks=(5, 20),
        seed=3,
    )
    assert "FAULT" not in frozen.states
    assert frozen.tracking_error_pct() < 6.0
