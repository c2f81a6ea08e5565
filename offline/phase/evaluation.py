"""Offline evaluation of leg estimators through their live ``update()`` path.

Every estimator is fed exactly what the phase node would feed it (one segment per call,
thigh then shank, 500 Hz), and scored with the report's metric functions
(``exolink.metrics``: Pearson r of wrapped phase, circular RMSE, stop-detection latency;
CONTRACTS.md). Nothing is unwrapped, shifted or dropped: every sample where the true
phase is defined counts.

Cases: steady walking at each built-in speed, ``abrupt-stop`` and ``cp-crouch`` on held-out
seeds (training uses scenario seeds from 10 000 on), and the real recordings in
``gait-real`` (never used in training), replayed through ``csv_replay`` (IMU signals
derived from the recorded thigh and shank pitch alone: the replayed hip is timed by the
thighs' crossings, never by the heel-contact labels the estimate is scored against).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exolink.metrics import circular_rmse_pct, pearson_r, stop_detection
from exolink.scenario import load_scenario
from gaitsim.datasets import generate_arrays, load_dataset
from services.phase.estimators import LegPhaseEstimator

SIDES = ("left", "right")
STEADY = ("walk-0.5", "walk-1.0", "walk-1.5", "walk-2.0")
SYNTHETIC_CASES = (*STEADY, "abrupt-stop", "cp-crouch")
EVAL_SEEDS = (101, 102, 103)
# Diagnostic only: how much of a run's error is its start-up (the estimator has not yet
# seen a window of the stride it starts in). The metrics themselves count every sample.
START_UP_S = 1.0
REAL_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "gait-real"
# The labels must not time any input signal (csv_replay.py, step 2).
REAL_HIP_CLOCK = "thighs"

EstimatorFactory = Callable[[], LegPhaseEstimator]


@dataclass
class LegTrace:
    """One leg of one run: truth per input sample and estimates per emitted sample."""

    t_s: np.ndarray
    true_phase: np.ndarray  # NaN while standing / undefined
    true_standing: np.ndarray
    est_t_s: np.ndarray
    est_phase: np.ndarray
    est_standing: np.ndarray
    est_confidence: np.ndarray

    def matched(self) -> tuple[np.ndarray, np.ndarray]:
        """(estimate, truth) at the estimate times (they are input sample times)."""
        idx = np.searchsorted(self.t_s, self.est_t_s - 1e-9)
        idx = np.clip(idx, 0, len(self.t_s) - 1)
        return self.est_phase, self.true_phase[idx]


def run_leg(estimator: LegPhaseEstimator, arrays: Mapping[str, np.ndarray], side: str) -> LegTrace:
    t = np.asarray(arrays["t_s"], dtype=np.float64)
    feeds = [
        (
            seg,
            np.asarray(arrays[f"{side}_{seg}_gyro"], dtype=np.float64).tolist(),
            np.asarray(arrays[f"{side}_{seg}_accel"], dtype=np.float64).tolist(),
            segment_present(arrays, side, seg).tolist(),
        )
        for seg in ("thigh", "shank")
        if seg in estimator.required_segments
    ]
    est_t, est_phase, est_stand, est_conf = [], [], [], []

    def take(ti: float, out: object) -> None:
        if out is not None:
            est_t.append(ti)
            est_phase.append(out.phase_pct)  # type: ignore[attr-defined]
            est_stand.append(out.standing)  # type: ignore[attr-defined]
            est_conf.append(out.confidence)  # type: ignore[attr-defined]

    whole = getattr(estimator, "update_frame", None)
    partial = bool(getattr(estimator, "accepts_partial_frames", False))
    if whole is not None:  # as the phase node feeds it: one frame per instant
        for i, ti in enumerate(t.tolist()):
            readings = {
                seg: (gyro[i], accel[i]) for seg, gyro, accel, present in feeds if present[i]
            }
            if len(readings) == len(feeds) or partial:
                take(ti, whole(ti, readings))
        return _trace(t, arrays, side, est_t, est_phase, est_stand, est_conf)
    update = estimator.update
    for i, ti in enumerate(t.tolist()):
        for seg, gyro, accel, present in feeds:
            if not present[i]:  # the sensor delivered nothing: the node feeds nothing
                continue
            take(ti, update(ti, seg, gyro[i], accel[i]))
    return _trace(t, arrays, side, est_t, est_phase, est_stand, est_conf)


def _trace(
    t: np.ndarray,
    arrays: Mapping[str, np.ndarray],
    side: str,
    est_t: list[float],
    est_phase: list[float],
    est_stand: list[bool],
    est_conf: list[float],
) -> LegTrace:
    walking = np.asarray(arrays[f"{side}_walking"], dtype=bool)
    phase = np.where(walking, np.asarray(arrays[f"{side}_phase_pct"], dtype=np.float64), np.nan)
    return LegTrace(
        t,
        phase,
        ~walking,
        np.array(est_t),
        np.array(est_phase),
        np.array(est_stand, dtype=bool),
        np.array(est_conf),
    )


def segment_present(arrays: Mapping[str, np.ndarray], side: str, segment: str) -> np.ndarray:
    """Where the sensor delivered readings (arrays without ``*_present`` have it always)."""
    key = f"{side}_{segment}_present"
    if key in arrays:
        return np.asarray(arrays[key], dtype=bool)
    return np.ones(len(arrays["t_s"]), dtype=bool)


def leg_unscorable(
    arrays: Mapping[str, np.ndarray], side: str, segments: Iterable[str]
) -> str | None:
    """Why this leg cannot score an estimator needing ``segments``, or None if it can."""
    missing = [seg for seg in segments if not segment_present(arrays, side, seg).any()]
    if missing:
        return f"no {' or '.join(missing)} IMU"
    if not np.asarray(arrays[f"{side}_walking"], dtype=bool).any():
        return "no ground truth (no phase or contact column, or no complete stride)"
    return None


def skip_reason(segments: Iterable[str], why: Mapping[str, str]) -> str:
    """The result text of an estimator that could run on no leg of a case."""
    needs = " + ".join(segments)
    legs = "; ".join(f"{leg}: {reason}" for leg, reason in why.items())
    return f"needs {needs} IMU and ground truth on a leg; {legs}"


def mean_phase_offset_pct(estimate: np.ndarray, truth: np.ndarray) -> float | None:
    """Mean signed error wrapped into [−50, 50) % (positive: the estimate runs ahead).

    A constant offset is what costs wrapped-phase r most (≈ 6 × the offset as a fraction
    of the stride), and, unlike noise, a per-person calibration could remove it.
    """
    mask = np.isfinite(truth) & np.isfinite(estimate)
    if not mask.any():
        return None
    return float(np.mean((estimate[mask] - truth[mask] + 50.0) % 100.0 - 50.0))


def wrap_offsets_s(
    t_s: np.ndarray, estimate: np.ndarray, truth: np.ndarray, max_offset_s: float = 0.05
) -> np.ndarray:
    """For each true heel strike (a wrap of the defined truth) with an estimated wrap
    within ``max_offset_s``: estimated minus true wrap time (negative: early)."""

    def wraps(phase: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return np.flatnonzero(np.diff(phase) < -50.0) + 1

    true_w, est_w = wraps(truth), wraps(estimate)
    if not len(true_w) or not len(est_w):
        return np.empty(0)
    at = np.searchsorted(est_w, true_w)
    nearest = est_w[np.clip(at, 0, len(est_w) - 1)]
    before = est_w[np.clip(at - 1, 0, len(est_w) - 1)]
    pick = np.where(np.abs(nearest - true_w) <= np.abs(before - true_w), nearest, before)
    offsets = t_s[pick] - t_s[true_w]
    return offsets[np.abs(offsets) <= max_offset_s]


def score(traces: Iterable[LegTrace]) -> dict[str, Any]:
    """Pooled metrics over legs and runs (as the live report pools both legs)."""
    est, tru, tru_settled, lats, false_rates, wrap_offsets = [], [], [], [], [], []
    for tr in traces:
        e, t = tr.matched()
        est.append(e)
        tru.append(t)
        start = tr.t_s[0] if len(tr.t_s) else 0.0
        tru_settled.append(np.where(tr.est_t_s >= start + START_UP_S, t, np.nan))
        wrap_offsets.append(wrap_offsets_s(tr.est_t_s, e, t))
        lat, false_rate = stop_detection(tr.t_s, tr.true_standing, tr.est_t_s, tr.est_standing)
        lats.extend(lat)
        if false_rate is not None:
            false_rates.append(false_rate)
    e_all, t_all = np.concatenate(est), np.concatenate(tru)
    t_settled = np.concatenate(tru_settled)
    offsets = np.concatenate(wrap_offsets)
    detected = [v for v in lats if v is not None]
    return {
        "pearson_r": pearson_r(e_all, t_all),
        "rmse_pct": circular_rmse_pct(e_all, t_all),
        "stop_detect_latency_ms": float(np.mean(detected)) if detected else None,
        "stop_detect_latency_max_ms": float(np.max(detected)) if detected else None,
        "stops": len(lats),
        "stops_missed": sum(1 for v in lats if v is None),
        "false_stops_per_min": float(np.mean(false_rates)) if false_rates else None,
        "samples": int(np.isfinite(t_all).sum()),
        # Diagnostics (not report metrics): a constant offset vs wrap timing.
        "phase_offset_pct": mean_phase_offset_pct(e_all, t_all),
        "wrap_offset_ms": float(1e3 * np.mean(offsets)) if len(offsets) else None,
        "wraps_matched": int(len(offsets)),
        # Not the metric (that counts every sample): the same figures without each run's
        # first START_UP_S, to tell start-up from steady-state error.
        "pearson_r_after_start_up": pearson_r(e_all, t_settled),
        "rmse_pct_after_start_up": circular_rmse_pct(e_all, t_settled),
    }


def synthetic_arrays(scenario: str, seed: int) -> dict[str, np.ndarray]:
    sc = load_scenario(scenario)
    return generate_arrays(sc, seed)


def real_arrays(path: Path, seed: int = 0) -> dict[str, np.ndarray]:
    from gaitsim.csv_replay import CsvReplaySource

    return CsvReplaySource(path, rate_hz=500.0, seed=seed, hip_clock=REAL_HIP_CLOCK).arrays()


@dataclass(frozen=True)
class Case:
    name: str
    runs: tuple[Callable[[], dict[str, np.ndarray]], ...]
    real: bool = False


def synthetic_case(scenario: str, seeds: Iterable[int]) -> Case:
    return Case(scenario, tuple((lambda s=s: synthetic_arrays(scenario, s)) for s in seeds))


def csv_case(path: Path, real_dir: Path = REAL_DIR) -> Case:
    """A recording as a case: ``gait-real/<stem>`` when it is one of the gait-real files
    (so that the leave-one-subject-out bundles apply), else its stem."""
    real = path.resolve().parent == real_dir.resolve()
    name = f"gait-real/{path.stem}" if real else path.stem
    return Case(name, ((lambda: real_arrays(path)),), real=True)


def real_cases(directory: Path, real_dir: Path | None = None) -> list[Case]:
    """The CSVs of ``directory``; all of them gait-real unless ``real_dir`` says where
    gait-real is."""
    files = sorted(directory.glob("*.csv"))
    return [csv_case(f, directory if real_dir is None else real_dir) for f in files]


def resolve_dataset(dataset: str, seeds: Iterable[int], real_dir: Path = REAL_DIR) -> list[Case]:
    """``synthetic-all``, ``synthetic-<scenario>``, ``real``, ``all``, or a path (a
    gait-real style CSV, a directory of them, or an ``exo gait generate`` .npz)."""
    seeds = tuple(seeds)
    if dataset in ("all", "synthetic-all"):
        cases = [synthetic_case(s, seeds) for s in SYNTHETIC_CASES]
        if dataset == "all" and real_dir.is_dir():
            cases += real_cases(real_dir)
        return cases
    if dataset.startswith("synthetic-"):
        return [synthetic_case(dataset.removeprefix("synthetic-"), seeds)]
    if dataset == "real":
        return real_cases(real_dir)
    path = Path(dataset)
    if path.is_dir():
        return real_cases(path, real_dir)
    if path.suffix == ".npz":
        return [Case(path.stem, ((lambda: load_dataset(path)),))]
    return [csv_case(path, real_dir)]


def evaluate(
    cases: list[Case],
    estimators: Mapping[str, EstimatorFactory],
    on_case: Callable[[str, str, dict[str, Any]], None] | None = None,
    per_case: Callable[[str, str], EstimatorFactory | None] | None = None,
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, list[LegTrace]]]]:
    """Scores per case and estimator, plus the traces (for plots).

    ``per_case(case, estimator)`` may return another factory for one case (the
    leave-one-subject-out model that never saw that recording), or None for the default.

    A leg is scored by an estimator only where it has every segment the estimator's
    ``required_segments`` names, and ground truth. An estimator no leg of a case can
    score gets ``{"skipped": why}``; one some legs cannot score lists them under
    ``legs_skipped``.
    """
    results: dict[str, dict[str, Any]] = {}
    traces: dict[str, dict[str, list[LegTrace]]] = {}
    for case in cases:
        runs = [make() for make in case.runs]
        results[case.name] = {}
        traces[case.name] = {}
        for name, default_factory in estimators.items():
            special = per_case(case.name, name) if per_case is not None else None
            factory = special or default_factory
            legs, why = run_scorable_legs(factory, runs, len(runs) > 1)
            traces[case.name][name] = legs
            if legs:
                results[case.name][name] = score(legs)
                if why:
                    results[case.name][name]["legs_skipped"] = why
            else:
                segments = factory().required_segments
                results[case.name][name] = {"skipped": skip_reason(segments, why)}
            if on_case is not None:
                on_case(case.name, name, results[case.name][name])
    return results, traces


def run_scorable_legs(
    factory: EstimatorFactory, runs: list[dict[str, np.ndarray]], name_runs: bool
) -> tuple[list[LegTrace], dict[str, str]]:
    """Traces of every leg that can be scored, and why each other leg cannot."""
    legs: list[LegTrace] = []
    why: dict[str, str] = {}
    for k, arrays in enumerate(runs):
        for side in SIDES:
            estimator = factory()
            reason = leg_unscorable(arrays, side, estimator.required_segments)
            if reason is None:
                legs.append(run_leg(estimator, arrays, side))
            else:
                why[f"run {k} {side}" if name_runs else side] = reason
    return legs, why


def loso_bundle_path(directory: Path, estimator: str, stem: str) -> Path:
    return directory / f"{estimator}_loso_{stem}.npz"


def check_never_seen(card: Mapping[str, Any], stem: str) -> dict[str, Any]:
    """Provenance of a model evaluated on recording ``stem``; raises if it trained on it."""
    from exolink.errors import ConfigError

    loso = card.get("loso")
    data = str(card.get("training", {}).get("data", ""))
    if loso is None:
        if "no real recordings" not in data:
            raise ConfigError(f"model card does not show that {stem} was never trained on")
        return {
            "held_out_real_file": None,
            "real_training_files": [],
            "note": "synthetic-only model (no real recordings in training)",
        }
    if loso.get("held_out_real_file") != stem or stem in loso.get("real_training_files", []):
        raise ConfigError(
            f"model held out {loso.get('held_out_real_file')!r}, trained on "
            f"{loso.get('real_training_files')}: not valid for {stem}"
        )
    return {
        "held_out_real_file": stem,
        "real_training_files": list(loso.get("real_training_files", [])),
    }


def pooled(
    traces: dict[str, dict[str, list[LegTrace]]], names: Iterable[str], estimator: str
) -> dict[str, Any] | None:
    legs = [tr for n in names if n in traces for tr in traces[n].get(estimator, [])]
    return score(legs) if legs else None
