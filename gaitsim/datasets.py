"""Training and test sets from scenarios: compressed ``.npz`` files plus a JSON manifest.

One file per seed, ``{scenario}-seed{seed}.npz``, holding every array of
``synthetic_source.generate()`` (IMU readings of the five sensors and the ground truth:
phase per leg, walking flag, heel strikes, stride index, knee/thigh/shank angles, speed)
and, always, ``{side}_{segment}_present`` (False where a scenario ``imu_fault`` dropout
removed the sensor; its readings are NaN there). Storage types: ``t_s`` float64 (an hour
at 500 Hz needs more than float32's 24 bits), every other float array float32 (IMU noise
is far above float32 resolution), ``index`` and ``*_stride_index`` int32, flags bool.

The walk is the scenario's timeline; ``duration_s`` beyond the scenario's own duration
continues with no further events (steady walking at the last commanded speed). Samples
are generated in chunks with ``SyntheticGaitSource.step_many`` (bit-identical to one
``generate()`` call) so memory stays one output copy, and the zip members are deflated at
level 1: the noisy mantissas barely compress, and level 6 only costs time.

``manifest.json`` (format ``exo-gait-dataset/1``) records, per file, the scenario (as
loaded), the seed, the walker, the error model, the mounting, rate, duration, number of
samples, array names with shapes and dtypes, and provenance without git: package version,
Python/numpy versions, the scenario file's SHA-256, the generating command, UTC time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import platform
import sys
import zipfile
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from exolink.errors import ConfigError
from exolink.scenario import BUILTIN_DIR, Scenario, load_scenario
from gaitsim.imu_synthesis import SENSORS, ImuErrorModel, ImuMounting
from gaitsim.sensor_faults import SensorFaultInjector, faults_from_scenario
from gaitsim.synthetic_source import SyntheticGaitSource, scenario_gait

FORMAT = "exo-gait-dataset/1"
MANIFEST = "manifest.json"
CHUNK_SAMPLES = 50_000
MAX_DURATION_S = 24 * 3600.0

# progress(seed, samples_done, samples_total, stage); stage: "generating", "saving", "done"
Progress = Callable[[int, int, int, str], None]


def _storage_dtype(name: str, array: np.ndarray) -> np.dtype:
    if name == "t_s":
        return np.dtype(np.float64)
    if array.dtype.kind == "f":
        return np.dtype(np.float32)
    if array.dtype.kind in "iu":
        return np.dtype(np.int32)
    return array.dtype


def generate_arrays(
    scenario: Scenario,
    seed: int,
    duration_s: float | None = None,
    rate_hz: float = 500.0,
    *,
    imu_errors: ImuErrorModel | None = None,
    mounting: ImuMounting | None = None,
    progress: Progress | None = None,
) -> dict[str, np.ndarray]:
    """The dataset arrays of one seed (storage dtypes, faults applied)."""
    duration = scenario.duration_s if duration_s is None else duration_s
    if not (math.isfinite(duration) and 0 < duration <= MAX_DURATION_S):
        raise ConfigError(f"duration must be in (0, {MAX_DURATION_S:g}] s, got {duration}")
    params, timeline = scenario_gait(scenario)
    source = SyntheticGaitSource(
        params, rate_hz, seed, timeline, imu_errors=imu_errors, mounting=mounting
    )
    n = max(1, round(duration * rate_hz))
    out: dict[str, np.ndarray] = {}
    done = 0
    while done < n:
        m = min(CHUNK_SAMPLES, n - done)
        chunk = source.step_many(m)
        if not out:
            out = {
                k: np.empty((n, *v.shape[1:]), dtype=_storage_dtype(k, v)) for k, v in chunk.items()
            }
        for k, v in chunk.items():
            out[k][done : done + m] = v
        done += m
        if progress is not None:
            progress(seed, done, n, "generating")
    faults = faults_from_scenario(scenario)
    injector = SensorFaultInjector(faults, rate_hz, seed)
    return injector.apply_arrays(out)


def save_npz(path: Path, arrays: dict[str, np.ndarray], *, compresslevel: int = 1) -> None:
    """Like ``np.savez_compressed`` (np.load reads it), with a chosen deflate level."""
    tmp = path.with_name(path.name + ".part")
    with zipfile.ZipFile(
        tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel
    ) as zf:
        for name, array in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(array), allow_pickle=False)
    tmp.replace(path)  # a crash never leaves a truncated file under the final name


def load_dataset(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of one dataset file."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def load_manifest(directory: str | Path) -> dict[str, Any]:
    path = Path(directory) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read dataset manifest {path}: {exc}") from exc
    if manifest.get("format") != FORMAT:
        raise ConfigError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    return manifest


def _scenario_sha256(name_or_path: str | Path) -> str | None:
    path = Path(name_or_path)
    if not path.suffix:
        path = BUILTIN_DIR / f"{name_or_path}.yaml"
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _provenance(scenario_ref: str | Path, command: Sequence[str] | None) -> dict[str, Any]:
    try:
        version = metadata.version("exo-middleware")
    except metadata.PackageNotFoundError:
        version = None
    return {
        "generator": "gaitsim.datasets",
        "package_version": version,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scenario_source": str(scenario_ref),
        "scenario_sha256": _scenario_sha256(scenario_ref),
        "command": list(command) if command is not None else sys.argv,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def write_dataset(
    scenario_ref: str | Path,
    out_dir: str | Path,
    seeds: Sequence[int] | None = None,
    duration_s: float | None = None,
    rate_hz: float = 500.0,
    *,
    imu_errors: ImuErrorModel | None = None,
    mounting: ImuMounting | None = None,
    progress: Progress | None = None,
    command: Sequence[str] | None = None,
) -> Path:
    """Write one ``.npz`` per seed and ``manifest.json`` into ``out_dir``; return the manifest.

    ``seeds`` defaults to the scenario's seed. An existing manifest is replaced; files of
    other seeds already in the directory are left alone.
    """
    scenario = load_scenario(scenario_ref)
    seed_list = [scenario.seed] if seeds is None else list(seeds)
    if not seed_list or len(set(seed_list)) != len(seed_list):
        raise ConfigError(f"seeds must be a non-empty list without repeats, got {seed_list}")
    for s in seed_list:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ConfigError(f"seeds must be non-negative ints, got {s!r}")
    duration = scenario.duration_s if duration_s is None else duration_s
    errors = imu_errors if imu_errors is not None else ImuErrorModel()
    mount = mounting if mounting is not None else ImuMounting()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params, _ = scenario_gait(scenario)
    files = []
    for seed in seed_list:
        arrays = generate_arrays(
            scenario, seed, duration, rate_hz, imu_errors=errors, mounting=mount, progress=progress
        )
        name = f"{scenario.name}-seed{seed}.npz"
        n = len(arrays["t_s"])
        if progress is not None:
            progress(seed, n, n, "saving")
        save_npz(out / name, arrays)
        if progress is not None:
            progress(seed, n, n, "done")
        files.append(
            {
                "file": name,
                "seed": seed,
                "samples": int(n),
                "arrays": {
                    k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()
                },
            }
        )
        del arrays
    manifest = {
        "format": FORMAT,
        "scenario": scenario.model_dump(mode="json"),
        "params": dataclasses.asdict(params),
        "imu_errors": dataclasses.asdict(errors),
        "mounting": dataclasses.asdict(mount),
        "sensors": [f"{side}_{segment}" for side, segment in SENSORS],
        "rate_hz": rate_hz,
        "duration_s": duration,
        "files": files,
        "provenance": _provenance(scenario_ref, command),
    }
    path = out / MANIFEST
    path.write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n")
    return path
