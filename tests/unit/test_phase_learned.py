"""The committed networks as live estimators: registry, frame assembly, accuracy on a
short held-out walk, stop state, and the real recordings (skipped without /work/shared)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exolink.config import PhaseConfig
from exolink.errors import ConfigError
from exolink.scenario import load_scenario
from gaitsim.datasets import generate_arrays
from offline.phase.evaluation import run_leg, score
from services.phase.estimators import REGISTRY, create_estimator
from services.phase.learned_estimator import FrameAssembler
from services.phase.model_bundle import default_path, load_bundle

NETWORKS = ["lstm", "cnn"]


def test_every_registered_estimator_is_a_config_choice() -> None:
    for name in REGISTRY:
        assert PhaseConfig(estimator=name).estimator == name  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        create_estimator("kalman")
    with pytest.raises(ConfigError):
        create_estimator("oscillator", "some/weights.npz")


@pytest.mark.parametrize("name", NETWORKS)
def test_committed_weights_load_with_a_model_card(name: str) -> None:
    bundle = load_bundle(default_path(name))
    card = bundle.card
    assert card["architecture"]["model"] == name
    assert "seed" in card["training"] and "data" in card["training"]
    assert bundle.norm_mean.shape == (len(bundle.spec.channels),)
    assert create_estimator(name).required_segments == ("thigh", "shank")


def test_frame_assembler_emits_once_per_complete_instant() -> None:
    fa = FrameAssembler(("thigh", "shank"))
    g, a = [0.0, 0.0, 0.0], [0.0, 9.81, 0.0]
    assert fa.add(0.0, "thigh", g, a) is None
    frame = fa.add(0.0, "shank", g, a)
    assert frame is not None and set(frame) == {"thigh", "shank"}
    # Separate subscriptions: the thigh of the next instant may overtake the shank.
    assert fa.add(0.002, "thigh", g, a) is None
    assert fa.add(0.004, "thigh", g, a) is None
    assert fa.add(0.002, "shank", g, a) is not None
    assert fa.add(0.004, "shank", g, a) is not None
    assert fa.dropped == 0
    assert fa.add(0.006, "thigh", g, a) is None  # its shank never comes
    assert fa.add(0.008, "thigh", g, a) is None
    assert fa.add(0.008, "shank", g, a) is not None
    assert fa.dropped == 1
    assert fa.add(0.006, "shank", g, a) is None  # too late: frames stay in time order
    assert fa.add(0.010, "pelvis", g, a) is None


@pytest.fixture(scope="module")
def held_out_stop() -> dict[str, np.ndarray]:
    # Seed 7 is neither a training seed (>= 10000) nor one of the report's (101-103).
    return generate_arrays(load_scenario("abrupt-stop"), seed=7, duration_s=13.0)


@pytest.mark.parametrize("name", NETWORKS)
def test_committed_network_tracks_phase_and_detects_the_stop(name: str, held_out_stop) -> None:
    legs = [run_leg(create_estimator(name), held_out_stop, side) for side in ("left", "right")]
    s = score(legs)
    assert s["pearson_r"] is not None and s["pearson_r"] > 0.95, s
    # After the first second (the warm-up, reported at half confidence) the phase is close.
    for leg in legs:
        est, truth = leg.matched()
        settled = (leg.est_t_s >= 1.0) & np.isfinite(truth)
        err = (est[settled] - truth[settled] + 50.0) % 100.0 - 50.0
        assert np.sqrt(np.mean(err * err)) < 2.0, s
    assert s["stops"] == 2 and s["stops_missed"] == 0, s
    assert s["stop_detect_latency_ms"] < 300.0, s
    for leg in legs:
        standing = leg.est_standing
        assert not standing[(leg.est_t_s > 3.0) & (leg.est_t_s < 7.0)].any()  # walking
        conf = leg.est_confidence[standing]
        assert conf.size and np.all(conf == 0.0)  # the torque service fades on this


@pytest.mark.parametrize("name", NETWORKS)
def test_outputs_are_valid_and_a_corrupt_sample_is_rejected(name: str) -> None:
    est = create_estimator(name)
    arrays = generate_arrays(load_scenario("walk-1.0"), seed=8, duration_s=3.0)
    out = None
    for i in range(len(arrays["t_s"])):
        for seg in ("thigh", "shank"):
            out = est.update(
                float(arrays["t_s"][i]),
                seg,
                arrays[f"left_{seg}_gyro"][i],
                arrays[f"left_{seg}_accel"][i],
            )
    assert out is not None and 0.0 <= out.phase_pct < 100.0
    t = float(arrays["t_s"][-1]) + 0.002
    est.update(t, "thigh", [math.nan, 0.0, 0.0], [0.0, 9.81, 0.0])
    bad = est.update(t, "shank", [0.0, 0.0, 0.0], [0.0, 9.81, 0.0])
    assert bad is not None and bad.confidence == 0.0 and bad.phase_pct == out.phase_pct


@pytest.mark.parametrize("name", NETWORKS)
def test_real_recording_never_seen_in_training(name: str, shared) -> None:
    """healthy_young through the leave-one-subject-out model that never saw it."""
    from offline.phase.evaluation import check_never_seen, loso_bundle_path, real_arrays
    from services.phase.model_bundle import WEIGHTS_DIR

    path = shared / "data" / "gait-real" / "healthy_young.csv"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    bundle = loso_bundle_path(WEIGHTS_DIR, name, "healthy_young")
    assert check_never_seen(load_bundle(bundle).card, "healthy_young")["held_out_real_file"]
    arrays = real_arrays(path)
    cut = {k: v[: 500 * 20] for k, v in arrays.items()}  # 20 s keep the test fast
    legs = [run_leg(create_estimator(name, str(bundle)), cut, side) for side in ("left", "right")]
    s = score(legs)
    assert s["pearson_r"] is not None and s["pearson_r"] > 0.9, s


@pytest.mark.parametrize("name", NETWORKS)
def test_committed_default_never_saw_the_file_it_holds_out(name: str) -> None:
    from offline.phase.evaluation import check_never_seen

    card = load_bundle(default_path(name)).card
    held = card["loso"]["held_out_real_file"]
    assert held not in card["loso"]["real_training_files"]
    assert check_never_seen(card, held)["held_out_real_file"] == held


@pytest.mark.parametrize("name", ["lstm", "cnn"])
def test_a_whole_frame_at_once_is_its_segments_one_by_one(name: str) -> None:
    """update_frame (the phase node's path for an IMU frame) gives what update per segment
    gives, sample for sample, through corrupt readings and repeated or late instants."""
    rng = np.random.default_rng(4)
    one, whole = create_estimator(name), create_estimator(name)
    t = 0.0
    for k in range(3000):
        t = t - 0.004 if k % 997 == 0 else t + 0.002  # now and then an instant from the past
        readings = {}
        for segment in one.required_segments:
            gyro = rng.normal(0.0, 2.0, 3)
            accel = rng.normal(0.0, 5.0, 3) + (0.0, 9.8, 0.0)
            if k % 613 == 0:
                gyro[1] = math.nan
            readings[segment] = (tuple(gyro.tolist()), tuple(accel.tolist()))
        outputs = [one.update(t, segment, *reading) for segment, reading in readings.items()]
        assert whole.update_frame(t, readings) == outputs[-1], k
        assert all(out is None for out in outputs[:-1])
    assert one.rejected == whole.rejected > 0
    assert one._assembler.dropped == whole._assembler.dropped > 0


def test_a_whole_instant_completes_one_started_segment_by_segment() -> None:
    assembler = FrameAssembler(("thigh", "shank"))
    assert assembler.add(0.002, "thigh", (1.0,), (2.0,)) is None
    assert assembler.add(0.004, "shank", (3.0,), (4.0,)) is None
    frame = assembler.whole(
        0.004, {"thigh": ((5.0,), (6.0,)), "shank": ((7.0,), (8.0,)), "pelvis": ((0.0,), (0.0,))}
    )
    assert frame == {"thigh": ((5.0,), (6.0,)), "shank": ((7.0,), (8.0,))}
    assert assembler.dropped == 1  # the incomplete instant before it
    assert assembler.whole(0.004, {"thigh": ((5.0,), (6.0,)), "shank": ((7.0,), (8.0,))}) is None
    assert assembler.dropped == 3  # as add would count each of its two segments


@pytest.mark.parametrize("name", NETWORKS)
def test_the_network_runs_at_its_own_rate_from_200_hz_imus(name: str) -> None:
    """The committed model (trained from 500 Hz frames) takes 200 Hz frames at the same
    100 Hz model rate and tracks as well (the stack's default IMU rate is 200 Hz)."""
    arrays = generate_arrays(load_scenario("abrupt-stop"), seed=7, duration_s=13.0, rate_hz=200.0)
    legs = [
        run_leg(create_estimator(name, imu_rate_hz=200.0), arrays, side)
        for side in ("left", "right")
    ]
    s = score(legs)
    assert s["pearson_r"] is not None and s["pearson_r"] > 0.95, s
    assert s["stops"] == 2 and s["stops_missed"] == 0, s


def test_an_imu_rate_the_model_rate_does_not_divide_is_refused_clearly() -> None:
    spec = load_bundle(default_path("lstm")).spec
    assert spec.at_input_rate(200.0).decimation == 2
    assert spec.at_input_rate(200.0).model_rate_hz == spec.model_rate_hz
    with pytest.raises(ConfigError, match="250 Hz is not a whole multiple .* 100 Hz"):
        create_estimator("lstm", imu_rate_hz=250.0)
    with pytest.raises(ConfigError, match="must be > 0"):
        spec.at_input_rate(float("nan"))
