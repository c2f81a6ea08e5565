"""CAN database files shipped with exolink (for tools such as cantools and SavvyCAN).

The codec in :mod:`exolink.can_codec` never uses these at run time; the DBC is the
human- and tool-readable statement of the same protocol, and the tests keep the two equal.
"""

from __future__ import annotations

from pathlib import Path

import cantools

from exolink.errors import ConfigError

AK80_9_MIT_DBC = Path(__file__).resolve().with_name("ak80_9_mit.dbc")


def load_dbc(path: Path = AK80_9_MIT_DBC) -> cantools.database.Database:
    """Load the AK80-9 MIT-mode + torque-sensor database (default AK80-9 ranges)."""
    try:
        database = cantools.database.load_file(str(path), strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ConfigError(f"cannot load CAN database {path}: {exc}") from exc
    if not isinstance(database, cantools.database.Database):
        raise ConfigError(f"{path} is not a CAN database")
    return database
