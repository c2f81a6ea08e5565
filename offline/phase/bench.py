"""Phase inference latency per sample, through the live ``update()`` path (batch 1).

One *sample* is one IMU instant of one leg: the calls for every segment the estimator
needs (thigh and shank for the networks; the whole frame at once where the estimator
takes frames, as the phase service feeds it). ``lstm_with_fallback`` is the default
service's leg: the LSTM and the thigh-only CNN beside it (its ``until_estimate_us``: the
part before the estimate leaves; the fallback runs after). For the networks 1 sample in
``decimation`` (5 at 500 Hz) runs the network step; the others only filter and
extrapolate. p99 therefore
covers the network step. ``network_step_us`` times the step alone, and for the LSTM
``torch_eager_step_us`` gives the same step in torch eager for comparison.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from exolink.scenario import load_scenario
from gaitsim.datasets import generate_arrays
from services.phase.estimators import LEARNED, create_estimator

ESTIMATORS = ("oscillator", "stride_timer", "lstm", "cnn", "lstm_thigh", "cnn_thigh")
# The default phase service: the LSTM with the thigh-only LSTM beside it, both run on
# every frame so the fallback is warm when a shank IMU is lost (sensor_fallback.py).
WITH_FALLBACK = {"lstm_with_fallback": "lstm", "cnn_with_fallback": "cnn"}


def _estimator(name: str, members: int | None, rate_hz: float) -> object:
    if name in WITH_FALLBACK:
        from exolink.config import PhaseConfig
        from services.phase.estimators import configured_estimator

        return configured_estimator(PhaseConfig(estimator=WITH_FALLBACK[name]), rate_hz)
    return create_estimator(name, None, members)


def _percentiles(ns: list[int]) -> dict[str, float]:
    arr = np.asarray(ns, dtype=np.float64) / 1e3
    return {
        "p50": float(np.percentile(arr, 50)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
        "n": int(arr.size),
    }


def _per_sample(
    name: str, arrays: dict[str, np.ndarray], members: int | None = None
) -> dict[str, Any]:
    t = arrays["t_s"].tolist()
    rate_hz = round(1.0 / float(np.median(np.diff(arrays["t_s"]))))
    est = _estimator(name, members, rate_hz)
    segs = [s for s in ("thigh", "shank") if s in est.required_segments]  # type: ignore[attr-defined]
    feeds = [
        (
            s,
            arrays[f"right_{s}_gyro"].astype(float).tolist(),
            arrays[f"right_{s}_accel"].astype(float).tolist(),
        )
        for s in segs
    ]
    clock = time.perf_counter_ns
    times = []
    whole = getattr(est, "update_frame", None)
    catch_up = getattr(est, "catch_up", None)
    before_estimate = []  # with a fallback: the part before the estimate leaves
    if catch_up is not None:
        for i, ti in enumerate(t):
            start = clock()
            whole(ti, {seg: (gyro[i], accel[i]) for seg, gyro, accel in feeds})  # type: ignore[misc]
            out = clock()
            catch_up()
            times.append(clock() - start)
            before_estimate.append(out - start)
    elif whole is not None:  # as the phase service calls it: every segment at once
        for i, ti in enumerate(t):
            start = clock()
            whole(ti, {seg: (gyro[i], accel[i]) for seg, gyro, accel in feeds})
            times.append(clock() - start)
    else:
        update = est.update  # type: ignore[attr-defined]
        for i, ti in enumerate(t):
            start = clock()
            for seg, gyro, accel in feeds:
                update(ti, seg, gyro[i], accel[i])
            times.append(clock() - start)
    warm = len(times) // 10  # caches, allocator and branch predictors settle first
    result: dict[str, Any] = _percentiles(times[warm:])
    if before_estimate:
        result["until_estimate_us"] = _percentiles(before_estimate[warm:])
    return result


def _network_step(name: str, steps: int, members: int | None = None) -> dict[str, float]:
    from services.phase.model_bundle import default_path, load_bundle

    bundle = load_bundle(default_path(name))
    net = (bundle if members is None else bundle.first(members)).network()
    x = np.random.default_rng(0).normal(size=(steps, len(bundle.spec.channels)))
    clock = time.perf_counter_ns
    times = []
    for row in x:
        start = clock()
        net.step(row)
        times.append(clock() - start)
    return _percentiles(times[steps // 10 :])


def _torch_lstm_step(steps: int) -> dict[str, float] | None:
    try:
        import torch

        from offline.phase.models import PhaseLSTM
    except ImportError:
        return None
    torch.set_num_threads(1)
    model = PhaseLSTM(8).eval()
    x = torch.randn(steps, 1, 1, 8)
    state = None
    clock = time.perf_counter_ns
    times = []
    with torch.no_grad():
        for row in x:
            start = clock()
            y, state = model.lstm(row, state)
            model.fc(y)
            times.append(clock() - start)
    return _percentiles(times[steps // 10 :])


def bench_phase_inference(quick: bool = False) -> dict[str, Any]:
    """Per-estimator per-sample latency [µs] (p50/p99/max) on a held-out walk."""
    duration = 4.0 if quick else 20.0
    arrays = generate_arrays(load_scenario("walk-1.0"), seed=101, duration_s=duration)
    steps = 500 if quick else 5000
    out: dict[str, Any] = {
        "unit": "us per sample (one leg, all its segments), batch 1",
        "samples": len(arrays["t_s"]),
    }
    for name in (*ESTIMATORS, *WITH_FALLBACK):
        entry: dict[str, Any] = _per_sample(name, arrays)
        if name in LEARNED:
            from services.phase.model_bundle import default_path, load_bundle

            entry["network_step_us"] = _network_step(name, steps)
            entry["networks"] = len(load_bundle(default_path(name)).members)
            if entry["networks"] > 1:  # what the ensemble costs over its best member alone
                entry["single_network"] = {
                    **_per_sample(name, arrays, 1),
                    "network_step_us": _network_step(name, steps, 1),
                }
        out[name] = entry
    torch_step = _torch_lstm_step(steps)
    if torch_step is not None:
        out["lstm"]["torch_eager_step_us"] = torch_step
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(bench_phase_inference(quick=False), indent=2))
