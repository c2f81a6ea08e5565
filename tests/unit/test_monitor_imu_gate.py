"""The monitor draws IMU frames on the dashboard per span of simulation time."""

from __future__ import annotations

import pytest

from deploy.launch.monitor import IMU_DASHBOARD_PERIOD_S, SimTimeGate


@pytest.mark.parametrize("rate_hz", [100.0, 200.0, 500.0, 1000.0])
def test_one_frame_per_period_whatever_the_rate(rate_hz: float) -> None:
    gate = SimTimeGate(IMU_DASHBOARD_PERIOD_S)
    drawn = [k for k in range(int(2 * rate_hz)) if gate.due(k / rate_hz)]
    # 2 s of frames: 200 drawn at 100 Hz panels (within one for the float grid).
    assert abs(len(drawn) - 2.0 / IMU_DASHBOARD_PERIOD_S) <= 1
    spacing = {round((b - a) / rate_hz, 6) for a, b in zip(drawn, drawn[1:], strict=False)}
    assert max(spacing) <= IMU_DASHBOARD_PERIOD_S + 1.5 / rate_hz


def test_a_new_run_starts_over_and_nan_is_never_drawn() -> None:
    gate = SimTimeGate(0.01)
    assert gate.due(30.0) and not gate.due(30.005)
    assert gate.due(0.0)  # time went back: a new run
    assert not gate.due(0.004) and gate.due(0.01)
    assert not gate.due(float("nan"))
