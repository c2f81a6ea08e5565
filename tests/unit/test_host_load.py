"""deploy/host_load: the host's load from outside the stack, from /proc/stat."""

import pytest

from deploy.host_load import CpuTimes, foreign_load, parse_proc_stat, read_cpu_times

STAT = ("cpu  1000 0 500 8000 100 0 50 200 0 0\n"
        "cpu0 500 0 250 4000 50 0 25 100 0 0\n")


def test_the_aggregate_line_is_parsed_into_seconds():
    times = parse_proc_stat(STAT, 100.0)
    assert times.busy_s == pytest.approx(15.5)
    assert times.steal_s == pytest.approx(2.0)
    assert times.total_s == pytest.approx(98.5)
    with pytest.raises(ValueError):
        parse_proc_stat("intr 1 2 3\n", 100.0)


def test_foreign_load_is_the_busy_time_the_stack_did_not_use():
    before = CpuTimes(busy_s=100.0, steal_s=1.0, total_s=1000.0)
    after = CpuTimes(busy_s=115.0, steal_s=2.0, total_s=1020.0)  # 10 s on 2 CPUs
    load = foreign_load(before, after, stack_cpu_s=10.0, wall_s=10.0)
    assert load["foreign_cpu_cores"] == pytest.approx(0.5)
    assert load["steal_pct"] == pytest.approx(5.0)
    assert load["host_busy_cores"] == pytest.approx(1.5)
    # The stack's own CPU can exceed the machine's busy count by rounding: never negative.
    assert foreign_load(before, after, 16.0, 10.0)["foreign_cpu_cores"] == 0.0
    assert foreign_load(None, after, 10.0, 10.0)["foreign_cpu_cores"] is None
    assert foreign_load(before, after, None, 10.0)["foreign_cpu_cores"] is None
    assert foreign_load(before, after, 10.0, 0.0)["steal_pct"] is None


def test_this_machine_has_a_proc_stat():
    times = read_cpu_times()
    assert times is not None and times.total_s > 0 and times.busy_s >= 0
