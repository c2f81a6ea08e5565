import pytest

from exolink.errors import ConfigError
from exolink.scenario import Scenario, list_builtin, load_scenario

CONTRACT_SCENARIOS = {
    "walk-0.5",
    "walk-1.0",
    "walk-1.5",
    "walk-2.0",
    "speed-change",
    "abrupt-stop",
    "cp-crouch",
}


def test_every_contract_scenario_is_built_in():
    names = {s.name for s in list_builtin()}
    assert names >= CONTRACT_SCENARIOS


def test_abrupt_stop_has_a_one_to_three_second_stop():
    scenario = load_scenario("abrupt-stop")
    ((start, end),) = scenario.stop_intervals()
    assert 1.0 <= end - start <= 3.0


def test_unknown_scenario_lists_the_known_ones():
    with pytest.raises(ConfigError, match="walk-1.0"):
        load_scenario("no-such-scenario")


@pytest.mark.parametrize(
    "event",
    [
        {"t": 1.0, "action": "speed"},
        {"t": 1.0, "action": "stop"},
        {"t": 1.0, "action": "kill"},
        {"t": 1.0, "action": "pause", "service": "recorder"},
        {"t": 1.0, "action": "pause", "duration_s": 5.0},
        {"t": -1.0, "action": "speed", "value": 1.0},
        {"t": 1.0, "action": "teleport"},
    ],
)
def test_invalid_events_are_rejected(event):
    with pytest.raises(ValueError):
        Scenario.model_validate({"name": "x", "description": "x", "events": [event]})


def test_a_pause_is_a_launcher_event():
    scenario = Scenario.model_validate(
        {
            "name": "x",
            "description": "x",
            "events": [
                {"t": 2.0, "action": "pause", "service": "recorder", "duration_s": 5.0},
                {"t": 1.0, "action": "kill", "service": "phase"},
            ],
        }
    )
    assert [e.action for e in scenario.launcher_events()] == ["kill", "pause"]
    assert scenario.gait_events() == []


def test_scenario_file_by_path(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text(
        "name: mine\ndescription: test\nduration_s: 3\n"
        "events: [{t: 1, action: speed, value: 1.2}]\n"
    )
    scenario = load_scenario(path)
    assert scenario.gait_events()[0].value == 1.2
