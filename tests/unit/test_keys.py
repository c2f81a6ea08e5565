"""The device namespace of the key layout (exolink/keys.py)."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import assume, given
from hypothesis import strategies as st

from exolink import keys
from exolink.config import load_config
from exolink.errors import ConfigError

DEVICE_NAMES = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}", fullmatch=True).filter(
    lambda name: name not in keys.LEGACY_FIRST_CHUNKS
)


def every_key(device: keys.DeviceKeys) -> list[str]:
    return [
        device.imu_frame,
        *(device.phase(side) for side in keys.LEG_SIDES),
        *(device.torque_state(side) for side in keys.LEG_SIDES),
        *(device.truth(side) for side in keys.LEG_SIDES),
        device.imu("left", "thigh"),
        device.torque_ref("right"),
        device.torque_measured("right"),
        device.status("torque"),
        device.alive("phase"),
        device.flush("monitor"),
        device.optimizer_design,
        device.torque_control,
    ]


@given(DEVICE_NAMES)
def test_every_key_carries_its_device_and_reads_back(name: str) -> None:
    device = keys.for_device(name)
    for key in every_key(device):
        assert key.startswith(f"exo/{name}/")
        owner, below = keys.split_device(key)
        assert owner == name
        assert f"exo/{name}/{below}" == key
        assert keys.on_device(key, name)
        zenoh.KeyExpr(key)  # a valid key expression


@given(DEVICE_NAMES, DEVICE_NAMES)
def test_two_devices_share_no_key_and_no_wildcard_crosses(first: str, second: str) -> None:
    assume(first != second)
    a, b = keys.for_device(first), keys.for_device(second)
    assert not set(every_key(a)) & set(every_key(b))
    for pattern in (a.all_data, a.all_phase, a.all_truth, a.all_status, a.all_alive):
        expr = zenoh.KeyExpr(pattern)
        assert not any(expr.intersects(zenoh.KeyExpr(k)) for k in every_key(b)), pattern


def test_the_any_device_patterns_match_every_device() -> None:
    anyone = keys.DeviceKeys.any()
    for name in ("exo1", "exo2", "clinic-7"):
        device = keys.for_device(name)
        assert zenoh.KeyExpr(anyone.all_phase).intersects(zenoh.KeyExpr(device.phase("left")))
        assert zenoh.KeyExpr(anyone.torque_control).intersects(zenoh.KeyExpr(device.torque_control))


def test_keys_of_recordings_made_before_devices_read_as_the_default_device() -> None:
    for legacy in ("exo/imu", "exo/left/phase", "exo/sim/truth/right", "exo/status/torque"):
        owner, below = keys.split_device(legacy)
        assert owner is None
        assert below == legacy.removeprefix("exo/")
        assert keys.on_device(legacy, keys.DEFAULT_DEVICE)
        assert not keys.on_device(legacy, "exo2")
        assert keys.move_to_device(legacy, "exo2") == f"exo/exo2/{below}"
    assert keys.is_status("exo/status/torque") and keys.is_status("exo/exo3/status/torque")
    assert not keys.is_status("exo/exo3/left/phase")


@pytest.mark.parametrize(
    "bad", ["", "a/b", "exo*", "with space", "-lead", "x" * 33, "left", "status", "imu", "a?b"]
)
def test_a_name_that_cannot_be_one_key_chunk_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="device name"):
        keys.check_device(bad)


def test_the_config_takes_the_device_and_refuses_a_bad_one() -> None:
    assert load_config(None).run.device == "exo1"
    assert load_config(None, ["run.device=ward-b_2"]).run.device == "ward-b_2"
    with pytest.raises(ConfigError, match="reserved"):
        load_config(None, ["run.device=status"])
    with pytest.raises(ConfigError, match="device name"):
        load_config(None, ["run.device=a/b"])
