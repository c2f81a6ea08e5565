"""Phase inference latency per sample, through the live ``update()`` path (batch 1).

One *sample* is one IMU instant of one leg: the calls for every segment the estimator
needs (thigh and shank for the networks). For the networks 1 sample in ``decimation``
(5 at 500 Hz) runs the network step; the others only filter and extrapolate. p99 therefore
covers the network step. ``network_step_us`` times the step alone, and for the LSTM
``torch_eager_step_us`` gives the same step in torch eager for comparison.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from exolink.scenario import load_scenario
from gaitsim.datasets import generate_arrays
from services.phase.estimators import create_estimator

ESTIMATORS = ("oscillator", "stride_timer", "lstm", "cnn")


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
) -> dict[str, float]:
    est = create_estimator(name, None, members)
    segs = [s for s in ("thigh", "shank") if s in est.required_segments]
    t = arrays["t_s"].tolist()
    feeds = [
        (
            s,
            arrays[f"right_{s}_gyro"].astype(float).tolist(),
            arrays[f"right_{s}_accel"].astype(float).tolist(),
        )
        for s in segs
    ]
    update = est.update
    clock = time.perf_counter_ns
    times = []
    for i, ti in enumerate(t):
        start = clock()
        for seg, gyro, accel in feeds:
            update(ti, seg, gyro[i], accel[i])
        times.append(clock() - start)
    warm = len(times) // 10  # caches, allocator and branch predictors settle first
    return _percentiles(times[warm:])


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
    for name in ESTIMATORS:
        entry: dict[str, Any] = _per_sample(name, arrays)
        if name in ("lstm", "cnn"):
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
