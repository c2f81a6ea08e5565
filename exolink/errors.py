"""One exception tree for the whole project.

Errors say whose fault it was: ``Local*`` errors are our own misuse (bad config,
illegal transition), ``Remote*``/``Decode*`` errors come from a peer (a malformed
payload or CAN frame). Builtin bases are kept so callers can catch them naturally.
"""

from __future__ import annotations


class ExoError(Exception):
    """Root of every error raised by this project."""


class ConfigError(ExoError, ValueError):
    """A configuration file or override is invalid (local fault)."""


class DecodeError(ExoError, ValueError):
    """A payload received from a peer could not be decoded or failed validation (remote fault)."""


class CanProtocolError(DecodeError):
    """A CAN frame is malformed or does not match the MIT-mode protocol."""


class SafetyError(ExoError):
    """A safety guard refused an action."""


class IllegalTransitionError(SafetyError):
    """A state machine was asked for a transition its table does not allow."""


class StaleDataError(ExoError, TimeoutError):
    """Data needed for a decision is older than its deadline."""
