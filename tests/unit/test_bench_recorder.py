"""``exo bench``'s recorder entry writes the stack's traffic mix through the real core."""

from deploy.bench import STACK_CAN_FRAMES_PER_S, STACK_ZENOH_MSGS_PER_S, bench_recorder


def test_recorder_bench_records_the_stack_mix_without_gaps():
    result = bench_recorder(0.5)
    assert result["messages"] == 0.5 * (STACK_ZENOH_MSGS_PER_S + STACK_CAN_FRAMES_PER_S)
    assert result["gaps"] == 0
    assert result["cpu_us_per_message"] > 0
    assert result["mb_per_s_of_traffic"] > 0.05  # LZ4 chunks of real payloads, not nothing
