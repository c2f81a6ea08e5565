"""Acceptance (any recording with a thigh angle): the whole stack replays a CSV that
holds one thigh and nothing else of the legs. That leg is estimated from its thigh
alone and assisted; the leg without sensors is never assisted."""

import numpy as np

from tests.csv_files import write_csv
from tests.e2e.can_trace import exo_up_with_trace
from tests.e2e.test_exo_up import skip_if_starved


def _right_thigh_csv(path):
    from gaitsim.synthetic_source import GaitParams, generate

    data = generate(GaitParams(speed_mps=1.0), 25.0, 200.0, seed=8)
    columns = {
        "time_s": data["t_s"],
        "thigh_pitch_rt_deg": np.degrees(data["right_thigh_angle_rad"]),
        "phase_rt": data["right_phase_pct"],
    }
    return write_csv(path, columns)


def test_a_thigh_only_recording_drives_its_leg_on_the_thigh_network(tmp_path):
    csv = _right_thigh_csv(tmp_path / "right_thigh.csv")
    report, trace, output = exo_up_with_trace(
        tmp_path,
        "--scenario",
        "walk-1.0",
        "--duration",
        "15",
        "--set",
        "imu_bridge.source=csv",
        "--set",
        f"imu_bridge.csv_path={csv}",
    )
    assert report["aborted"] is None, output
    right = report["phase"]["per_side"]["right"]
    print(f"right leg {right}")
    assert set(right["by_source"]) == {"thigh"}, right
    assert right["by_source"]["thigh"]["pearson_r"] >= 0.95, right
    events = report["torque"]["safety_events"]
    assert any(e["side"] == "right" and e["to_state"] == "ASSIST" for e in events), events
    assert not any(e["side"] == "left" and e["to_state"] == "ASSIST" for e in events), events
    skip_if_starved(report)
    left_motor, right_motor = 2, 1  # torque.motor_ids
    right_tau = np.abs([tau for _, tau in trace.commands[right_motor]])
    left_tau = np.abs([tau for _, tau in trace.commands.get(left_motor, [(0.0, 0.0)])])
    assert right_tau.max() > 2.0 and left_tau.max() < 0.5, (right_tau.max(), left_tau.max())
