"""Recordings for the tests: columns written as a CSV in the gait-real layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_csv(path: Path, columns: dict[str, np.ndarray], fmt: str = "%.12g") -> Path:
    np.savetxt(
        path,
        np.column_stack(list(columns.values())),
        delimiter=",",
        header=",".join(columns),
        comments="",
        fmt=fmt,
    )
    return path
