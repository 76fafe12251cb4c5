"""``hydranext survey traffic``: traffic-only collisions with the ego parked."""

from __future__ import annotations

import json

import pytest

from hydranext.cli import main
from hydranext.survey import parked_episode, traffic_survey

JUNCTION_SCENARIOS = (
    "hydranext/giveway-left-turn-v0",
    "hydranext/giveway-roundabout-v0",
    "hydranext/signs-yield-v0",
)


def test_a_parked_ego_episode_reports_traffic_collisions():
    run = parked_episode("hydranext/giveway-left-turn-v0", 100_000)
    assert set(run) == {"traffic_collision", "ego_hit", "time", "steps", "max_standstill"}
    assert run["steps"] > 0 and not run["ego_hit"]


def test_the_command_writes_counts_per_scenario(tmp_path, capsys):
    out = tmp_path / "traffic.json"
    argv = ["survey", "traffic", "--scenarios", "signs-yield-v0", "--seeds", "100000-100001"]
    assert main([*argv, "--json", str(out)]) == 0
    counts = json.loads(out.read_text())
    assert counts["hydranext/signs-yield-v0"]["seeds"] == 2
    row = counts["hydranext/signs-yield-v0"]
    assert row["traffic_collisions"] == 0 and row["collided_seeds"] == []
    assert {"ego_hit", "deadlocks", "deadlock_seeds", "max_standstill"} <= set(row)
    assert "| hydranext/signs-yield-v0 | 2 |" in capsys.readouterr().out
    direct = traffic_survey(["hydranext/signs-yield-v0"], [100_000, 100_001])
    assert direct == counts


@pytest.mark.parametrize("scenario_id", JUNCTION_SCENARIOS)
def test_junction_traffic_does_not_collide_with_the_ego_parked(scenario_id):
    for seed in (100_002, 100_003):
        run = parked_episode(scenario_id, seed)
        assert not run["traffic_collision"], (scenario_id, seed, run)
        assert not run["ego_hit"], (scenario_id, seed, run)
        assert run["max_standstill"] <= 8.0, (scenario_id, seed, run)


def test_the_traffic_survey_takes_environment_config_keys(capsys) -> None:
    # highway-v0, not a stock intersection: that one rewrites IDMVehicle's class attributes
    # for the rest of the process (tests/sim/test_scenario_env.py)
    run = parked_episode("highway-v0", 5000, {"duration": 2})
    assert run["steps"] == 20  # highway-env's own 40 s, shortened by the key
    with pytest.raises(ValueError, match="'lanes'"):
        parked_episode("highway-v0", 5000, {"lanes": 3})
    status = main(["survey", "traffic", "--scenarios", "highway-v0", "--seeds", "1",
                   "--env-config", "lanes=3"])  # fmt: skip
    err = capsys.readouterr().err
    assert status == 2 and "'lanes'" in err and "Traceback" not in err
