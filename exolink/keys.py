"""The Zenoh key-expression layout. Every topic name in the project comes from here.

Every key carries the device it belongs to, so exoskeletons that share a network (a
clinic's, through a Zenoh router) share no topic: ``exo/{device}/...``, the device
set with ``exo up --device NAME`` (config ``run.device``, default ``exo1``).

==========================================  =============  ============================
key                                         message        publisher
==========================================  =============  ============================
``exo/{device}/imu``                        ImuFrame       imu_bridge (every IMU of one
                                                           instant)
``exo/{device}/{side}/phase``               PhaseEstimate  phase
``exo/{device}/{side}/torque/state``        TorqueState    torque (one per leg per tick)
``exo/{device}/sim/truth/{side}``           GaitTruth      imu_bridge (simulation only)
``exo/{device}/status/{service}``           StatusReport   every service (JSON)
``exo/{device}/alive/{service}``            liveliness     every service
``exo/{device}/flush/{service}``            queryable      every subscribing service
``exo/{device}/optimizer/design``           queryable      optimizer (``?mass=45``)
``exo/{device}/torque/control``             queryable      torque (``?action=enable``)
``exo/{device}/{side}/imu/{segment}``       ImuSample      recordings made before
                                                           ImuFrame (read only)
``exo/{device}/{side}/torque/ref``          TorqueRef      recordings made before
``exo/{device}/{side}/torque/measured``     TorqueMeasured TorqueState (read only)
==========================================  =============  ============================

Recordings made before the device namespace have the same keys without the device
(``exo/left/phase``); :func:`split_device` reads both, so those recordings still
check, trace, convert and replay.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

ROOT = "exo"
DEFAULT_DEVICE = "exo1"
LEG_SIDES = ("left", "right")
# The second chunk of every key of the layout before devices: a device may not take
# one of these names, or its keys and those of old recordings could not be told apart.
LEGACY_FIRST_CHUNKS = frozenset(
    ("imu", "left", "right", "sim", "status", "alive", "flush", "optimizer", "torque")
)
_DEVICE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}")
# Stands for every device in a subscription or a filter (DeviceKeys.any()).
ANY_DEVICE = "*"


def check_device(name: str) -> str:
    """``name`` if it can be a device: one key chunk of letters, digits, ``-`` and
    ``_`` (32 at most, starting with a letter or digit), none of the layout's own."""
    if not isinstance(name, str) or not _DEVICE_NAME.fullmatch(name):
        raise ValueError(
            f"device name {name!r}: use 1-32 letters, digits, '-' or '_', starting with "
            "a letter or digit (it becomes one chunk of every Zenoh key: exo/{device}/...)"
        )
    if name in LEGACY_FIRST_CHUNKS:
        raise ValueError(
            f"device name {name!r} is reserved (keys of recordings made before devices "
            f"start with exo/{name}/); reserved: {', '.join(sorted(LEGACY_FIRST_CHUNKS))}"
        )
    return name


@dataclass(frozen=True)
class DeviceKeys:
    """The keys of one device (or, from :meth:`any`, patterns over every device)."""

    device: str

    def __post_init__(self) -> None:
        if self.device != ANY_DEVICE:
            check_device(self.device)

    @classmethod
    def any(cls) -> DeviceKeys:
        return cls(ANY_DEVICE)

    @property
    def root(self) -> str:
        return f"{ROOT}/{self.device}"

    # One message per sampling instant with every IMU in it (ImuFrame).
    @property
    def imu_frame(self) -> str:
        return f"{self.root}/imu"

    def imu(self, side: str, segment: str) -> str:
        """The per-sensor topic of recordings made before ImuFrame (nothing publishes it)."""
        return f"{self.root}/{side}/imu/{segment}"

    def phase(self, side: str) -> str:
        return f"{self.root}/{side}/phase"

    def torque_state(self, side: str) -> str:
        return f"{self.root}/{side}/torque/state"

    def torque_ref(self, side: str) -> str:
        return f"{self.root}/{side}/torque/ref"

    def torque_measured(self, side: str) -> str:
        return f"{self.root}/{side}/torque/measured"

    def truth(self, side: str) -> str:
        return f"{self.root}/sim/truth/{side}"

    def status(self, service: str) -> str:
        return f"{self.root}/status/{service}"

    def alive(self, service: str) -> str:
        return f"{self.root}/alive/{service}"

    def flush(self, service: str) -> str:
        return f"{self.root}/flush/{service}"

    # One subscription per node takes every leg's topic: each subscription has its own
    # callback thread, and each thread a wake-up per sample.
    @property
    def all_phase(self) -> str:
        return f"{self.root}/*/phase"

    @property
    def all_torque_state(self) -> str:
        return f"{self.root}/*/torque/state"

    @property
    def all_truth(self) -> str:
        return f"{self.root}/sim/truth/*"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/*"

    # Every subscribing node answers a query here once it has taken in everything sent
    # to it before the query (a link delivers in order): a publisher asks before closing
    # its session, which would otherwise discard what still waits for a slow reader.
    @property
    def all_flush(self) -> str:
        return f"{self.root}/flush/*"

    @property
    def all_status(self) -> str:
        return f"{self.root}/status/*"

    @property
    def all_data(self) -> str:
        return f"{self.root}/**"

    @property
    def optimizer_design(self) -> str:
        return f"{self.root}/optimizer/design"

    # Queryable of the torque service: ?action=enable|disable|reset|status[&side=...]
    @property
    def torque_control(self) -> str:
        return f"{self.root}/torque/control"


@lru_cache(maxsize=64)
def for_device(device: str = DEFAULT_DEVICE) -> DeviceKeys:
    return DeviceKeys(device)


# Every key of every device, and of recordings made before devices.
EVERYTHING = f"{ROOT}/**"


# Cached: the recorder and the monitor ask it for every message, of a few dozen keys.
@lru_cache(maxsize=4096)
def split_device(key: str) -> tuple[str | None, str]:
    """(device, the key below it) for a key of the layout: ``exo/exo1/left/phase`` is
    ("exo1", "left/phase"); a key of a recording made before devices,
    ``exo/left/phase``, is (None, "left/phase"). A key outside ``exo/`` is (None, key).
    """
    root, sep, rest = key.partition("/")
    if root != ROOT or not sep:
        return None, key
    first, sep, below = rest.partition("/")
    if first in LEGACY_FIRST_CHUNKS or not sep:
        return None, rest
    return first, below


def relative_key(key: str) -> str:
    """The key below its device (or below ``exo/`` for a key made before devices)."""
    return split_device(key)[1]


def is_status(key: str) -> bool:
    return relative_key(key).startswith("status/")


def on_device(key: str, device: str | None) -> bool:
    """Whether ``key`` belongs to ``device`` (None: every device). A key made before
    devices belongs to the default device: that is where its stack ran."""
    if device is None or device == ANY_DEVICE:
        return True
    owner = split_device(key)[0]
    return (owner or DEFAULT_DEVICE) == device


def move_to_device(key: str, device: str) -> str:
    """``key`` under ``device``: how a replay sends a recording's topics to a stack
    running as another device (or a recording made before devices to any stack)."""
    owner, below = split_device(key)
    if owner is None and not key.startswith(f"{ROOT}/"):
        return key
    return f"{ROOT}/{check_device(device)}/{below}"
