"""``exo bench``'s recorder entry writes the stack's traffic mix through the real core."""

import pytest

from deploy.bench.suite import STACK_CAN_FRAMES_PER_S, STACK_ZENOH_MSGS_PER_S, bench_recorder


def test_recorder_bench_records_the_stack_mix_without_gaps():
    result = bench_recorder(0.5)
    assert result["messages"] == 0.5 * (STACK_ZENOH_MSGS_PER_S + STACK_CAN_FRAMES_PER_S)
    assert result["gaps"] == 0
    assert result["cpu_us_per_message"] > 0
    assert result["mb_per_s_of_traffic"] > 0.05  # LZ4 chunks of real payloads, not nothing


def test_cpu_per_unit_of_work_from_a_report():
    from deploy.bench.suite import cpu_per_unit

    report = {
        "duration_s": 10.0,
        "timing": {
            "cpu_s": {
                "torque": 4.0,
                "motor_emul": 6.0,
                "imu_bridge": 1.0,
                "phase": 2.5,
                "launcher": 0.5,
            },
            "torque_loop": {"ticks": 10_000},
        },
        "torque": {"per_side": {"left": {}, "right": {}}},
        "can": {"commands_sent": 20_000, "replies_received": 20_000},
        "messages": {"published": {"exo/exo1/imu": 5_000}},
    }
    units = cpu_per_unit(report)
    assert units["torque_us_per_tick_per_leg"] == pytest.approx(200.0)
    assert units["emulator_us_per_tick_per_leg"] == pytest.approx(300.0)
    assert units["imu_bridge_us_per_imu_frame"] == pytest.approx(200.0)
    assert units["phase_us_per_imu_frame"] == pytest.approx(500.0)
    assert units["bus_server_us_per_can_frame"] == 0.0  # exo-loopback: no server
    report["timing"]["cpu_s"]["can_bus"] = 6.0
    assert cpu_per_unit(report)["bus_server_us_per_can_frame"] == pytest.approx(100.0)
    report["timing"]["cpu_s"]["torque"] = None
    assert cpu_per_unit(report)["torque_us_per_tick_per_leg"] is None
