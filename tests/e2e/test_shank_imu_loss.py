"""Acceptance (a lost shank IMU): the whole stack walks `shank-imu-loss`; the right leg
runs on its thigh IMU alone for the 5 s its shank is dead, keeps assisting, and goes
back to thigh + shank. Judged on the report and on python-can's own trace of the bus."""

import numpy as np

from tests.e2e.can_trace import exo_up_with_trace
from tests.e2e.test_exo_up import skip_if_starved

RIGHT_MOTOR = 1  # torque.motor_ids.right
LOSS_START, LOSS_END = 7.0, 12.0  # deploy/scenarios/shank-imu-loss.yaml


def test_the_leg_keeps_its_phase_and_its_assistance_through_a_dead_shank_imu(tmp_path):
    report, trace, output = exo_up_with_trace(
        tmp_path, "--scenario", "shank-imu-loss", "--duration", "20"
    )
    assert report["aborted"] is None, output
    phase = report["phase"]
    right, left = phase["per_side"]["right"], phase["per_side"]["left"]
    log = phase["source_switch_log"]["right"]
    print(f"switches {log}; by source {right['by_source']}")
    assert [s["source"] for s in log] == ["thigh", "thigh_shank"], log
    assert right["source_switches"] == 2 and left["source_switches"] == 0, phase
    # The switch comes with the first frame without a shank reading (≤ 50 ms).
    assert LOSS_START <= log[0]["t_s"] <= LOSS_START + 0.05, log
    assert LOSS_END < log[1]["t_s"] < LOSS_END + 6.0, log
    thigh_only = right["by_source"]["thigh"]
    assert thigh_only["samples"] >= 0.9 * (LOSS_END - LOSS_START) * 200, thigh_only
    assert thigh_only["pearson_r"] >= 0.97, thigh_only
    # The right leg never left ASSIST after it first got there, until the stream ended.
    start = next(e["t_wall_s"] for e in report["events"] if e["event"] == "stream started")
    right_events = [
        e
        for e in report["torque"]["safety_events"]
        if e["side"] == "right" and e["t_wall_s"] < start + report["duration_s"] - 0.2
    ]
    assert [e["to_state"] for e in right_events][-1:] == ["ASSIST"], right_events
    assert not [e for e in right_events if e["from_state"] == "ASSIST"], right_events

    skip_if_starved(report)
    commands = np.array(trace.commands[RIGHT_MOTOR])
    t, tau = commands[:, 0] - start, commands[:, 1]
    lost = (t > LOSS_START + 0.3) & (t < LOSS_END)
    normal = (t > 2.0) & (t < LOSS_START)
    print(
        f"|τ| max walking {np.abs(tau[normal]).max():.2f} N m, "
        f"shank lost {np.abs(tau[lost]).max():.2f} N m"
    )
    assert np.abs(tau[lost]).max() > 0.6 * np.abs(tau[normal]).max(), "assistance faded"
    # No step of the reference torque at a switch beyond the steepest of normal walking
    # (the reference, τ_r = A·M_bio(φ): the command also carries the PID's answer to the
    # sensor's noise, tenths of a N m from one tick to the next). A phase jump of 1 %
    # would make a step ten times a tick's normal one; 20 % covers a late tick.
    signals = np.load(tmp_path / "run" / "signals.npz")
    ref, stamp = signals["right/torque_ref"], signals["right/torque_stamp_s"] - start
    ref_steps = np.abs(np.diff(ref))
    steepest = ref_steps[(stamp[1:] > 2.0) & (stamp[1:] < LOSS_START)].max()
    for switch in log:
        near = (stamp[1:] > switch["t_s"] - 0.05) & (stamp[1:] < switch["t_s"] + 0.3)
        print(
            f"switch at {switch['t_s']} s: largest reference step {ref_steps[near].max():.3f}"
            f" N m, normal walking's {steepest:.3f}"
        )
        assert ref_steps[near].max() <= 1.2 * steepest, (switch, ref_steps[near].max(), steepest)
