import pytest

from exolink.config import load_config
from exolink.errors import ConfigError


def test_defaults_are_loopback_without_multicast():
    config = load_config()
    assert config.zenoh.multicast_scouting is False
    assert config.can.interface == "exo-loopback"  # UDP on 127.0.0.1, no server
    assert config.can.channel == "exo"


def test_the_exo_is_bilateral_by_default():
    config = load_config()
    assert config.torque.sides == ["left", "right"]
    assert config.phase.sides == ["left", "right"]


def test_file_and_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("torque:\n  kp: 2.0\ncan:\n  interface: socketcan\n  channel: vcan0\n")
    config = load_config(path, ["torque.ki=3", "zenoh.listen=[tcp/127.0.0.1:7000]"])
    assert config.torque.kp == 2.0 and config.torque.ki == 3
    assert config.can.interface == "socketcan" and config.can.channel == "vcan0"
    assert config.zenoh.listen == ["tcp/127.0.0.1:7000"]


@pytest.mark.parametrize(
    "override",
    [
        "torque.kpp=1",  # typo: unknown keys fail loudly
        "zenoh.multicast_scouting=true",  # multicast can never be turned on
        "can.interface=ip_multicast_bus",  # any multicast backend is forbidden
        "zenoh.connect=[127.0.0.1:7447]",  # endpoints must be explicit
        "torque.rate_hz=-5",
        "novalue",
    ],
)
def test_bad_config_is_rejected(override):
    with pytest.raises(ConfigError):
        load_config(overrides=[override])


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError):
        load_config(tmp_path / "absent.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError):
        load_config(bad)
