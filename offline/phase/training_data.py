"""Training trials: seeded random walkers and scenarios, generated on the fly.

Each *trial* is one synthetic walk (``generate_arrays``) of a walker drawn from children
to adults (height 1.0–1.95 m), at 0.3–2.0 m/s, normal or crouch gait, with random
abrupt stops and speed changes. Trial ``i`` of seed base ``s`` uses scenario seed
``s + i``; the defaults (base 10 000) never overlap the evaluation seeds (0–999), and the
real recordings are never used here.

Augmentation, per trial: the IMU position along each segment (``ImuMounting`` fractions
0.25-0.75), the sensors' 3-D misalignment (0-8 degrees, ``ImuErrorModel``), and per leg and
segment an extra sagittal mounting pitch of up to +-10 degrees (the accelerometer rotated
about the sagittal axis). Real wearers put the IMUs where the straps sit and stand with
their own posture; without this the network learns the synthetic walker's exact segment
angles (the ``healthy_old`` recording has its left thigh 7 degrees off the right).

A trial yields two *sequences*, one per leg: feature frames, the true phase at each frame
(NaN while standing) and the walking flag.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exolink.scenario import GaitSettings, Scenario, ScenarioEvent
from gaitsim.datasets import generate_arrays
from gaitsim.imu_synthesis import ImuErrorModel, ImuMounting
from services.phase.features import FeatureSpec, frame_sample_index, leg_features

DEFAULT_SEED_BASE = 10_000
SIDES = ("left", "right")


@dataclass(frozen=True)
class Sequence:
    """One leg of one trial, at the model rate."""

    trial: int
    side: str
    features: np.ndarray  # (frames, channels) float64, not normalised
    phase_pct: np.ndarray  # (frames,) NaN while standing
    walking: np.ndarray  # (frames,) bool


def random_scenario(
    trial: int, seed_base: int = DEFAULT_SEED_BASE, duration_s: float = 30.0
) -> Scenario:
    """The scenario of one training trial (a pure function of its index and base)."""
    seed = seed_base + trial
    rng = np.random.default_rng(seed)
    crouch = rng.random() < 0.2
    height = float(rng.uniform(1.0, 1.6) if crouch else rng.uniform(1.0, 1.95))
    mass = float(np.clip(20.0 * height * height * rng.uniform(0.8, 1.3), 12.0, 140.0))
    speed_hi = 1.1 if crouch else 2.0
    speed = float(rng.uniform(0.3, speed_hi))
    events: list[ScenarioEvent] = []
    kind = rng.random()
    if kind < 0.45:  # one or two abrupt stops
        t = float(rng.uniform(min(3.0, 0.2 * duration_s), min(8.0, 0.4 * duration_s)))
        for _ in range(int(rng.integers(1, 3))):
            stand = float(rng.uniform(0.5, 3.0))
            events.append(ScenarioEvent(t=t, action="stop", duration_s=stand))
            t += stand + float(rng.uniform(4.0, 9.0))
            if t > duration_s - 3.0:
                break
    if 0.3 < kind < 0.75:  # speed changes (some together with stops)
        times = rng.uniform(0.15 * duration_s, 0.85 * duration_s, size=int(rng.integers(1, 3)))
        for t in sorted(times):
            events.append(
                ScenarioEvent(t=float(t), action="speed", value=float(rng.uniform(0.3, speed_hi)))
            )
    return Scenario(
        name=f"phase-train-{seed}",
        description="random walker for gait-phase training",
        duration_s=duration_s,
        seed=seed,
        gait=GaitSettings(
            speed_mps=speed, height_m=height, mass_kg=mass, pattern="crouch" if crouch else "normal"
        ),
        events=events,
    )


def sequences_from_arrays(
    arrays: dict[str, np.ndarray], spec: FeatureSpec, trial: int = -1
) -> list[Sequence]:
    n = len(arrays["t_s"])
    idx = frame_sample_index(n, spec)
    out = []
    for side in SIDES:
        walking = np.asarray(arrays[f"{side}_walking"], dtype=bool)[idx]
        phase = np.asarray(arrays[f"{side}_phase_pct"], dtype=np.float64)[idx]
        phase = np.where(walking, phase, np.nan)
        out.append(Sequence(trial, side, leg_features(arrays, side, spec), phase, walking))
    return out


MAX_PITCH_OFFSET_RAD = np.radians(10.0)


def pitch_mounting(
    arrays: dict[str, np.ndarray], offsets: dict[tuple[str, str], float]
) -> dict[str, np.ndarray]:
    """Rotate each listed sensor's accelerometer about the sagittal axis by its offset, so
    its tilt reads the segment pitch + offset (docs/frames.md axes)."""
    out = dict(arrays)
    for (side, seg), delta in offsets.items():
        key = f"{side}_{seg}_accel"
        accel = np.array(arrays[key], dtype=np.float64)
        e_axis, n_axis = (2, 1) if seg == "shank" else (0, 1)
        ae, an = accel[:, e_axis].copy(), accel[:, n_axis].copy()
        accel[:, e_axis] = ae * np.cos(delta) + an * np.sin(delta)
        accel[:, n_axis] = an * np.cos(delta) - ae * np.sin(delta)
        out[key] = accel.astype(arrays[key].dtype)
    return out


def trial_arrays(
    trial: int,
    spec: FeatureSpec,
    seed_base: int = DEFAULT_SEED_BASE,
    duration_s: float = 30.0,
    augment: bool = True,
) -> dict[str, np.ndarray]:
    scenario = random_scenario(trial, seed_base, duration_s)
    if not augment:
        return generate_arrays(scenario, scenario.seed, duration_s, spec.rate_hz)
    rng = np.random.default_rng([scenario.seed, 1])  # independent of the scenario's draws
    mounting = ImuMounting(
        thigh_fraction=float(rng.uniform(0.25, 0.75)), shank_fraction=float(rng.uniform(0.25, 0.75))
    )
    errors = ImuErrorModel(misalignment_deg=float(rng.uniform(0.0, 8.0)))
    arrays = generate_arrays(
        scenario, scenario.seed, duration_s, spec.rate_hz, imu_errors=errors, mounting=mounting
    )
    offsets = {
        (side, seg): float(rng.uniform(-MAX_PITCH_OFFSET_RAD, MAX_PITCH_OFFSET_RAD))
        for side in SIDES
        for seg in ("thigh", "shank")
    }
    return pitch_mounting(arrays, offsets)


def make_trials(
    n_trials: int,
    spec: FeatureSpec,
    seed_base: int = DEFAULT_SEED_BASE,
    duration_s: float = 30.0,
    augment: bool = True,
) -> list[Sequence]:
    sequences: list[Sequence] = []
    for i in range(n_trials):
        arrays = trial_arrays(i, spec, seed_base, duration_s, augment)
        sequences.extend(sequences_from_arrays(arrays, spec, trial=i))
    return sequences


# --- Real recordings (gait-real style CSVs) as extra training data -------------------
#
# Only for the leave-one-subject-out mode (train_pipeline ``loso``): the files a fold
# trains on never include the file it is evaluated on. Each file is replayed through
# ``CsvReplaySource`` (the same 200 Hz → 500 Hz IMU synthesis as the evaluation) several
# times, each copy with its own augmentation: a time warp (the recording's clock scaled by
# 0.85-1.15, i.e. a faster or slower walk with the same joint curves and contact-flag
# phase), IMU position along the segments, 0-8 degrees misalignment, +-10 degrees sagittal
# mounting pitch per sensor, a body height of 1.5-1.95 m (the hip motion csv_replay adds),
# and fresh sensor noise.

REAL_TRIAL_BASE = 100_000  # trial ids of real copies: base + 100 * file index + copy
MAX_TIME_WARP = 0.15


def _warped_csv(path: Path, factor: float, directory: Path) -> Path:
    """A copy of ``path`` with its time column (the first) multiplied by ``factor``."""
    lines = path.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        if not line:
            continue
        t, rest = line.split(",", 1)
        out.append(f"{float(t) * factor:.9g},{rest}")
    target = directory / f"{path.stem}_w{factor:.4f}.csv"
    target.write_text("\n".join(out) + "\n")
    return target


def real_trial_arrays(
    path: Path, copy: int, spec: FeatureSpec, seed: int, augment: bool = True
) -> dict[str, np.ndarray]:
    """One augmented 500 Hz replay of a real recording (copy ``copy``)."""
    import tempfile

    from gaitsim.csv_replay import CsvReplaySource
    from offline.phase.evaluation import REAL_HIP_CLOCK

    if not augment:
        return CsvReplaySource(
            path, rate_hz=spec.rate_hz, seed=seed, hip_clock=REAL_HIP_CLOCK
        ).arrays()
    rng = np.random.default_rng([seed, copy, 7])
    warp = float(rng.uniform(1.0 - MAX_TIME_WARP, 1.0 + MAX_TIME_WARP)) if copy > 0 else 1.0
    mounting = ImuMounting(
        thigh_fraction=float(rng.uniform(0.25, 0.75)), shank_fraction=float(rng.uniform(0.25, 0.75))
    )
    errors = ImuErrorModel(misalignment_deg=float(rng.uniform(0.0, 8.0)))
    height = float(rng.uniform(1.5, 1.95))
    with tempfile.TemporaryDirectory() as tmp:
        source_path = _warped_csv(path, warp, Path(tmp)) if warp != 1.0 else path
        arrays = CsvReplaySource(
            source_path,
            rate_hz=spec.rate_hz,
            seed=seed * 1000 + copy,
            height_m=height,
            imu_errors=errors,
            mounting=mounting,
            hip_clock=REAL_HIP_CLOCK,
        ).arrays()
    offsets = {
        (side, seg): float(rng.uniform(-MAX_PITCH_OFFSET_RAD, MAX_PITCH_OFFSET_RAD))
        for side in SIDES
        for seg in ("thigh", "shank")
    }
    return pitch_mounting(arrays, offsets)


def make_real_trials(
    paths: list[Path],
    copies: int,
    spec: FeatureSpec,
    seed: int = 0,
    file_ids: list[int] | None = None,
) -> list[Sequence]:
    """``copies`` augmented replays of each file; trial id base + 100·file id + copy."""
    ids = file_ids if file_ids is not None else list(range(len(paths)))
    sequences: list[Sequence] = []
    for fid, path in zip(ids, paths, strict=True):
        for c in range(copies):
            arrays = real_trial_arrays(path, c, spec, seed)
            trial = REAL_TRIAL_BASE + 100 * fid + c
            for seq in sequences_from_arrays(arrays, spec, trial=trial):
                # The phase is undefined before the first and after the last heel strike
                # of a recording, but the person walks: cut those frames rather than
                # teach the standing head that they are standing.
                defined = np.flatnonzero(np.isfinite(seq.phase_pct))
                keep = slice(int(defined[0]), int(defined[-1]) + 1)
                sequences.append(
                    Sequence(
                        seq.trial,
                        seq.side,
                        seq.features[keep],
                        seq.phase_pct[keep],
                        seq.walking[keep],
                    )
                )
    return sequences
