"""deploy/launch/host_load: the host's load from outside the stack, from /proc/stat."""

import os

import pytest

from deploy.launch.host_load import (
    CpuTimes,
    foreign_load,
    outside_cpu_s,
    parse_proc_stat,
    parse_process_stat,
    read_cpu_times,
    read_process_times,
)

STAT = "cpu  1000 0 500 8000 100 0 50 200 0 0\ncpu0 500 0 250 4000 50 0 25 100 0 0\n"


def test_the_aggregate_line_is_parsed_into_seconds():
    times = parse_proc_stat(STAT, 100.0)
    assert times.busy_s == pytest.approx(15.5)
    assert times.steal_s == pytest.approx(2.0)
    assert times.total_s == pytest.approx(98.5)
    with pytest.raises(ValueError):
        parse_proc_stat("intr 1 2 3\n", 100.0)


def test_foreign_load_is_the_other_processes_cpu_and_the_steal():
    before = CpuTimes(busy_s=100.0, steal_s=1.0, total_s=1000.0)
    after = CpuTimes(busy_s=115.0, steal_s=2.0, total_s=1020.0)  # 10 s on 2 CPUs
    load = foreign_load(before, after, stack_cpu_s=10.0, wall_s=10.0, outside_s=3.0)
    assert load["foreign_cpu_cores"] == pytest.approx(0.3)
    assert load["steal_pct"] == pytest.approx(5.0)
    assert load["host_busy_cores"] == pytest.approx(1.5)
    assert foreign_load(before, after, 10.0, 10.0)["foreign_cpu_cores"] is None
    assert foreign_load(None, after, 10.0, 10.0, 3.0)["foreign_cpu_cores"] is None
    assert foreign_load(before, after, None, 10.0, 3.0)["foreign_cpu_cores"] is None
    assert foreign_load(before, after, 10.0, 0.0, 3.0)["steal_pct"] is None


def test_a_process_stat_line_gives_its_start_its_cpu_its_parent_and_whether_a_kernel_thread():
    line = (
        "4242 (a (tricky) name) S 17 4242 4242 0 -1 4194560 10 0 0 0 "
        "150 50 30 20 20 0 1 0 123456 1000 10 18446744073709551615"
    )
    assert parse_process_stat(line, 100.0) == (123456, 2.5, 17, False)
    kthread = line.replace(" 4194560 ", f" {4194560 | 0x00200000} ")
    assert parse_process_stat(kthread, 100.0)[3] is True
    assert parse_process_stat("1 (x) S", 100.0) is None


def test_outside_cpu_is_the_rest_of_the_machine_minus_the_stack_tree():
    # pid: (start, cpu s, parent). 10 is the launcher, 11 its service, 12 a grandchild.
    before = {
        1: (0, 5.0, 0),
        10: (100, 1.0, 1),
        11: (101, 2.0, 10),
        20: (50, 4.0, 1),
        30: (60, 1.0, 1),
    }
    after = {
        1: (0, 5.5, 0),
        10: (100, 9.0, 1),
        11: (101, 12.0, 10),
        12: (105, 3.0, 11),
        20: (50, 6.0, 1),  # an editor: 2 s
        30: (70, 0.5, 1),  # a new process that reused pid 30: counts whole
        40: (80, 1.0, 1),
    }  # started during the run
    assert outside_cpu_s(before, after, stack_root=10) == pytest.approx(0.5 + 2.0 + 0.5 + 1.0)


def test_this_machine_lists_its_processes_and_this_one_among_them():
    times = read_process_times()
    assert os.getpid() in times and times[os.getpid()][1] > 0
    assert outside_cpu_s(times, times, stack_root=os.getpid()) == 0.0


def test_this_machine_has_a_proc_stat():
    times = read_cpu_times()
    assert times is not None and times.total_s > 0 and times.busy_s >= 0
