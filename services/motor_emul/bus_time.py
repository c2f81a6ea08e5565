"""When a CAN frame reached the bus, on the emulator's monotonic clock.

Why: the emulated firmware is an STM32 that acts on each frame the moment it is on
the wire; the emulator is a process that the host can freeze for tens of ms. Frames
that queue up during such a freeze must still act on the physics at the times they
arrived, or the host's hiccup becomes a torque transient no real actuator produces
(the held command, then every queued command at once). The bus stamps each frame on
arrival (python-can's ``virtual`` channel behind python-can-remote, SocketCAN's kernel
stamp on a real bus), on the wall clock.
"""

from __future__ import annotations

import math

# A stamp further back than this is not a queued frame but a missing or foreign
# timestamp (some interfaces leave 0.0): the frame is taken as arriving now.
MAX_BACKLOG_S = 1.0


def frame_arrival_s(
    bus_stamp_wall_s: float, wall_now_s: float, mono_now_s: float, not_before_s: float
) -> float:
    """The frame's arrival on the monotonic clock, within ``[not_before_s, mono_now_s]``.

    ``not_before_s`` is the time the physics was last advanced to: frames are handled
    in bus order, and the physics never runs backwards.
    """
    if not math.isfinite(bus_stamp_wall_s):
        return mono_now_s
    age_s = wall_now_s - bus_stamp_wall_s
    if age_s > MAX_BACKLOG_S:
        return mono_now_s
    return min(mono_now_s, max(not_before_s, mono_now_s - max(age_s, 0.0)))
