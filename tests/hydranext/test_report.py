"""The per-scenario table of report.md against a hand count."""

from hydranext.report import input_range_table, scenario_table


def _episode(policy, scenario, success, speed, termination):
    return {
        "policy": policy,
        "scenario_id": scenario,
        "success": success,
        "mean_speed": speed,
        "termination": termination,
    }


def test_scenario_table_counts_success_speed_and_crashes():
    episodes = [
        _episode("a", "s1", True, 10.0, "arrived"),
        _episode("a", "s1", False, 20.0, "crashed"),
        _episode("b", "s1", False, 5.0, "timeout"),
        _episode("a", "s2", True, 8.0, "arrived"),
    ]
    lines = scenario_table(episodes).splitlines()
    assert lines[0] == "| scenario | a | b |"
    assert lines[2] == "| s1 | 50 / 15.0 / 1 | 0 / 5.0 / 0 |"
    assert lines[3] == "| s2 | 100 / 8.0 / 0 | - |"


def _ranged(policy, scenario, known, features):
    event = {"step": 9, "input_range": {"known": known, "steps": 9, "features": features}}
    return {"policy": policy, "scenario_id": scenario, "events": [{"step": 0}, event]}


def test_input_range_table_lists_features_by_excess_and_unknown_ranges():
    limit = {"steps": 4, "value": 30.0, "fitted": [10.0, 25.0], "excess": 5.0, "excess_std": 2.5}
    lanes = {"steps": 2, "value": 9.0, "fitted": [0.0, 8.0], "excess": 1.0, "excess_std": 0.5}
    episodes = [
        _ranged("a", "highway-v0", True, {"ego.speed_limit": limit, "lanes.x": lanes}),
        _ranged("a", "hydranext/merge-onramp-v0", True, {"ego.speed_limit": limit}),
        _ranged("a", "highway-v0", True, {}),
        _ranged("old", "highway-v0", False, {}),
        {"policy": "expert", "scenario_id": "highway-v0", "events": []},
    ]
    lines = input_range_table(episodes).splitlines()
    assert lines[2] == (
        "| a | ego.speed_limit | 2 of 3 | 8 | 30 | [10, 25] | 2.50 | highway-v0, merge-onramp-v0 |"
    )
    assert lines[3].startswith("| a | lanes.x | 1 of 3 | 2 | 9 | [0, 8] | 0.50 |")
    assert "old: its checkpoint was saved before" in lines[-1]
    assert input_range_table(episodes[-1:]) == ""
