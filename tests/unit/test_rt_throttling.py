"""exo up --rt-throttling off lifts the kernel's RT limit for one run and puts it back."""

from pathlib import Path

import pytest

from deploy.launch.rt_throttling import RtThrottling


def _host(tmp_path: Path, runtime: str) -> RtThrottling:
    (tmp_path / "runtime").write_text(runtime)
    (tmp_path / "period").write_text("1000000\n")
    return RtThrottling(runtime_path=tmp_path / "runtime", period_path=tmp_path / "period")


def test_lift_then_restore_puts_the_previous_limit_back(tmp_path):
    host = _host(tmp_path, "950000\n")
    assert host.snapshot()["enabled"] is True
    assert host.lift()
    assert (tmp_path / "runtime").read_text().strip() == "-1"
    during = host.snapshot()
    assert during["enabled"] is False and during["lifted_for_run"] is True
    host.restore()
    assert (tmp_path / "runtime").read_text().strip() == "950000"
    host.restore()  # a second restore changes nothing
    assert (tmp_path / "runtime").read_text().strip() == "950000"


def test_an_already_unlimited_host_is_left_alone(tmp_path):
    host = _host(tmp_path, "-1\n")
    assert host.lift()
    host.restore()
    assert (tmp_path / "runtime").read_text().strip() == "-1"
    assert host.snapshot()["lifted_for_run"] is False


def test_a_host_that_refuses_keeps_its_limit_and_says_why(tmp_path):
    # A read-only integer sysctl refuses writes even from root, as the RT limit does
    # inside an unprivileged container.
    read_only = Path("/proc/sys/kernel/ngroups_max")
    if not read_only.exists():
        pytest.skip("needs Linux /proc/sys")
    before = read_only.read_text()
    host = RtThrottling(runtime_path=read_only, period_path=tmp_path / "missing")
    assert not host.lift()
    assert "cannot write" in (host.snapshot()["lift_error"] or "")
    host.restore()
    assert read_only.read_text() == before


def test_a_host_without_the_setting_reports_unknown(tmp_path):
    host = RtThrottling(runtime_path=tmp_path / "missing", period_path=tmp_path / "missing")
    assert host.snapshot()["enabled"] is None
    assert not host.lift()
    assert "cannot read" in (host.lift_error or "")
