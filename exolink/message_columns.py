"""Many messages of one type at once, as numpy columns.

For an observer that keeps every sample of a stream and needs no object per message:
the launcher's monitor takes about 4 000 messages a second from a bilateral run, and
decoding each into a validated dataclass as it arrives cost it a tenth of a core
(docs/performance.md, change 20). Here the raw payloads are joined and read in one
``np.frombuffer`` call, and the checks of ``Message.decode`` and ``validate`` run on
whole columns. The verdict per row is the scalar decoder's, exactly: a row is valid if
and only if ``cls.decode`` of its payload succeeds (tests/unit/test_message_columns.py
holds the two to it on random and corrupted payloads).

Only the fixed-layout types observers keep are supported (:data:`COLUMN_TYPES`).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import fields

import numpy as np

from exolink.errors import DecodeError
from exolink.messages import (
    HEADER,
    HEADER_SIZE,
    SIDES,
    AssistState,
    GaitState,
    GaitTruth,
    Message,
    PhaseEstimate,
    PhaseSource,
    TorqueInputs,
    TorqueState,
    is_batch,
    split_batch,
)

_NUMPY_CODES = {"B": "u1", "H": "u2", "I": "u4", "i": "i4", "q": "i8", "f": "f4", "d": "f8"}
_HEADER_NAMES = ("schema_id", "version", "flags", "seq", "stamp_ns", "origin_ns")
_CENTER = SIDES.index("center")


def _codes(layout: struct.Struct) -> list[str]:
    fmt = layout.format.lstrip("<")
    if any(c.isdigit() for c in fmt):
        raise TypeError(f"layout {layout.format!r} has repeated fields; not columnar")
    return [_NUMPY_CODES[c] for c in fmt]


def column_dtype(cls: type[Message], version: int | None = None) -> np.dtype:
    """The packed little-endian row of ``cls``: the header, then its body fields by name.
    An older ``version`` whose body was shorter has only its leading fields."""
    body_names = [
        f.name for f in fields(cls) if f.name not in ("seq", "stamp_ns", "origin_ns", "flags")
    ]
    layout = cls._BODY if version is None else cls.body_layout(version)
    body_codes = _codes(layout)
    if layout is not cls._BODY:
        body_names = body_names[: len(body_codes)]
    if len(body_names) != len(body_codes):
        raise TypeError(
            f"{cls.__name__}: {len(body_codes)} body fields on the wire, "
            f"{len(body_names)} in the class"
        )
    names = [*_HEADER_NAMES, *body_names]
    dtype = np.dtype(
        [
            (name, "<" + code)
            for name, code in zip(names, [*_codes(HEADER), *body_codes], strict=True)
        ]
    )
    assert dtype.itemsize == HEADER_SIZE + layout.size
    return dtype


def _finite(rows: np.ndarray, *names: str) -> np.ndarray:
    ok = np.ones(rows.shape, dtype=bool)
    for name in names:
        ok &= np.isfinite(rows[name])
    return ok


def _phase_valid(rows: np.ndarray) -> np.ndarray:
    phase, confidence = rows["phase_pct"], rows["confidence"]
    with np.errstate(invalid="ignore"):
        return (
            np.isin(rows["state"], [int(s) for s in GaitState])
            & (rows["side"] < _CENTER)
            & np.isfinite(phase)
            & (phase >= 0.0)
            & (phase < 100.0)
            & np.isfinite(confidence)
            & (confidence >= 0.0)
            & (confidence <= 1.0)
            & np.isin(rows["source"], [int(s) for s in PhaseSource])
        )


def _truth_valid(rows: np.ndarray) -> np.ndarray:
    phase = rows["phase_pct"]
    with np.errstate(invalid="ignore"):
        phase_ok = (rows["walking"] == 0) | ((phase >= 0.0) & (phase < 100.0))
    return (
        (rows["side"] < len(SIDES))
        & phase_ok
        & _finite(rows, "knee_angle_rad", "knee_velocity_rad_s", "thigh_angle_rad", "sim_time_s")
    )


def _torque_valid(rows: np.ndarray) -> np.ndarray:
    return (
        np.isin(rows["assist_state"], [int(s) for s in AssistState])
        & (rows["side"] < _CENTER)
        & (rows["inputs"] & (0xFF ^ TorqueInputs.ALL) == 0)
        # A stale bit only beside its measurement's bit (TorqueState.validate).
        & ~(
            (rows["inputs"] & TorqueInputs.REPLY_STALE > 0)
            & (rows["inputs"] & TorqueInputs.REPLY == 0)
        )
        & ~(
            (rows["inputs"] & TorqueInputs.SENSOR_STALE > 0)
            & (rows["inputs"] & TorqueInputs.SENSOR == 0)
        )
        & _finite(rows, "command_nm", "ref_nm", "assist_scale", "sim_time_s")
    )


_VALIDATORS: dict[type[Message], Callable[[np.ndarray], np.ndarray]] = {
    PhaseEstimate: _phase_valid,
    GaitTruth: _truth_valid,
    TorqueState: _torque_valid,
}
COLUMN_TYPES: tuple[type[Message], ...] = tuple(_VALIDATORS)
_DTYPES = {cls: column_dtype(cls) for cls in COLUMN_TYPES}


def decode_columns(cls: type[Message], items: bytes) -> tuple[np.ndarray, np.ndarray]:
    """``items``: whole payloads of ``cls`` end to end → (rows, valid).

    ``rows`` is a structured array (fields as :func:`column_dtype`); ``valid[k]`` says
    whether ``cls.decode`` would accept row ``k``. DecodeError if ``items`` is not a
    whole number of rows.
    """
    dtype = _DTYPES[cls]
    older = items[2] if len(items) >= HEADER_SIZE and items[2] in cls.OLDER_BODIES else None
    if older is not None:
        # One publisher's payloads share a version: read them in their own (shorter)
        # rows and widen them, the appended fields 0.
        old_dtype = column_dtype(cls, older)
        if len(items) % old_dtype.itemsize:
            raise DecodeError(
                f"{len(items)} bytes are not whole version-{older} {cls.__name__} payloads"
            )
        old_rows = np.frombuffer(items, dtype=old_dtype)
        rows = np.zeros(old_rows.shape, dtype=dtype)
        for name in old_dtype.names:
            rows[name] = old_rows[name]
        valid = (
            (rows["version"] == older)
            & (rows["schema_id"] == cls.SCHEMA_ID)
            & _VALIDATORS[cls](rows)
        )
        return rows, valid
    if len(items) % dtype.itemsize:
        raise DecodeError(
            f"{len(items)} bytes are not whole {cls.__name__} payloads of {dtype.itemsize}"
        )
    rows = np.frombuffer(items, dtype=dtype)
    valid = (
        (rows["schema_id"] == cls.SCHEMA_ID)
        & np.isin(rows["version"], (cls.VERSION, *cls.READS_VERSIONS))
        & _VALIDATORS[cls](rows)
    )
    return rows, valid


def batch_items(payload: bytes, cls: type[Message]) -> bytes:
    """The item payloads of a batch of ``cls``, end to end, its framing checked by
    ``split_batch`` (the items themselves are judged by :func:`decode_columns`); a plain
    payload of ``cls`` is returned as it is. DecodeError for a batch of another type or a
    broken frame."""
    if not is_batch(payload):
        version = payload[2] if len(payload) >= HEADER_SIZE else None
        expected = HEADER_SIZE + cls.body_layout(version).size if version else _DTYPES[cls].itemsize
        if len(payload) != expected:
            raise DecodeError(
                f"{cls.__name__}: payload is {len(payload)} bytes, expected {expected}"
            )
        return payload
    items = split_batch(payload)
    if HEADER.unpack_from(items[0])[0] != cls.SCHEMA_ID:
        raise DecodeError(f"batch of another schema, expected {cls.__name__}")
    return b"".join(items)
