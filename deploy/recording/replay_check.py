"""Re-running the phase estimator offline against a recording's IMU frames.

The samples go through the phase service's own :class:`~services.phase.node.LegPipeline`
(the code the live node runs), with a collecting publisher in place of Zenoh. With
the same estimator and config, the estimates must equal the recorded ones bit for
bit: :func:`phase_signature` is every body byte of a PhaseEstimate (state, phase,
confidence, sample time, IMU sequence number); only the header's send stamps differ
between runs.

Frames are fed in the order the recorder received them, which is the order the
live node saw them (one topic, delivered in order).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from exolink import keys
from exolink.config import ExoConfig
from exolink.messages import HEADER_SIZE, ImuFrame, PhaseEstimate
from exolink.recording.reading import iter_messages


def phase_signature(message: PhaseEstimate) -> bytes:
    """The body bytes of an estimate: what must match bit for bit."""
    return message.encode_with(0, 0, 0)[HEADER_SIZE:]


class CollectingPublisher:
    """Stands where the node's TypedPublisher stands; keeps what would be published."""

    def __init__(self) -> None:
        self.messages: list[PhaseEstimate] = []

    def put(self, message: PhaseEstimate, origin_ns: int | None = None) -> int:
        self.messages.append(message)
        return len(self.messages)


def offline_phase(path: Path, config: ExoConfig) -> dict[tuple[str, int], bytes]:
    """{(side, imu_seq): phase_signature} from re-running the estimator on ``path``."""
    from services.phase.estimators import configured_estimator
    from services.phase.node import LegPipeline

    pipelines: list[Any] = []
    publishers: dict[str, CollectingPublisher] = {}
    for side in config.phase.sides:
        estimator = configured_estimator(config.phase, config.imu_bridge.rate_hz)
        publishers[side] = CollectingPublisher()
        pipelines.append(LegPipeline(side, estimator, publishers[side]))  # type: ignore[arg-type]
    for msg in iter_messages(path, tolerant=True):
        if keys.relative_key(msg.topic) == "imu":
            frame = msg.message()
            assert isinstance(frame, ImuFrame)
            for pipeline in pipelines:
                pipeline.on_frame(frame)
    return {
        (m.side, m.imu_seq): phase_signature(m) for pub in publishers.values() for m in pub.messages
    }
