"""A leg whose shank IMU is lost keeps its phase on the thigh alone, and one whose
thigh IMU is lost fades out (services/phase/sensor_fallback.py), in the lock-step chain
(the phase, torque and emulator cores the services run)."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from exolink.config import load_config
from exolink.errors import ConfigError
from exolink.messages import PhaseSource
from exolink.metrics import pearson_r
from exolink.scenario import load_scenario
from gaitsim.datasets import generate_arrays
from offline.lockstep import simulate_legs
from offline.phase.evaluation import run_leg
from services.phase.estimators import configured_estimator, create_estimator
from services.phase.sensor_fallback import SensorFallbackEstimator

LOSS_START, LOSS_S = 7.0, 5.0  # deploy/scenarios/shank-imu-loss.yaml


@pytest.fixture(scope="module")
def shank_loss():
    return simulate_legs(load_config(), "shank-imu-loss")


def _between(result, start, stop):
    return (result.t_s >= start) & (result.t_s < stop)


def _switches(result) -> np.ndarray:
    """Tick indices where the estimate's source changed (the first estimate aside)."""
    source = result.phase_source
    return np.flatnonzero((source[1:] != source[:-1]) & (source[:-1] != 0)) + 1


def test_the_leg_switches_to_the_thigh_within_50_ms_and_back_after_the_shank_returns(shank_loss):
    right = shank_loss["right"]
    source = right.phase_source
    changes = _switches(right)
    switch_times = right.t_s[changes]
    assert [PhaseSource(int(source[i])) for i in changes] == [
        PhaseSource.THIGH,
        PhaseSource.THIGH_SHANK,
    ], switch_times
    # The estimate a tick uses is at most one IMU frame (5 ms) and one tick old.
    assert LOSS_START <= switch_times[0] <= LOSS_START + 0.05
    # Back after the shank is trusted again and the restarted network saw 3 strides.
    assert LOSS_START + LOSS_S + 2.0 < switch_times[1] < LOSS_START + LOSS_S + 6.0
    assert len(_switches(shank_loss["left"])) == 0


def test_through_the_lost_window_the_phase_holds_per_sample():
    # Scored per IMU sample, as the report scores it (the lock-step's per-tick copy of
    # the estimate is up to a frame old).
    config = load_config()
    arrays = generate_arrays(load_scenario("shank-imu-loss"), seed=0, rate_hz=200.0)
    assert not arrays["right_shank_present"][
        (arrays["t_s"] >= LOSS_START) & (arrays["t_s"] < LOSS_START + LOSS_S)
    ].any()
    leg = run_leg(configured_estimator(config.phase, 200.0), arrays, "right")
    lost = (leg.est_t_s >= LOSS_START) & (leg.est_t_s < LOSS_START + LOSS_S)
    truth = leg.true_phase[np.searchsorted(leg.t_s, leg.est_t_s[lost])]
    r = pearson_r(leg.est_phase[lost], truth)
    print(f"r through the lost window {r:.4f} over {lost.sum()} samples")
    assert lost.sum() >= 0.99 * LOSS_S * 200 and r is not None and r >= 0.97, r


def test_through_the_lost_window_the_leg_keeps_assisting(shank_loss):
    right = shank_loss["right"]
    states = np.array(right.states)
    assert np.all(states[right.t_s >= 2.0] == "ASSIST")
    assert right.tracking_error_pct() < 2.0


def test_no_torque_step_at_the_switches(shank_loss):
    right = shank_loss["right"]
    steps = np.abs(np.diff(right.ref_nm))
    normal = steps[_between(right, 2.0, LOSS_START)[1:]].max()
    for i in _switches(right):
        around = steps[i - 20 : i + 100]  # the switch and the blend after it
        assert around.max() <= normal, (right.t_s[i], around.max(), normal)


def test_a_lost_thigh_fades_the_leg_out(tmp_path: Path):
    path = _scenario_with(tmp_path, "thigh", "nan", 3.0)
    right = simulate_legs(load_config(), str(path))["right"]
    source = right.phase_source
    assert int(PhaseSource.NONE) in set(np.unique(source[_between(right, 5.0, 8.0)]))
    fade_time = load_config().torque.fade_time_s
    faded = _between(right, 5.0 + fade_time + 0.05, 8.0)
    walking = _between(right, 2.0, 5.0)
    # No reference, and what the wearer feels is the transparent mode's residue only
    # (the command still moves the motor with the leg: it is not zero).
    assert np.max(np.abs(right.ref_nm[faded])) < 0.05
    rms = np.sqrt(np.mean(right.measured_nm[faded] ** 2))
    assert rms < 0.05 * np.sqrt(np.mean(right.measured_nm[walking] ** 2)), rms
    # The thigh back: assistance returns.
    assert np.max(np.abs(right.ref_nm[right.t_s > 10.5])) > 2.0


def test_the_fallback_follows_the_config():
    config = load_config()
    assert isinstance(configured_estimator(config.phase, 200.0), SensorFallbackEstimator)
    plain = config.phase.model_copy(update={"fallback": "none"})
    assert not isinstance(configured_estimator(plain, 200.0), SensorFallbackEstimator)
    thigh_only = config.phase.model_copy(update={"estimator": "oscillator"})
    assert create_estimator("oscillator").required_segments == ("thigh",)
    assert not isinstance(configured_estimator(thigh_only, 200.0), SensorFallbackEstimator)
    wrong = config.phase.model_copy(update={"estimator": "oscillator", "fallback": "lstm_thigh"})
    with pytest.raises(ConfigError, match="stands in for a thigh"):
        configured_estimator(wrong, 200.0)


def _scenario_with(tmp_path: Path, segment: str, fault: str, duration_s: float) -> str:
    scenario = {
        "name": f"{segment}-{fault}",
        "description": "one injected IMU fault",
        "duration_s": 16,
        "seed": 0,
        "gait": {"speed_mps": 1.0},
        "events": [
            {
                "t": 5.0,
                "action": "imu_fault",
                "side": "right",
                "segment": segment,
                "fault": fault,
                "duration_s": duration_s,
            }
        ],
    }
    path = tmp_path / f"{segment}-{fault}.yaml"
    path.write_text(yaml.safe_dump(scenario))
    return str(path)


@pytest.mark.parametrize(("fault", "within_s"), [("nan", 0.005), ("stuck", 0.035)])
def test_a_shank_that_reads_nan_or_sticks_is_left_within_50_ms(tmp_path, fault, within_s):
    arrays = generate_arrays(
        load_scenario(_scenario_with(tmp_path, "shank", fault, 4.0)), seed=0, rate_hz=200.0
    )
    estimator = configured_estimator(load_config().phase, 200.0)
    run_leg(estimator, arrays, "right")
    switches = estimator.switches
    assert switches[0].source is PhaseSource.THIGH, switches
    assert 5.0 <= switches[0].t_s <= 5.0 + within_s, switches
    assert fault.replace("nan", "not_finite") in switches[0].reason
    assert switches[-1].source is PhaseSource.THIGH_SHANK and switches[-1].t_s > 9.0


def test_a_shank_that_flickers_keeps_the_leg_on_the_thigh():
    from services.phase.sensor_fallback import FallbackParams

    arrays = generate_arrays(load_scenario("walk-1.0"), seed=0, duration_s=14.0, rate_hz=200.0)
    t = arrays["t_s"]
    # 20 ms out every 0.8 s from 4 s to 10 s: never 3 good strides in a row.
    flicker = (t >= 4.0) & (t < 10.0) & (((t - 4.0) % 0.8) < 0.02)
    arrays["right_shank_present"] = ~flicker
    estimator = configured_estimator(load_config().phase, 200.0)
    assert isinstance(estimator, SensorFallbackEstimator)
    assert estimator.params == FallbackParams(return_strides=3, watch=estimator.params.watch)
    run_leg(estimator, arrays, "right")
    sources = [(round(s.t_s, 3), s.source) for s in estimator.switches]
    assert sources[0] == (4.0, PhaseSource.THIGH), sources
    assert [s for _, s in sources[:-1]] == [PhaseSource.THIGH], sources  # one way back only
    assert sources[-1][1] is PhaseSource.THIGH_SHANK and sources[-1][0] > 10.0, sources


def test_a_standing_by_cnn_woken_mid_walk_estimates_as_one_that_ran_all_along():
    arrays = generate_arrays(load_scenario("walk-1.0"), seed=3, duration_s=8.0, rate_hz=200.0)
    always = create_estimator("cnn_thigh", imu_rate_hz=200.0)
    woken = create_estimator("cnn_thigh", imu_rate_hz=200.0)
    woken.idle()
    frames = [
        (t, {"thigh": (g, a)})
        for t, g, a in zip(
            arrays["t_s"].tolist(),
            arrays["right_thigh_gyro"].tolist(),
            arrays["right_thigh_accel"].tolist(),
            strict=True,
        )
    ]
    diffs = []
    for t, frame in frames:
        reference = always.update_frame(t, frame)
        if t >= 5.0 and woken._idle:  # woken with the rate the other has found by now
            woken.wake(always.rate_pct_s, reference.standing)
        out = woken.update_frame(t, frame)
        if t >= 5.2:
            diffs.append(abs((out.phase_pct - reference.phase_pct + 50.0) % 100.0 - 50.0))
    assert max(diffs) < 0.2, max(diffs)
    with pytest.raises(TypeError):
        create_estimator("lstm_thigh").idle()
