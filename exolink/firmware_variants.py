"""Driver firmware variants by config name → their MIT-mode float ranges."""

from __future__ import annotations

from exolink.can_codec import AK80_9_V1, AK80_9_V2, MitRanges
from exolink.errors import ConfigError

FIRMWARE_RANGES: dict[str, MitRanges] = {
    "ak80-9-v1": AK80_9_V1,
    "ak80-9-v2": AK80_9_V2,
}


def ranges_for_firmware(name: str) -> MitRanges:
    try:
        return FIRMWARE_RANGES[name]
    except KeyError:
        raise ConfigError(f"unknown firmware {name!r}; known: {sorted(FIRMWARE_RANGES)}") from None
