"""The Zenoh key-expression layout. Every topic name in the project comes from here.

=================================  =============  ====================================
key                                message        publisher
=================================  =============  ====================================
``exo/imu``                        ImuFrame       imu_bridge (every IMU of one instant)
``exo/{side}/imu/{segment}``       ImuSample      recordings made before ImuFrame (read only)
``exo/{side}/phase``               PhaseEstimate  phase
``exo/{side}/torque/state``        TorqueState    torque (one per leg per control tick)
``exo/{side}/torque/ref``          TorqueRef      recordings made before TorqueState
``exo/{side}/torque/measured``     TorqueMeasured recordings made before TorqueState
``exo/sim/truth/{side}``           GaitTruth      imu_bridge (simulation only)
``exo/status/{service}``           StatusReport   every service (JSON)
``exo/alive/{service}``            liveliness     every service
``exo/optimizer/design``           queryable      optimizer (``?mass=45``)
=================================  =============  ====================================
"""

from __future__ import annotations

ROOT = "exo"
LEG_SIDES = ("left", "right")


# One message per sampling instant with every IMU in it (ImuFrame).
IMU_FRAME = f"{ROOT}/imu"


def imu(side: str, segment: str) -> str:
    """The per-sensor topic of recordings made before ImuFrame (nothing publishes it)."""
    return f"{ROOT}/{side}/imu/{segment}"


def phase(side: str) -> str:
    return f"{ROOT}/{side}/phase"


def torque_state(side: str) -> str:
    return f"{ROOT}/{side}/torque/state"


def torque_ref(side: str) -> str:
    return f"{ROOT}/{side}/torque/ref"


def torque_measured(side: str) -> str:
    return f"{ROOT}/{side}/torque/measured"


def truth(side: str) -> str:
    return f"{ROOT}/sim/truth/{side}"


def status(service: str) -> str:
    return f"{ROOT}/status/{service}"


def alive(service: str) -> str:
    return f"{ROOT}/alive/{service}"


def flush(service: str) -> str:
    return f"{ROOT}/flush/{service}"


# One subscription per node takes every leg's topic: each subscription has its own
# callback thread, and each thread a wake-up per sample.
ALL_PHASE = f"{ROOT}/*/phase"
ALL_TRUTH = f"{ROOT}/sim/truth/*"
ALL_ALIVE = f"{ROOT}/alive/*"
# Every subscribing node answers a query here once it has taken in everything sent
# to it before the query (a link delivers in order): a publisher asks before closing
# its session, which would otherwise discard what still waits for a slow reader.
ALL_FLUSH = f"{ROOT}/flush/*"
ALL_STATUS = f"{ROOT}/status/*"
ALL_DATA = f"{ROOT}/**"
OPTIMIZER_DESIGN = f"{ROOT}/optimizer/design"
# Queryable of the torque service: ?action=enable|disable|reset|status[&side=left|right]
TORQUE_CONTROL = f"{ROOT}/torque/control"
