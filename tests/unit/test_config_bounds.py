"""Safety-relevant config: every number bounded, the sections agree, the user reads why."""

from __future__ import annotations

import pytest

from exolink.config import load_config
from exolink.errors import ConfigError


@pytest.mark.parametrize(
    "override, says",
    [
        ("torque.phase_timeout_s=0.5", "torque.phase_timeout_s"),
        ("torque.can_reply_timeout_s=0.2", "torque.can_reply_timeout_s"),
        ("torque.can_fault_timeout_s=5", "torque.can_fault_timeout_s"),
        ("torque.max_rate_nm_per_s=1e6", "torque.max_rate_nm_per_s"),
        ("torque.max_torque_nm=100", "torque.max_torque_nm"),
        ("torque.fade_time_s=60", "torque.fade_time_s"),
        ("torque.kp=-1", "torque.kp"),
        ("torque.ki=1e9", "torque.ki"),
        ("motor_emul.watchdog_s=10", "motor_emul.watchdog_s"),
    ],
)
def test_every_safety_number_has_an_upper_bound(override: str, says: str) -> None:
    with pytest.raises(ConfigError) as caught:
        load_config(overrides=[override])
    text = str(caught.value)
    assert says in text and ("less than or equal" in text or "greater than" in text), text


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            ["torque.motor_ids={left: 1, right: 1}"],
            "torque.motor_ids {'left': 1, 'right': 1}: each leg needs its own motor id",
        ),
        (
            ["torque.motor_ids={left: 200, right: 1}"],
            "torque.motor_ids.left is 200: an MIT-mode motor id is 1-127",
        ),
        (
            ["torque.sides=[left, right]", "torque.motor_ids={right: 1}"],
            "torque.motor_ids has no id for left",
        ),
        (
            ["torque.peak_assist_nm=15", "torque.max_torque_nm=12"],
            "torque.peak_assist_nm 15.0 is above torque.max_torque_nm 12.0",
        ),
        (
            ["torque.can_reply_timeout_s=0.08", "torque.can_fault_timeout_s=0.05"],
            "a late reply must zero the torque before silence latches FAULT",
        ),
        (
            ["motor_emul.motor_ids={left: 3, right: 1}"],
            "the left leg is motor 2 for torque but 3 for motor_emul",
        ),
        (
            ["imu_bridge.truth_batch_s=0.05"],
            "not less than motor_emul.knee_playback_delay_s (40 ms)",
        ),
    ],
)
def test_cross_field_checks_say_what_disagrees(overrides: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match="invalid configuration") as caught:
        load_config(overrides=overrides)
    assert message in str(caught.value)


def test_the_defaults_pass_every_check() -> None:
    config = load_config()
    assert config.torque.motor_ids == config.motor_emul.motor_ids


def test_a_one_leg_emulator_may_drive_a_subset() -> None:
    config = load_config(overrides=["motor_emul.motor_ids={right: 1}"])
    assert config.motor_emul.motor_ids == {"right": 1}
