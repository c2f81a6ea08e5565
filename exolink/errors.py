"""One exception tree for the whole project.

Every error of the project is an :class:`ExoError`, so one ``except`` catches them
all. Each class says whose fault it was: :class:`ConfigError` the user's settings,
:class:`DecodeError` (and :class:`CanProtocolError`) a peer's malformed payload or
frame, :class:`SafetyError` a guard that refused an action. Builtin bases are kept
(``ValueError``, ``TimeoutError``) so callers can catch them naturally.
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
