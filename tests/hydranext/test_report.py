"""The per-scenario table of report.md against a hand count."""

from hydranext.report import scenario_table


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
