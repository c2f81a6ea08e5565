"""exolink: the small library every exo service shares.

Message schemas, key expressions, config loading, Zenoh session helpers and the
MIT-mode CAN codec live here so that every process speaks exactly one protocol.
"""

__version__ = "0.1.0"
