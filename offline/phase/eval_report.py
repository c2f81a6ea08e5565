"""The evaluation report: JSON, an acceptance table, and the Fig. 8-style stop plot."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from exolink.metrics import json_safe
from offline.phase.evaluation import STEADY, LegTrace, pooled

# The acceptance targets on Pearson r.
# The thigh-only networks' goals are the lost-shank issue's.
TARGETS: dict[str, dict[str, float]] = {
    "steady": {"lstm": 0.99, "cnn": 0.99, "lstm_thigh": 0.985, "cnn_thigh": 0.985},
    "abrupt-stop": {"lstm": 0.97, "cnn": 0.97, "lstm_thigh": 0.98, "cnn_thigh": 0.98},
    "cp-crouch": {"lstm": 0.97, "cnn": 0.95, "lstm_thigh": 0.96, "cnn_thigh": 0.96},
    "gait-real": {"lstm": 0.95, "cnn": 0.95, "lstm_thigh": 0.93, "cnn_thigh": 0.93},
}
STOP_LATENCY_TARGET_MS = 150.0
PAPER = {
    "abrupt-stop": {"lstm": 0.946, "cnn": 0.9451, "oscillator": 0.6556},
    "cp-crouch": {"lstm": 0.9675, "cnn": 0.9512, "oscillator": 0.3189},
}


def summary_rows(
    results: Mapping[str, Mapping[str, Any]],
    traces: Mapping[str, Mapping[str, list[LegTrace]]],
    estimators: Sequence[str],
) -> dict[str, dict[str, Any]]:
    """Acceptance rows: steady (all speeds pooled), abrupt-stop, cp-crouch, gait-real."""
    rows: dict[str, dict[str, Any]] = {}
    groups = {
        "steady": [n for n in results if n in STEADY],
        "abrupt-stop": [n for n in results if n == "abrupt-stop"],
        "cp-crouch": [n for n in results if n == "cp-crouch"],
        "gait-real": [n for n in results if n.startswith("gait-real/")],
    }
    # A dataset given as a path (a CSV, an .npz) has no acceptance row: its own row.
    grouped = {n for names in groups.values() for n in names}
    groups.update({n: [n] for n in results if n not in grouped})
    for row, names in groups.items():
        if not names:
            continue
        rows[row] = {}
        for est in estimators:
            scored = pooled(traces, names, est)  # type: ignore[arg-type]
            if scored is None:
                skipped = _skipped(results, names, est)
                if skipped is not None:
                    rows[row][est] = {"skipped": skipped}
                continue
            target = TARGETS.get(row, {}).get(est)
            scored["target_pearson_r"] = target
            if target is not None and scored["pearson_r"] is not None:
                scored["meets_target"] = scored["pearson_r"] >= target
            rows[row][est] = scored
    return rows


def _skipped(results: Mapping[str, Mapping[str, Any]], names: list[str], est: str) -> str | None:
    """Why no case of a row could score ``est`` (one reason, or one per case)."""
    why = {n: results[n][est]["skipped"] for n in names if "skipped" in results[n].get(est, {})}
    if not why:
        return None
    if len(set(why.values())) == 1:
        return next(iter(why.values()))
    return "; ".join(f"{n}: {reason}" for n, reason in why.items())


def write_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe(payload), indent=2, allow_nan=False) + "\n")


def plot_stop(
    path: Path,
    traces: Mapping[str, list[LegTrace]],
    leg: int = 0,
    window_s: tuple[float, float] = (-3.0, 4.0),
) -> Path | None:
    """Estimated vs true phase around the first true stop, one panel per estimator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(traces.values()))[leg]
    onset = np.flatnonzero(first.true_standing[1:] & ~first.true_standing[:-1])
    if onset.size == 0:
        return None
    t0 = float(first.t_s[onset[0] + 1])
    lo, hi = t0 + window_s[0], t0 + window_s[1]
    names = list(traces)
    fig, axes = plt.subplots(
        len(names), 1, figsize=(8, 1.9 * len(names)), sharex=True, squeeze=False
    )
    for ax, name in zip(axes[:, 0], names, strict=True):
        tr = traces[name][leg]
        sel = (tr.t_s >= lo) & (tr.t_s <= hi)
        ax.plot(tr.t_s[sel] - t0, tr.true_phase[sel], color="black", lw=1.2, label="true")
        es = (tr.est_t_s >= lo) & (tr.est_t_s <= hi)
        ax.plot(tr.est_t_s[es] - t0, tr.est_phase[es], color="tab:red", lw=0.9, label="estimate")
        stand = np.where(tr.est_standing[es], 105.0, np.nan)
        ax.plot(tr.est_t_s[es] - t0, stand, color="tab:blue", lw=3, label="est. standing")
        true_stand = np.where(tr.true_standing[sel], 110.0, np.nan)
        ax.plot(tr.t_s[sel] - t0, true_stand, color="gray", lw=3, label="true standing")
        ax.set_ylabel(f"{name}\nphase %")
        ax.set_ylim(-5, 115)
    axes[0, 0].legend(loc="upper left", fontsize=7, ncol=4)
    axes[-1, 0].set_xlabel("time from the true stop [s]")
    fig.suptitle("Gait phase through an abrupt stop (held-out seed), cf. paper Fig. 8")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
